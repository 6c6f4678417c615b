"""The `gantree` command: real subprocesses, exit codes and one-line errors."""

import json
import subprocess
import sys

import pytest

from .conftest import episode_bytes, make_dataset


def gantree(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "gantree.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd)


def one_line_error(result, code, *needles):
    assert result.returncode == code, (result.returncode, result.stdout, result.stderr)
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("gantree: error: "), result.stderr
    for needle in needles:
        assert needle in result.stderr, result.stderr


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--game", "pongg"], ["unknown game 'pongg'", "closest: pong"]),
        (["--game", "breakot"], ["breakout"]),
        (["--steps", "0"], ["--steps must be positive"]),
        (["--steps", "-5"], ["--steps must be positive"]),
        (["--steps", "1000000000"], ["absurd"]),
        (["--envs", "1000"], ["--envs must be in 0..256 (0 = one per core)"]),
        (["--envs", "-1"], ["--envs must be in 0..256"]),
        (["--frame-size", "4"], ["out of range"]),
        (["--frame-size", "abc"], ["--frame-size 'abc'"]),
        (["--protocol", "v5"], ["invalid choice 'v5'"]),
        (["--noop-max", "-1"], ["noop_max"]),
        (["--resume"], ["--resume given but"]),
    ],
)
def test_collect_bad_input_exit_2(tmp_path, args, needles):
    result = gantree("collect", "--out", tmp_path / "d", "--steps", "100", *args)
    one_line_error(result, 2, *needles)
    assert not (tmp_path / "d" / "episodes").exists() or not any((tmp_path / "d" / "episodes").iterdir())


def test_collect_refuses_existing_without_resume(tmp_path):
    path = make_dataset(tmp_path / "d", steps=300)
    before = episode_bytes(path)
    result = gantree("collect", "--game", "breakout", "--steps", "600", "--out", path)
    one_line_error(result, 2, "--resume")
    result = gantree("collect", "--game", "pong", "--steps", "600", "--out", path, "--resume")
    one_line_error(result, 2, "game: 'breakout' vs 'pong'")
    assert episode_bytes(path) == before


def test_collect_and_info(tmp_path):
    path = tmp_path / "d"
    result = gantree("collect", "--game", "ALE/Breakout-v5", "--steps", "400", "--out", path, "--envs", "2")
    assert result.returncode == 0, result.stderr
    assert "400 agent steps" in result.stdout and "breakout" in result.stdout
    info = gantree("info", path, "--json")
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["steps"] == 400 and summary["game"] == "breakout"
    text = gantree("info", path)
    assert "mean raw return" in text.stdout and "NOOP" in text.stdout


def test_info_bad_input(tmp_path):
    one_line_error(gantree("info", tmp_path / "missing"), 1, "no such dataset")
    path = make_dataset(tmp_path / "d", steps=400)
    first = sorted((path / "episodes").glob("*.npz"))[0]
    first.write_bytes(first.read_bytes()[:50])
    one_line_error(gantree("info", path), 1, first.name, "--skip-corrupt")
    result = gantree("info", path, "--skip-corrupt")
    assert result.returncode == 0 and first.name in result.stderr


