"""`gantree experiment CONFIG`: the shipped configs validate, a tiny pipeline runs end to end and then
skips every step, stale and partial outputs are planned again, and bad configs are one-line errors (exit 2)."""

import json
import os
import re
from pathlib import Path

import pytest

from gantree.cli import main
from gantree.experiment import STAGES, plan_steps
from gantree.experiment_config import load_config

REPO = Path(__file__).parent.parent
CONFIGS = sorted(p for p in (REPO / "configs").glob("*.toml") if p.name != "demo.toml")  # <game>-<scale>.toml

TINY = """\
game = "pong"
scale = "cpu"
out = "{out}"
seed = 0

[collect]
steps = 2500            # 3 random Pong episodes: train, val and test each get one
envs = 1

[models]
train = ["gan", "l2"]
preset = "tiny"
iterations = 6
eval_horizon = 2
eval_windows = 20

[agents]
variants = ["dqn", "dqn+tree"]
seeds = [0]
agent_steps = 120
learning_starts_agent_steps = 60
buffer_agent_steps = 500
n_step = 3
epsilon_fraction = 0.05
eval_every_agent_steps = 0
eval_episodes = 1

[evaluate]
episodes = 1
planners = [{{ dynamics = "none" }}, {{ dynamics = "gan", depth = 1 }}]

[report]
title = "tiny experiment"
"""


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def step_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("[experiment ")]


def status_of(lines: list[str], name: str) -> str:
    """What a --dry-run line says about the step ``name``."""
    line = next(line for line in lines if re.match(rf"\[experiment \d+/\d+\] +{re.escape(name)} ", line))
    return line.split(f" {name} ", 1)[1].strip()