def test_info_of_a_dataset_whose_every_episode_is_skipped(tmp_path):
    """No episodes left: no mean return (null in JSON, which has no NaN), said in words."""
    path = make_dataset(tmp_path / "d", steps=300)
    for episode in (path / "episodes").glob("*.npz"):
        episode.write_bytes(episode.read_bytes()[:50])
    result = gantree("info", path, "--skip-corrupt", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["episodes"] == 0 and summary["mean_return"] is None
    text = gantree("info", path, "--skip-corrupt")
    assert text.returncode == 0 and "none (no episodes)" in text.stdout


def test_games_lists_action_meanings():
    result = gantree("games", "--game", "MsPacman")
    assert result.returncode == 0
    assert result.stdout.startswith("ms_pacman") and "UPRIGHT" in result.stdout
    one_line_error(gantree("games", "--game", "nope_game"), 2, "unknown game")
    one_line_error(gantree("games", "--game", "Combat"), 2, "ships its ROM but its emulator cannot load it")


@pytest.mark.parametrize("full", [False, True])
def test_games_lists_every_rom_ale_py_ships(full):
    """The whole listing: one line per ROM in ale-py's wheel, the ROMs its emulator cannot load
    (which abort the process if loaded) marked, and exit 0."""
    from ale_py import roms

    result = gantree("games", *(["--full-action-space"] if full else []))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    listed = {line.split()[0]: line for line in lines}
    assert len(listed) == len(lines) and set(listed) == set(roms.get_all_rom_ids())
    playable = {game: line for game, line in listed.items() if "not playable" not in line}
    assert len(playable) >= 100 and len(listed) - len(playable) <= 10
    all_actions = ["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPRIGHT", "UPLEFT", "DOWNRIGHT", "DOWNLEFT",
                   "UPFIRE", "RIGHTFIRE", "LEFTFIRE", "DOWNFIRE", "UPRIGHTFIRE", "UPLEFTFIRE", "DOWNRIGHTFIRE",
                   "DOWNLEFTFIRE"]
    for line in playable.values():
        count, names = line.split(" actions: ")
        names = names.split()
        assert int(count.split()[-1]) == len(names) >= 2, line
        # ALE's actions in ALE's order: all 18, or the game's minimal set.
        assert names == all_actions if full else names == sorted(set(names), key=all_actions.index), line
    assert "combat" in listed and "combat" not in playable


def test_train_agent_and_evaluate_commands(tmp_path):
    run = tmp_path / "agent"
    result = gantree("train-agent", "--out", run, "--game", "breakout", "--agent-steps", "200",
                     "--learning-starts-agent-steps", "100", "--buffer-agent-steps", "1000", "--eval-episodes", "0",
                     "--noop-max", "0", "--no-progress", "--no-tensorboard")
    assert result.returncode == 0, result.stderr[-1500:]
    out = tmp_path / "eval"
    result = gantree("evaluate", "--agent", run, "--episodes", "1", "--planner", "tree", "--dynamics", "oracle",
                     "--epsilon", "0.2", "--out", out, "--video")
    assert result.returncode == 0, result.stderr[-1500:]
    saved = json.loads((out / "evaluation.json").read_text())
    assert (saved["planner"], saved["model"]) == ("tree", "oracle") and saved["depth"] == 1 and len(saved["scores"]) == 1
    assert saved["game"] == "breakout" and saved["decisions"] == saved["lengths"][0]
    import imageio.v2 as imageio

    with imageio.get_reader(out / "episode0.mp4", format="FFMPEG") as video:  # the first game: every agent
        frames = sum(1 for _ in video.iter_data())  # step's RGB screen (the last, game over, is not shown)
        assert frames == saved["lengths"][0] and video.get_meta_data()["size"] == (160, 210)
        assert video.get_meta_data()["fps"] == 15
    one_line_error(gantree("evaluate", "--agent", run, "--out", out), 2, "--overwrite")
    # A game cap: games cut there are counted and marked.
    result = gantree("evaluate", "--agent", run, "--episodes", "2", "--max-episode-steps", "25", "--out", tmp_path / "cap")
    assert result.returncode == 0, result.stderr[-1500:]
    capped = json.loads((tmp_path / "cap" / "evaluation.json").read_text())
    assert capped["lengths"] == [25, 25] and capped["truncated_episodes"] == 2 and capped["max_episode_steps"] == 25
    # (this agent's 25 first steps of Breakout look alike from both no-op starts: no ball in play yet)
    assert "(2 cut at 25 steps; 1 distinct)" in result.stdout and capped["distinct_games"] == 1
    # stderr is a pipe here, not a terminal: the progress is a line per finished game, not a redrawn bar
    assert "evaluate: 2 of 2 games done; game 1 scored" in result.stderr and "\r" not in result.stderr
    result = gantree("evaluate", "--agent", run, "--episodes", "1", "--max-episode-steps", "25", "--quiet",
                     "--device", "cpu", "--out", tmp_path / "quiet")
    assert result.returncode == 0 and "evaluate:" not in result.stderr, result.stderr[-1500:]
    import torch

    if not torch.cuda.is_available():
        one_line_error(gantree("evaluate", "--agent", run, "--device", "cuda", "--out", tmp_path / "gpu"), 2,
                       "no CUDA device")
    one_line_error(gantree("evaluate", "--agent", run, "--max-episode-steps", "0", "--out", tmp_path / "c0"), 2,
                   "--max-episode-steps")
    # MCTS over the emulator: a budget, a maximum depth, and the row says so.
    result = gantree("evaluate", "--agent", run, "--episodes", "1", "--planner", "mcts", "--dynamics", "oracle",
                     "--simulations", "6", "--depth", "3", "--max-episode-steps", "30", "--out", tmp_path / "mcts")
    assert result.returncode == 0, result.stderr[-1500:]
    mcts = json.loads((tmp_path / "mcts" / "evaluation.json").read_text())
    assert (mcts["planner"], mcts["depth"], mcts["planner_options"]["simulations"]) == ("mcts", 3, 6)
    assert "| DQN + MCTS 6 simulations, depth <= 3 over oracle (ties within 0.02) |" in result.stdout
    assert mcts["override_rate"] is not None
    one_line_error(gantree("evaluate", "--agent", run, "--planner", "tree", "--simulations", "6", "--out",
                           tmp_path / "e1"), 2, "the tree planner takes no option simulations")
    one_line_error(gantree("evaluate", "--agent", run, "--depth", "0", "--out", tmp_path / "e2"), 2, "--depth")
    one_line_error(gantree("evaluate", "--agent", run, "--planner", "tree", "--dynamics", "nonsense",
                           "--out", tmp_path / "e3"), 2, "nonsense")
    # One decision drawn, with the oracle: its first frames are the emulator's, per action.
    result = gantree("plan", "--agent", run, "--dynamics", "oracle", "--decisions", "40", "--out", tmp_path / "plan",
                     "--video")
    assert result.returncode == 0, result.stderr[-1500:]
    with imageio.get_reader(tmp_path / "plan" / "plan.mp4", format="FFMPEG") as video:  # the game played: 40
        assert sum(1 for _ in video.iter_data()) == 40  # agent steps (no Breakout game ends sooner)
    plan = json.loads((tmp_path / "plan" / "plan.json").read_text())
    assert plan["action_meanings"] == ["NOOP", "FIRE", "RIGHT", "LEFT"] and len(plan["leaf_values"]) == 4
    assert plan["chosen"] in plan["action_meanings"] and plan["info"]["model"] == "oracle"
    assert (tmp_path / "plan" / "plan.png").stat().st_size > 1000
    one_line_error(gantree("plan", "--agent", run, "--decisions", "0", "--out", tmp_path / "p2"), 2, "--decisions")
    drawn = (tmp_path / "plan" / "plan.png").read_bytes()
    one_line_error(gantree("plan", "--agent", run, "--dynamics", "oracle", "--decisions", "5", "--out",
                           tmp_path / "plan"), 2, "already holds plan.mp4, plan.png, plan.json", "--overwrite")
    assert (tmp_path / "plan" / "plan.png").read_bytes() == drawn
    result = gantree("plan", "--agent", run, "--dynamics", "oracle", "--decisions", "5", "--out", tmp_path / "plan",
                     "--overwrite")
    assert result.returncode == 0 and json.loads((tmp_path / "plan" / "plan.json").read_text())["info"]["agent_step"] < 5
    assert not (tmp_path / "plan" / "plan.mp4").exists()  # the earlier game's video went with its plan


def test_inputs_of_another_game_or_unused_are_refused_in_one_line(pong_dataset, tmp_path):
    """A model or agent of another game, and a --dynamics no planner reads, are refused, not trained or played
    with; so are a negative count, a folder where a file is meant and a file where a folder is."""
    import torch

    state = torch.load("pretrained/pong/gan.pt", weights_only=True)
    state["dataset"]["game"] = "breakout"  # Pong's frames and actions, but recorded as another game's model
    torch.save(state, tmp_path / "other-game-gan.pt")
    other = tmp_path / "other-game-gan.pt"
    one_line_error(gantree("train-model", "--data", pong_dataset, "--out", tmp_path / "m", "--iterations", "1",
                           "--init-from", other, "--no-progress"), 2, "a model of breakout, this run's data is pong")
    one_line_error(gantree("train-reward", "--data", pong_dataset, "--dynamics", other, "--out", tmp_path / "r",
                           "--iterations", "1", "--no-progress"), 2, "was trained on breakout", "is pong")
    one_line_error(gantree("train-agent", "--out", tmp_path / "a", "--game", "pong", "--agent-steps", "40",
                           "--init-agent", "pretrained/breakout/dqn.pt", "--no-progress", "--no-tensorboard"), 2,
                   "an agent of breakout, this run trains on pong")
    one_line_error(gantree("train-agent", "--out", tmp_path / "a", "--game", "pong", "--agent-steps", "40",
                           "--dynamics", "pretrained/pong/gan.pt", "--no-progress", "--no-tensorboard"), 2,
                   "--dynamics pretrained/pong/gan.pt given without a planner that uses it")
    one_line_error(gantree("evaluate", "--agent", "pretrained/pong/dqn.pt", "--dynamics", "pretrained/pong/gan.pt",
                           "--out", tmp_path / "e"), 2, "given without a planner that uses it")
    one_line_error(gantree("eval-model", "--checkpoint", "pretrained/pong/gan.pt", "--data", pong_dataset, "--out",
                           tmp_path / "p", "--windows", "-1"), 2, "--windows must be >= 0 (0 = every window), got -1")
    (tmp_path / "video.mp4").mkdir()
    one_line_error(gantree("dream", "--dynamics", "pretrained/pong/gan.pt", "--out", tmp_path / "video.mp4"), 2,
                   "video.mp4 is a folder")
    (tmp_path / "afile.txt").write_text("not a folder")
    one_line_error(gantree("eval-planner", "--states", tmp_path / "afile.txt", "--agent", "pretrained/pong/dqn.pt",
                           "--out", tmp_path / "b"), 2,
                   "afile.txt: a file of that name is there")
    one_line_error(gantree("report", tmp_path / "afile.txt", "--out", tmp_path / "r.html"), 2,
                   "afile.txt: not a file the report reads")
    assert not any((tmp_path / name).exists() for name in ("m", "r", "a", "e", "p", "b", "r.html"))


def test_a_flag_given_twice_is_an_error(tmp_path):
    """argparse would keep the last value silently (eval-model would score one checkpoint of two)."""
    result = gantree("eval-model", "--checkpoint", "a.pt", "--checkpoint", "b.pt", "--data", tmp_path,
                     "--out", tmp_path / "out")
    one_line_error(result, 2, "--checkpoint given twice", "--checkpoint A B")
    assert not (tmp_path / "out").exists()
    from gantree.cli import repeated_flag

    assert repeated_flag(["eval-model", "--checkpoint", "a", "b", "--names=x", "--out", "o"]) is None
    assert repeated_flag(["eval-model", "--names=x", "--names", "y"]) == "--names"
    assert repeated_flag(["experiment", "c.toml", "--only", "collect", "--only", "report"]) == "--only"
    assert repeated_flag(["evaluate", "--seed=1", "--seed", "2"]) is None  # a scalar: the last wins, as in argparse


def test_cli_reference_is_current():
    """docs/cli.md is generated from the CLI (make docs); it must match what the CLI says now."""
    from pathlib import Path

    from gantree.cli_reference import cli_reference

    committed = Path(__file__).resolve().parent.parent / "docs" / "cli.md"
    assert committed.read_text() == cli_reference(), "docs/cli.md is stale: run `make docs`"


def test_help_is_rendered_for_the_terminal(capsys):
    """--help is not widened to the 400 columns used to keep error messages on one line."""
    import os

    from gantree.cli import main

    os.environ["COLUMNS"] = "80"
    try:
        with pytest.raises(SystemExit):
            main(["evaluate", "--help"])
    finally:
        os.environ.pop("COLUMNS")
    assert max(len(line) for line in capsys.readouterr().out.splitlines()) <= 100  # tyro keeps a minimum width


@pytest.mark.parametrize("args", [[], ["--help"], ["games"], ["games", "--game", "pong"], ["info", "DATASET"],
                                  ["evalute"]])
def test_cli_start_up_imports_neither_torch_nor_matplotlib(tmp_path, args):
    """What keeps `gantree --help`, `games` and `info` fast (benchmarks/startup.py measures them):
    importing the CLI and running these commands loads neither torch nor matplotlib."""
    if "DATASET" in args:
        args = ["info", str(make_dataset(tmp_path / "d", game="pong", steps=200))]
    code = ("import sys\nfrom gantree.cli import main\n"
            f"try:\n    main({args!r})\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('torch', 'matplotlib', 'scipy', 'tensorboard') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout[-500:]


@pytest.mark.parametrize("args,hint", [
    (["evalute"], "did you mean evaluate?"),
    (["train-agent", "--out", "x", "--gmae", "pong"], "did you mean --game?"),
    (["xyzzy"], "commands: games, collect, info"),
    (["train-dqn", "--game", "pong", "--out", "x"], "unknown command 'train-dqn'; did you mean train-model, "
                                                    "train-agent or train-reward?"),
])
def test_parse_errors_keep_tyros_hints_on_one_line(args, hint):
    one_line_error(gantree(*args), 2, hint)
    assert len(gantree(*args).stderr.strip().splitlines()) == 1


def test_the_cli_default_tie_tolerance_is_the_planners():
    from gantree.configs import TrainAgentConfig
    from gantree.planning.rule import DEFAULT_TIE_TOLERANCE, PLANNING_DEFAULTS

    assert TrainAgentConfig.tie_tolerance == DEFAULT_TIE_TOLERANCE == PLANNING_DEFAULTS["tie_tolerance"]