# --- (a) the shipped configs --------------------------------------------------------------------------
def test_configs_folder_has_every_game_and_scale():
    names = {p.stem for p in CONFIGS}
    for game in ("pong", "breakout", "ms_pacman", "beam_rider"):
        assert {f"{game}-cpu", f"{game}-paper"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_shipped_config_validates(path):
    exp = load_config(path)
    game, name = path.stem.rsplit("-", 1)
    scale = "cpu" if name == "figure5" else name  # pong-figure5: the Figure 5 runs at CPU scale
    assert (exp.game, exp.config.scale, exp.preset) == (game, scale, scale)
    assert exp.root == Path(f"~/gantree-runs/experiments/{game}-{name}").expanduser()
    steps = plan_steps(exp)
    assert [s.stage for s in steps] == sorted((s.stage for s in steps), key=STAGES.index)  # pipeline order
    assert {s.stage for s in steps} == set(STAGES)
    if name == "figure5":  # the smallest Figure 5: >= 250k agent steps, >= 2 seeds, the 3 variants
        agents = exp.config.agents
        assert agents.agent_steps >= 250_000 and len(agents.seeds) >= 2
        assert set(agents.variants) == {"dqn", "dqn+tree", "dqn+oracle-tree"}
    else:
        assert exp.config.agents.agent_steps == (2_000_000 if scale == "cpu" else 10_000_000)


def test_demo_config_plans_the_demo(monkeypatch, capsys):
    """configs/demo.toml (what `gantree demo` runs): the shipped DQN and GAN as inputs, one drawn plan, the
    checkout's results in the report; its relative paths are from the current folder."""
    monkeypatch.chdir(REPO)
    exp = load_config("configs/demo.toml")
    assert exp.root == REPO / "runs/demo" and exp.evaluation_agent == REPO / "pretrained/pong/dqn.pt"
    assert exp.model_names == ["gan", "shipped_gan", "planning"]
    assert exp.checkpoint("shipped_gan") == REPO / "pretrained/pong/gan.pt"
    steps = {s.name: s for s in plan_steps(exp)}
    assert list(steps) == ["collect", "train-model gan", "eval-model", "figures", "evaluate dqn",
                           "evaluate tree-shipped_gan-d1", "evaluate tree-planning-d2", "evaluate tree-oracle-d1",
                           "plan tree-shipped_gan-d1", "report"]
    # The shipped planning model plays with the rule it carries (no tie tolerance or blend given here).
    assert steps["evaluate tree-planning-d2"].inputs == [REPO / "pretrained/pong/dqn.pt",
                                                          REPO / "pretrained/pong/planning.pt"]
    assert not any(s.startswith("train-agent") for s in steps)  # the shipped DQN plays; none is trained
    assert REPO / "pretrained/pong/gan.pt" in steps["eval-model"].inputs
    assert steps["evaluate tree-shipped_gan-d1"].inputs == [REPO / "pretrained/pong/dqn.pt", REPO / "pretrained/pong/gan.pt"]
    assert REPO / "results/pong" in steps["report"].inputs
    monkeypatch.chdir(REPO / "tests")  # `gantree demo` elsewhere: refused, naming where to run it
    assert main(["demo", "--dry-run"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and f"run gantree demo from {REPO}" in error


PRETRAINED = """\
game = "pong"
out = "{out}"

[collect]
steps = 2500
envs = 1

[models]
train = []
eval_horizon = 2
eval_windows = 20
eval_action_shuffle = true
pretrained = [{{ name = "shipped", path = "{repo}/pretrained/pong/gan-fast.pt" }}]

[agents]
variants = []
pretrained = "{repo}/pretrained/pong/dqn.pt"

[evaluate]
episodes = 1
max_episode_steps = 30
planners = [{{ dynamics = "none" }}, {{ dynamics = "shipped", depth = 1 }}]
draw = "tree-shipped-d1"
bf16 = false

[report]
title = "pretrained experiment"
include = ["{repo}/results/pong/agents/dqn"]
"""


def test_experiment_with_pretrained_agent_and_model(tmp_path, capsys):
    """[agents] pretrained plays instead of a trained dqn, [models] pretrained is scored and planned over,
    [evaluate] draw draws one decision, [report] include adds a folder: on real Pong frames, then skipped."""
    out = tmp_path / "run"
    config = write(tmp_path / "pretrained.toml", PRETRAINED.format(out=out, repo=REPO))
    assert main(["experiment", str(config)]) == 0
    lines = step_lines(capsys.readouterr().out)
    assert [line.split(" done in ")[0] for line in lines if " done in " in line] == [
        "[experiment 1/6] collect", "[experiment 2/6] eval-model", "[experiment 3/6] evaluate dqn",
        "[experiment 4/6] evaluate tree-shipped-d1", "[experiment 5/6] plan tree-shipped-d1", "[experiment 6/6] report"]
    metrics = json.loads((out / "prediction/metrics.json").read_text())
    assert metrics["models"] == ["shipped", "shipped (shuffled actions)", "copy_last"]
    evaluation = json.loads((out / "evaluation/tree-shipped-d1/evaluation.json").read_text())
    assert evaluation["agent_path"] == str(REPO / "pretrained/pong/dqn.pt")
    assert evaluation["dynamics"] == str(REPO / "pretrained/pong/gan-fast.pt")
    assert evaluation["max_episode_steps"] == 30 and evaluation["episodes"] == 1
    assert evaluation["dynamics_precision"] == "fp32"  # [evaluate] bf16 = false; the DQN alone has no model
    assert json.loads((out / "evaluation/dqn/evaluation.json").read_text())["dynamics_precision"] is None
    plan = json.loads((out / "plan/plan.json").read_text())["info"]
    assert plan["dynamics"] == str(REPO / "pretrained/pong/gan-fast.pt") and plan["depth"] == 1
    assert plan["command"] == f"gantree experiment {config} --only plan"
    page = (out / "report.html").read_text()
    assert "pretrained experiment" in page and "DQN + tree d=1 over gan" in page
    assert '<h2 id="plan">' in page and str(REPO / "results/pong/agents/dqn") in page
    assert main(["experiment", str(config)]) == 0
    again = step_lines(capsys.readouterr().out)
    assert len(again) == 6 and all(" skipped: complete (" in line for line in again), again
    # Without the cap the games were played with, the evaluations are stale (the protocol's cap is 27,000).
    uncapped = write(tmp_path / "uncapped.toml", PRETRAINED.format(out=out, repo=REPO).replace(
        "max_episode_steps = 30\n", ""))
    assert main(["experiment", str(uncapped), "--dry-run"]) == 0
    lines = step_lines(capsys.readouterr().out)
    assert status_of(lines, "evaluate dqn") == "run: stale: made with other settings (max_episode_steps); making it again"
    # Another precision asked for the learned model: its games are played again, the DQN's are not.
    in_bf16 = write(tmp_path / "bf16.toml", PRETRAINED.format(out=out, repo=REPO).replace("bf16 = false", "bf16 = true"))
    assert main(["experiment", str(in_bf16), "--dry-run"]) == 0
    lines = step_lines(capsys.readouterr().out)
    assert status_of(lines, "evaluate tree-shipped-d1") == (
        "run: stale: made with other settings (dynamics_precision); making it again")
    assert status_of(lines, "evaluate dqn").startswith("skip: complete")
    tree_json = out / "evaluation/tree-shipped-d1/evaluation.json"  # as written before the precision was recorded
    older = {k: v for k, v in json.loads(tree_json.read_text()).items() if k != "dynamics_precision"}
    tree_json.write_text(json.dumps(older))
    assert main(["experiment", str(in_bf16), "--dry-run"]) == 0
    assert status_of(step_lines(capsys.readouterr().out), "evaluate tree-shipped-d1").startswith("skip: complete")
    # A stopped evaluation whose settings have changed since is played again, not refused (no --overwrite here).
    dqn = out / "evaluation/dqn"
    (dqn / "evaluation.json").unlink()
    head, *games = (dqn / "episodes.jsonl").read_text().splitlines()
    header = json.loads(head)
    header["settings"]["settings"]["max_episode_steps"] = 25
    (dqn / "episodes.jsonl").write_text("\n".join([json.dumps(header), *games]) + "\n")
    assert main(["experiment", str(config), "--only", "evaluate"]) == 0
    assert "its games were played with other settings" in capsys.readouterr().out
    assert json.loads((dqn / "evaluation.json").read_text())["max_episode_steps"] == 30
    # More [evaluate] episodes extend the finished evaluations: game 0 is kept as played, only game 1 is new.
    first_game = (dqn / "episodes.jsonl").read_text().splitlines()[1]
    more = write(tmp_path / "more.toml", PRETRAINED.format(out=out, repo=REPO).replace(
        "[evaluate]\nepisodes = 1\n", "[evaluate]\nepisodes = 2\n"))
    assert main(["experiment", str(more), "--only", "evaluate"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("resuming, 1 of 2 games already played") == 2, printed  # the DQN's and the tree's
    log = (dqn / "episodes.jsonl").read_text().splitlines()
    assert len(log) == 3 and log[1] == first_game and json.loads(log[2])["episode"] == 1
    extended = json.loads((dqn / "evaluation.json").read_text())
    assert extended["episodes"] == 2 and extended["max_episode_steps"] == 30


# --- (b) a tiny pipeline, end to end ------------------------------------------------------------------
def test_tiny_experiment_runs_then_skips_everything(tmp_path, capsys):
    out = tmp_path / "run"
    config = write(tmp_path / "tiny.toml", TINY.format(out=out))

    assert main(["experiment", str(config), "--dry-run"]) == 0
    planned = step_lines(capsys.readouterr().out)
    assert len(planned) == 10 and all(" run: " in line for line in planned), planned
    assert not out.exists()  # a dry run writes nothing

    assert main(["experiment", str(config)]) == 0
    first = capsys.readouterr().out
    done = [line for line in step_lines(first) if " done in " in line]
    assert len(done) == 10, first
    assert re.search(r"\[experiment 1/10\] collect done in \d+\.\d s", first)
    for path in ("data/meta.json", "models/gan/model.pt", "models/l2/summary.json", "prediction/metrics.json",
                 "figures/figure3.png", "figures/rollout.gif", "agents/dqn-seed0/model.pt",
                 "agents/dqn+tree-seed0/summary.json", "evaluation/dqn/evaluation.json",
                 "evaluation/tree-gan-d1/evaluation.json", "report.html", "experiment.toml"):
        assert (out / path).exists(), path
    metrics = json.loads((out / "prediction/metrics.json").read_text())
    assert metrics["models"] == ["gan", "l2", "copy_last"] and set(metrics["metrics"]["gan"]) == {"1", "2"}
    evaluation = json.loads((out / "evaluation/tree-gan-d1/evaluation.json").read_text())
    assert (evaluation["planner"], evaluation["model"]) == ("tree", "gan") and evaluation["depth"] == 1 and evaluation["episodes"] == 1
    assert evaluation["command"] == f"gantree experiment {config} --only evaluate" and evaluation["git_revision"]
    figures = json.loads((out / "figures/figures.json").read_text())
    assert figures["checkpoint"] == str(out / "models/gan/model.pt") and figures["git_revision"]
    tree_run = json.loads((out / "agents/dqn+tree-seed0/config.json").read_text())
    assert (tree_run["planner"], tree_run["dynamics"], tree_run["n_step"]) == ("tree", str(out / "models/gan/model.pt"), 3)
    page = (out / "report.html").read_text()
    assert "tiny experiment" in page
    assert "DQN + tree d=1 over gan" in page and "data:image/gif;base64" in page

    # Again: every step is complete, nothing runs.
    assert main(["experiment", str(config)]) == 0
    second = step_lines(capsys.readouterr().out)
    assert len(second) == 10 and all(" skipped: complete (" in line for line in second), second
    # Runs trained where bf16 resolved otherwise (another CPU or a GPU): with the config's auto precision
    # they stand in the one they began in, not refused.
    run_config = out / "agents/dqn-seed0/config.json"
    original = run_config.read_text()
    saved = json.loads(original)
    run_config.write_text(json.dumps({**saved, "bf16": not saved["bf16"]}))
    assert main(["experiment", str(config), "--only", "train-agent", "--dry-run"]) == 0
    assert status_of(step_lines(capsys.readouterr().out), "train-agent dqn-seed0").startswith("skip: complete")
    run_config.write_text(original)

    # `gantree report` reads what the experiment wrote.
    assert main(["report", str(out / "prediction"), str(out / "evaluation"), str(out / "agents"),
                 "--out", str(tmp_path / "again.html")]) == 0
    assert "DQN + tree d=1 over gan" in (tmp_path / "again.html").read_text()

    # The page records its title and sources: a new [report] title makes it again; a [report] path naming a
    # file of the user's is refused and the file kept.
    retitled = write(tmp_path / "retitled.toml", TINY.format(out=out).replace('"tiny experiment"', '"renamed"'))
    assert main(["experiment", str(retitled), "--only", "report", "--dry-run"]) == 0
    assert status_of(step_lines(capsys.readouterr().out), "report") == \
        "run: stale: made with other settings (title); making it again"
    notes = write(tmp_path / "notes.html", "<html><body>my own notes</body></html>")
    elsewhere = write(tmp_path / "elsewhere.toml", TINY.format(out=out) + f'path = "{notes}"\n')
    assert main(["experiment", str(elsewhere), "--only", "report"]) == 1
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and f"{notes} exists and is not a gantree report" in error, error
    assert notes.read_text() == "<html><body>my own notes</body></html>"

    # Plan logic on the finished run (dry runs only): a newer GAN makes what was made from it stale ...
    later = os.stat(out / "report.html").st_mtime + 10
    os.utime(out / "models/gan/model.pt", (later, later))
    assert main(["experiment", str(config), "--dry-run"]) == 0
    lines = step_lines(capsys.readouterr().out)
    for name in ("eval-model", "figures", "evaluate tree-gan-d1"):
        assert status_of(lines, name).startswith("run: stale: ") and "models/gan/model.pt is newer" in \
            status_of(lines, name), lines
    assert status_of(lines, "report").startswith("run: the steps above (re)make its inputs")
    for name in ("collect", "train-model gan", "train-agent dqn+tree-seed0", "evaluate dqn"):
        assert status_of(lines, name).startswith("skip: complete"), lines

    # ... more iterations resume the models, more steps the dataset ...
    more = write(tmp_path / "more.toml", TINY.format(out=out).replace("iterations = 6", "iterations = 9")
                 .replace("steps = 2500", "steps = 2600"))
    assert main(["experiment", str(more), "--dry-run"]) == 0
    lines = step_lines(capsys.readouterr().out)
    assert "resume: partial: 2,500 of 2,600 agent steps" in lines[0]
    assert "resume: partial: resuming from ckpt-00000006.pt" in lines[1]

    # ... and other agent settings are refused, naming the folder and the setting.
    other = write(tmp_path / "other.toml", TINY.format(out=out).replace("n_step = 3", "n_step = 2"))
    assert main(["experiment", str(other), "--only", "train-agent"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "agents/dqn-seed0 holds a run with other settings" in error
    assert "(n_step)" in error
    assert (out / "experiment.toml").read_text() == config.read_text()  # a refused config is not recorded as the run's

    # A stopped DQN + tree run is not resumed over a GAN trained further since it started (newer, above).
    for name in ("summary.json", "model.pt"):
        (out / "agents/dqn+tree-seed0" / name).unlink()
    assert main(["experiment", str(config), "--only", "train-agent", "--dry-run"]) == 0
    assert status_of(step_lines(capsys.readouterr().out), "train-agent dqn+tree-seed0").startswith(
        "fails: " + str(out / "agents/dqn+tree-seed0") + ": its planner's model")


def test_missing_inputs_are_one_line_errors(tmp_path, capsys):
    config = write(tmp_path / "tiny.toml", TINY.format(out=tmp_path / "run"))
    assert main(["experiment", str(config), "--only", "evaluate"]) == 1
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1
    assert "evaluate dqn: " in error and "agents/dqn-seed0/model.pt is missing" in error and "--only train-agent" in error
    assert main(["experiment", str(config), "--only", "train-model"]) == 1
    assert "data/meta.json is missing" in capsys.readouterr().err
    assert main(["experiment", str(config), "--only", "evaluate", "--dry-run"]) == 0
    assert "blocked: evaluate dqn" in capsys.readouterr().out
    assert not (tmp_path / "run").exists()


# --- (c) bad configs ----------------------------------------------------------------------------------
@pytest.mark.parametrize("text,needles", [
    ('game = "pong"\nfoo = 1\n', ["unknown key 'foo'"]),
    ('game = "pong"\n[colect]\nsteps = 10\n', ["unknown section 'colect'", "did you mean 'collect'"]),
    ('game = "pong"\n[agents]\nseed = [0]\n', ["[agents] unknown key 'seed'", "seeds"]),
    ('game = "pong"\n[collect]\nsteps = "many"\n', ["[collect] steps must be an integer, got 'many'"]),
    ('game = "pong"\n[collect]\nsteps = true\n', ["[collect] steps must be an integer"]),
    ('game = "pong"\n[agents]\nseeds = [0, "one"]\n', ["[agents] seeds: 'one' is not an integer"]),
    ('game = "pong"\n[agents]\nepsilon_fraction = "x"\n', ["[agents] epsilon_fraction must be a number"]),
    ('game = "pongg"\n', ["game: unknown game 'pongg'", "closest: pong"]),
    ('game = "pong"\n[models]\ntrain = ["gan", "gann"]\n', ["[models] train: 'gann' is not one of"]),
    ('game = "pong"\n[models]\niterations = 0\n', ["[models] (gan): iterations must be positive"]),
    ('game = "pong"\n[evaluate]\nplanners = [{ dynamics = "mathieu" }]\n', ["planners[0] dynamics: 'mathieu'"]),
    ('game = "pong"\n[evaluate]\nplanners = [{ dynamics = "none", depth = 2 }]\n', ["planners[0]: depth"]),
    ('game = "pong"\n[models]\ntrain = ["l2"]\n[evaluate]\nplanners = []\n', ["dqn+tree", "no gan"]),
    ('game = "pong"\n[agents]\nn_step = 0\n', ["[agents]: n_step must be in 1..100"]),
    ('game = "pong"\n[models]\npretrained = [{ name = "gan", path = "x.pt" }]\n', ["pretrained name 'gan' is taken"]),
    ('game = "pong"\n[models]\npretrained = [{ name = "copy_last", path = "x.pt" }]\n',
     ["pretrained name 'copy_last' is taken"]),  # eval-model's name for its copy-last baseline
    ('game = "pong"\n[models]\npretrained = [{ name = "a b", path = "x.pt" }]\n', ["pretrained name 'a b'"]),
    ('game = "pong"\n[models]\npretrained = ["x.pt"]\n', ["pretrained must be a list of tables like"]),
    # the default planners (none in the TOML) are checked too
    ('game = "pong"\n[evaluate]\ndraw = "dqn"\n', ["[evaluate] draw: 'dqn' is not the label of a tree planner",
                                                    "tree-gan-d1"]),
    ('game = "pong"\n[agents]\nvariants = []\n[evaluate]\nplanners = [{ dynamics = "none" }]\n',
     ["give [agents] pretrained"]),
    ('game = "pong"\n[evaluate]\nepisodes = 0\n', ["[evaluate] episodes must be >= 1"]),
    ('game = "pong"\n[evaluate]\nplanners = [{ dynamics = "gan", simulations = 8 }]\n',
     ["planners[0]: simulations is an option of planner = \"mcts\", not 'tree'"]),
    ('game = "pong"\n[evaluate]\nplanners = [{ dynamics = "gan", planner = "mcts", simulations = 0 }]\n',
     ["planners[0] simulations must be >= 1, got 0"]),
    ('game = "pong"\n[evaluate]\nplanners = [{ dynamics = "gan", planner = "consensus" }]\n',
     ["planner 'consensus' needs members", "gantree evaluate --planner consensus"]),
    ('game = "pong"\n[evaluate]\nplanners = [{ dynamics = "none", planner = "mcts" }]\n',
     ["planner 'mcts' needs a model; dynamics = \"none\" is the DQN alone"]),
    ('game = "pong"\nseed = -1\n', ["seed: seed must be a non-negative integer, got -1"]),
    ('game = "pong"\n[report]\npath = "data/meta.json"\n', ["[report] path 'data/meta.json'", "a .html file"]),
    ('scale = "cpu"\n', ["missing key 'game'"]),
    ('game = "pong\n', ["not valid TOML"]),
])
def test_bad_config_exits_2_with_one_line(tmp_path, capsys, text, needles):
    config = write(tmp_path / "bad.toml", text)
    assert main(["experiment", str(config), "--dry-run"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and error.startswith(f"gantree: error: {config}: "), error
    for needle in needles:
        assert needle in error, error


def test_an_out_or_a_pretrained_file_that_is_not_the_experiments_is_refused(tmp_path, capsys):
    """out must be the experiment's own folder (or new), and a pretrained file a checkpoint of its kind and of
    the config's game: each a one-line error before any step runs, in a dry run too; nothing is written."""
    def refused(text, *needles):
        config = write(tmp_path / "c.toml", text)
        assert main(["experiment", str(config), "--dry-run"]) == 2
        error = capsys.readouterr().err.strip()
        assert len(error.splitlines()) == 1 and error.startswith(f"gantree: error: {config}: "), error
        for needle in needles:
            assert needle in error, error

    pretrained = PRETRAINED.format(out=tmp_path / "run", repo=REPO)
    refused(pretrained.replace("pretrained/pong/dqn.pt", "pretrained/breakout/dqn.pt"),
            "[agents] pretrained", "is an agent of breakout, the config's game is pong")
    refused(pretrained.replace("pretrained/pong/gan-fast.pt", "pretrained/pong/dqn.pt"),
            "[models] pretrained 'shipped'", "an agent checkpoint, expected a dynamics one")
    (tmp_path / "afile").write_text("mine")
    refused(PRETRAINED.format(out=tmp_path / "afile", repo=REPO), "is a file, not a folder")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "meta.json").write_text("{}")  # another command's output
    refused(PRETRAINED.format(out=tmp_path / "data", repo=REPO), "holds no experiment (no experiment.toml)")
    assert not (tmp_path / "run").exists() and sorted(p.name for p in (tmp_path / "data").iterdir()) == ["meta.json"]
    assert (tmp_path / "afile").read_text() == "mine"
    own = tmp_path / "own"  # a config kept in its own out folder is that folder's, not another command's
    own.mkdir()
    assert main(["experiment", str(write(own / "c.toml", PRETRAINED.format(out=own, repo=REPO))), "--dry-run"]) == 0


def test_missing_config_file_exits_2(tmp_path, capsys):
    assert main(["experiment", str(tmp_path / "nope.toml")]) == 2
    assert "no such config file" in capsys.readouterr().err


def test_which_evaluations_the_experiment_extends(tmp_path):
    """A stopped evaluation resumes; a finished one asked for more games is extended only where its log records
    the model files' digests (an older log could not tell a retrained agent); an unreadable one is made again."""
    from gantree.experiment import _resumable_evaluation

    out = tmp_path / "evaluation"
    out.mkdir()
    assert not _resumable_evaluation(out, 2)  # nothing played
    header = {"settings": {"seed": 0, "agent_sha1": "abc", "dynamics_sha1": None}}
    (out / "episodes.jsonl").write_text(json.dumps(header) + "\n" + json.dumps({"episode": 0}) + "\n")
    assert _resumable_evaluation(out, 2)  # stopped: resumed
    (out / "evaluation.json").write_text(json.dumps({"episodes": 1}))
    assert _resumable_evaluation(out, 2) and not _resumable_evaluation(out, 1)
    (out / "episodes.jsonl").write_text(json.dumps({"settings": {"seed": 0}}) + "\n")  # before the digests
    assert not _resumable_evaluation(out, 2)
    (out / "episodes.jsonl").write_text(json.dumps(header) + "\n")
    for unreadable in ("{not json", "[1, 2]"):
        (out / "evaluation.json").write_text(unreadable)
        assert not _resumable_evaluation(out, 2)


def test_the_report_stage_reads_what_the_report_reads(tmp_path, capsys):
    """The report is stale when any file it reads changes (a curves.json of an [report] include here) or
    is removed, and a folder of nothing but a curves.json is something to report."""
    import shutil
    import time

    from gantree.experiment import report_step

    include = tmp_path / "kept"
    include.mkdir()
    evaluations = [{"agent_steps": 1000 * k, "frames": 4000 * k, "score_mean": -21.0 + k, "scores": [-21.0 + k]}
                   for k in (1, 2)]
    curves = include / "curves.json"
    curves.write_text(json.dumps([{"game": "pong", "agent": "DQN", "seed": 0, "folder": "gone/dqn-seed0",
                                   "finished": True, "evaluations": evaluations}]))
    text = f'game = "pong"\nout = "{tmp_path / "run"}"\n[report]\ninclude = ["{include}"]\n'
    exp = load_config(write(tmp_path / "report.toml", text))
    step = report_step(exp, [])
    assert step.status().action == "run"
    step.run(step.status())
    capsys.readouterr()
    assert step.status().action == "skip"
    time.sleep(0.01)
    curves.write_text(curves.read_text().replace("-20.0", "-19.0"))
    assert step.status().reason == f"stale: {curves} is newer; making it again"
    step.run(step.status())
    shutil.copy(REPO / "results/pong/agents/dqn/evaluation.json", include / "evaluation.json")
    step.run(step.status())
    assert step.status().action == "skip"
    (include / "evaluation.json").unlink()
    assert step.status().reason == "stale: made with other settings (files); making it again"


def test_pretrained_paths_take_shipped_names_as_the_commands_do(tmp_path, monkeypatch):
    """[agents] pretrained = "pong" and a [models] pretrained path "pong/gan" name the shipped files; a file of
    that name in the current folder is still the file."""
    from gantree.experiment_config import input_path
    from gantree.files import file_digest

    monkeypatch.chdir(tmp_path)
    for name, kind, file in (("pong", "agent", "dqn.pt"), ("pong/gan", "dynamics", "gan.pt")):
        found = input_path(name, kind)
        assert found.is_absolute() and file_digest(found) == file_digest(REPO / "pretrained" / "pong" / file)
    assert input_path("pong") == tmp_path / "pong"  # a path the config reads, not a model
    (tmp_path / "pong").write_text("mine")
    assert input_path("pong", "agent") == tmp_path / "pong"

