"""The measurement scripts of scripts/ on real frames."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # where dataclasses look a module's classes up
    spec.loader.exec_module(module)
    return module


def test_ghost_error_classes_and_errors_on_real_ms_pacman_frames():
    ghost_error = load_script("ghost_error")
    played = ghost_error.play(games=1, seed=900, max_steps=120)
    game = played[0]
    assert game["frames"].shape == (121, 84, 84) and game["masks"].shape == (121, 3, 84, 84)
    masks = game["masks"]
    # The classes are disjoint; ghosts and Ms. Pac-Man are small and present in most frames.
    assert not (masks[:, 0] & masks[:, 1]).any() and not (masks[:, 0] & masks[:, 2]).any()
    assert 0 < masks[:, 0].mean() < 0.05 and 0 < masks[:, 1].mean() < 0.02 and masks[:, 2].mean() > 0.7
    assert masks[:, 0].any(axis=(1, 2)).mean() > 0.9
    data = ghost_error.windows(played, count=30, horizon=3, seed=0)
    assert data["frames"].shape == (30, 4, 84, 84) and data["actions"].shape == (30, 4)
    assert data["truth"].shape == (30, 3, 84, 84) and data["masks"].shape == (30, 4, 3, 84, 84)
    classes = ghost_error.step_masks(data["masks"], 1)
    perfect = ghost_error.class_errors(data["truth"][:, 0], data["truth"][:, 0], classes)
    assert all(perfect[c]["mse"] == 0 for c in ghost_error.CLASSES)
    copy = ghost_error.class_errors(data["frames"][:, -1], data["truth"][:, 0], classes)
    # Copy-last errs where things move: far more per pixel on the ghosts than on the maze.
    assert copy["ghosts"]["mse"] > 20 * copy["rest"]["mse"]
    assert np.isclose(sum(copy[c]["error_share"] for c in ghost_error.CLASSES), 1.0, atol=0.05)  # score rows: rest


def test_ghost_error_action_effect_is_where_the_action_moves_the_prediction():
    from gantree.models.learned import load_dynamics

    ghost_error = load_script("ghost_error")
    data = ghost_error.windows(ghost_error.play(games=1, seed=901, max_steps=80), count=12, horizon=1, seed=0)
    shares = ghost_error.action_effect(load_dynamics("pretrained/ms_pacman/gan.pt"), data, batch=6)
    assert set(shares) == set(ghost_error.CLASSES) and 0.9 < sum(shares.values()) <= 1.0 + 1e-9
    # Per pixel the action changes the prediction most where Ms. Pac-Man is.
    classes = ghost_error.step_masks(data["masks"], 1).float().mean(dim=(0, 2, 3))
    density = {c: shares[c] / float(classes[i]) for i, c in enumerate(ghost_error.CLASSES)}
    assert density["ms_pacman"] > density["rest"]


def test_ensemble_rules_by_hand_and_on_real_states(tmp_path):
    """The widened rule trusts a margin only beyond tau + k * the members' spread; an ensemble of one model
    twice is that model (its mean and consensus rows equal the member's), and its values are cached."""
    from gantree.planner_benchmark import StateSetConfig, load_states, make_states

    ensemble = load_script("ensemble_rules")
    member_scores = np.array([[[0.0, 1.0, 0.0], [0.0, 0.2, 0.0]], [[0.0, 1.0, 0.0], [0.0, -0.1, 0.0]]])
    greedy = np.array([0, 0])
    assert ensemble.widened_actions(member_scores, greedy, 0.0, 0.0).tolist() == [1, 1]  # mean margins 1, 0.05
    assert ensemble.widened_actions(member_scores, greedy, 0.0, 1.0).tolist() == [1, 0]  # spread 0, 0.15
    assert ensemble.widened_actions(member_scores, greedy, 1.0, 0.0).tolist() == [0, 0]  # margin 1 is not > 1

    states_folder = tmp_path / "states"
    make_states(StateSetConfig("pretrained/pong/dqn.pt", count=8, depths=(1,), states_per_game=2, stride=3,
                               seed=7000, max_game_steps=100), states_folder, progress=False)
    gan = "pretrained/pong/gan-fast.pt"
    out = tmp_path / "ensemble"
    assert ensemble.main(["--states", str(states_folder), "--dynamics", gan, gan, "--out", str(out)]) == 0
    saved = json.loads((out / "ensemble.json").read_text())["rows"]
    rows = {row["rule"].split(":")[0].split(" (")[0]: row for row in saved}
    for rule in ("mean", "consensus of the members' fitted rules"):
        assert rows[rule]["regret"] == rows["member 0"]["regret"], rule
        assert rows[rule]["fit"]["regret"] == rows["member 0"]["fit"]["regret"], rule
    assert rows["DQN alone"]["override_rate"] == 0.0
    states = load_states(states_folder)
    cached = np.load(next(out.glob("values-*-d1.npz")))["values"]
    assert cached.shape == (len(states), 6) and np.isfinite(cached).all()
    assert ensemble.main(["--states", str(states_folder), "--dynamics", gan, "--out", str(out)]) == 2  # one model

    # --values-from: an eval-planner's fp32 values of the member, nothing planned again, its fitted rule found.
    from gantree.planner_benchmark import EvalPlannerConfig, run_eval_planner

    bench = run_eval_planner(EvalPlannerConfig(states=states_folder, out=tmp_path / "bench", dynamics=[gan], depth=[1],
                                               bf16=False, quiet=True))
    fitted = bench["rows"][0]["test"]["fitted"]
    reused = tmp_path / "reused"
    assert ensemble.main(["--states", str(states_folder), "--dynamics", gan, gan, "--values-from",
                          str(tmp_path / "bench"), "--out", str(reused)]) == 0
    assert not list(reused.glob("values-*.npz"))
    saved = json.loads((reused / "ensemble.json").read_text())
    assert saved["command"].startswith("python scripts/ensemble_rules.py --states") and saved["git_revision"]
    member = saved["rows"][1]
    assert member["rule"].startswith("member 0") and member["regret"] == fitted["regret"]
    assert ensemble.main(["--states", str(states_folder), "--dynamics", gan, gan, "--values-from",
                          str(tmp_path / "nowhere"), "--out", str(reused)]) == 2


def test_export_model_writes_the_generator_of_a_training_checkpoint(breakout_dataset, tmp_path):
    import torch

    from gantree.errors import UsageError
    from gantree.models.learned import load_dynamics
    from gantree.training.dynamics import TrainModelConfig, train_model

    train_model(TrainModelConfig(data=breakout_dataset, out=tmp_path / "run", preset="tiny", iterations=2,
                                 eval_every=2, eval_windows=16, progress=False))
    export = load_script("export_model")
    checkpoint = tmp_path / "run" / "checkpoints" / "ckpt-00000002.pt"
    assert export.main([str(checkpoint), str(tmp_path / "small.pt")]) == 0
    small, full = load_dynamics(tmp_path / "small.pt", device="cpu"), load_dynamics(tmp_path / "run" / "model.pt", device="cpu")
    for mine, theirs in zip(small.generator.state_dict().values(), full.generator.state_dict().values(), strict=True):
        assert torch.equal(mine, theirs)  # the run's own export at its last iteration
    assert (tmp_path / "small.pt").stat().st_size < checkpoint.stat().st_size / 2
    with pytest.raises(UsageError, match="exists"):
        export.main([str(checkpoint), str(tmp_path / "small.pt")])


def test_benchmark_vs_play_reproduces_its_results_table(capsys):
    """results/benchmark-vs-play.md holds the script's output as it stands on the committed results, and
    each pair reads the rule its name says (the shipped planning.pt rules: Pong w 0.5 tau 0.001, Breakout
    w 0.7 tau 0)."""
    script = load_script("benchmark_vs_play")
    script.main()
    printed = capsys.readouterr().out.strip().splitlines()
    recorded = (ROOT / "results" / "benchmark-vs-play.md").read_text()
    assert len(printed) > 10 and "\n".join(printed) in recorded  # the whole output, in order, as one block
    pong = script.benchmark_figures("pong", "twenty-games/benchmark.json", ("pretrained/pong/gan-agent.pt", 2), "fitted")
    breakout = script.benchmark_figures("breakout", "benchmark.json", ("pretrained/breakout/gan.pt", 1), "fitted")
    assert (pong["blend"], pong["tie_tolerance"], breakout["blend"], breakout["tie_tolerance"]) == (0.5, 0.001, 0.7, 0.0)


def test_benchmark_vs_play_ranks_regrets_of_one_state_protocol_and_samples_p_above_eight_points():
    """Regrets from sticky-action state sets are not ranked with paper-protocol ones; the permutation p-value
    is exact up to 8 points (rho 1 over 4: 2 of 24 orderings) and sampled above (rho 1 over 10: ~2 / 10!)."""
    script = load_script("benchmark_vs_play")
    # the state set's own record: its label is only read for an ensemble json, which keeps none
    assert script.state_protocol("pong", "multistep/machado-d2-rules/benchmark.json", "any label") == "machado"
    assert script.state_protocol("pong", "twenty-games/benchmark.json", "20 sticky games") == "paper"
    assert script.state_protocol("breakout", "ensemble/pair.json", "DQN's play") == "paper"
    rho, p = script.spearman_exact([1, 2, 3, 4], [10, 20, 30, 40])
    assert rho == pytest.approx(1.0) and p == pytest.approx(2 / 24)
    rho, p = script.spearman_exact(list(range(10)), list(range(10)))
    assert rho == pytest.approx(1.0) and p == pytest.approx(1 / 100_001, rel=0.5)  # ~2 / 10! + the observed one
    rho, p = script.spearman_exact(list(range(9)), [3, 1, 4, 1, 5, 9, 2, 6, 5])
    assert 0.1 < p <= 1.0


def test_compare_agents_pairs_games_by_env_seed_and_refuses_other_games(tmp_path, capsys):
    """Game k of --seed S is env seed S + k (a pooled row lists its games' env seeds): two evaluations pair on
    the seeds they share; the tests' p-values are scipy's on those scores; another game is refused."""
    from scipy import stats

    script = load_script("compare_agents")

    def evaluation(name, scores, seed=0, games=None, game="pong", noop_max=30, distinct=None):
        folder = tmp_path / name
        folder.mkdir()
        data = {"game": game, "protocol": "paper", "seed": seed, "scores": scores, "noop_max": noop_max,
                "distinct_games": len(scores) if distinct is None else distinct}
        (folder / "evaluation.json").write_text(json.dumps({**data, **({"games": games} if games else {})}))
        return folder

    a = evaluation("a", [5.0, 7.0, 9.0, 4.0], seed=2)  # env seeds 2-5
    b = evaluation("b", [1.0, 2.0, 3.0, 4.0, 6.0, 8.0])  # env seeds 0-5
    result = script.compare(script.read_played(a), script.read_played(b))
    assert result["paired"] == {"games": 4, "above": 3, "below": 1, "level": 0,  # against b's 3, 4, 6, 8
                                "wilcoxon_p": stats.wilcoxon([2.0, 3.0, 3.0, -4.0]).pvalue}
    assert result["welch_p"] == stats.ttest_ind([5, 7, 9, 4], [1, 2, 3, 4, 6, 8], equal_var=False).pvalue
    assert result["difference"] == 6.25 - 4.0
    apart = evaluation("c", [1.0, 2.0], seed=100)
    assert "paired" not in script.compare(script.read_played(apart), script.read_played(b))
    # A pooled row from --seed 3 and --seed 5 (as pool_evaluations writes it: seed 3, games its env seeds 3-6)
    pooled = evaluation("pooled", [6.0, 1.0, 2.0, 3.0], seed=3, games=[3, 4, 5, 6])
    assert script.compare(script.read_played(pooled), script.read_played(b))["paired"]["games"] == 3  # seeds 3-5
    assert script.main([str(a), str(evaluation("breakout", [1.0, 2.0], game="breakout"))]) == 2
    assert "compare agents on one game" in capsys.readouterr().err
    assert script.main([str(a), str(tmp_path / "none")]) == 2
    assert "no evaluation.json" in capsys.readouterr().err
    # Games played under other conditions do not pair, whatever their seeds: refused.
    assert script.main([str(a), str(evaluation("no-noops", [1.0, 2.0, 3.0], noop_max=0))]) == 2
    assert "other conditions (noop_max 30 / 0)" in capsys.readouterr().err
    # A row that replays games: compared, with a caution that its tests count the replays.
    assert script.main([str(evaluation("replayed", [3.0, 3.0, 3.0, 5.0], distinct=2)), str(b)]) == 0
    assert "holds 2 distinct games of 4" in capsys.readouterr().out
    # On the committed rows: BeamRider's fitted rule under sticky actions against the DQN (results/beam_rider/README.md)
    assert script.main([str(ROOT / "results/beam_rider/agents/tree-fitted-d1-machado-pooled"),
                        str(ROOT / "results/beam_rider/agents/dqn-machado")]) == 0
    printed = capsys.readouterr().out
    assert "Welch p = 0.00519" in printed and "below in 9" in printed


def test_path_lambda_is_the_tree_at_one_and_the_depth_one_tree_at_zero(tmp_path):
    """On real Pong states: lambda 1 gives the depth-2 tree's root values (what eval-planner plans), lambda 0
    the depth-1 tree's over the same model (in the depth-2 tree's units); the values are planned once per OUT."""
    from gantree.agents import load_agent
    from gantree.planner_benchmark import BenchmarkedSearch, StateSetConfig, load_states, make_states, plan_states

    script = load_script("path_lambda")
    states_folder = tmp_path / "states"
    make_states(StateSetConfig("pretrained/pong/dqn.pt", count=8, depths=(2,), states_per_game=2, stride=5,
                               seed=7100, max_game_steps=120), states_folder, progress=False)
    gan, out = "pretrained/pong/gan-fast.pt", tmp_path / "lambda"
    assert script.main(["--states", str(states_folder), "--dynamics", gan, "--out", str(out)]) == 0
    paths = dict(np.load(out / "values.npz"))
    states, qnet = load_states(states_folder), load_agent("pretrained/pong/dqn.pt").qnet
    assert paths["leaves"].shape == (8, 6, 6) and paths["first"].shape == (8, 6)
    # bf16=False: the script's default precision (None would be the CPU's native one, bf16 on some)
    tree = plan_states(states, qnet, BenchmarkedSearch(gan, 2, bf16=False), progress=False).values
    assert np.array_equal(script.root_values(paths, 1.0), tree)
    depth_one = plan_states(states, qnet, BenchmarkedSearch(gan, 1, bf16=False), progress=False).values
    np.testing.assert_allclose(script.root_values(paths, 0.0) * paths["gamma"], depth_one, rtol=1e-6, atol=1e-6)
    rows = json.loads((out / "path-lambda.json").read_text())["rows"]
    assert [row["lambda"] for row in rows[:-1]] == list(script.LAMBDAS) and rows[-1]["lambda"] in script.LAMBDAS
    stamp = (out / "values.npz").stat().st_mtime_ns
    assert script.main(["--states", str(states_folder), "--dynamics", gan, "--out", str(out)]) == 0
    assert (out / "values.npz").stat().st_mtime_ns == stamp  # nothing planned again
    assert script.main(["--states", str(states_folder), "--dynamics", "pretrained/pong/gan.pt", "--out", str(out)]) == 2


def test_confidence_gate_by_hand_and_on_a_real_benchmark(tmp_path):
    """The gate keeps an override only where the DQN's own Q of it is within kappa of its best; with kappa inf
    it is the plain fitted rule, whose figures it reproduces from a finished eval-planner folder."""
    from gantree.planner_benchmark import EvalPlannerConfig, StateSetConfig, make_states, run_eval_planner

    gate = load_script("confidence_gate")
    q = np.array([[1.0, 0.9, 0.0], [1.0, 0.0, 0.5]])
    chosen, greedy = np.array([1, 1]), np.array([0, 0])
    assert gate.gated_actions(q, chosen, greedy, 0.2).tolist() == [1, 0]  # gaps 0.1 and 1.0
    assert gate.gated_actions(q, chosen, greedy, float("inf")).tolist() == [1, 1]

    states_folder = tmp_path / "states"
    make_states(StateSetConfig("pretrained/pong/dqn.pt", count=8, depths=(1,), states_per_game=2, stride=3,
                               seed=7000, max_game_steps=100), states_folder, progress=False)
    bench = run_eval_planner(EvalPlannerConfig(states=states_folder, out=tmp_path / "bench", quiet=True, bf16=False,
                                               dynamics=["pretrained/pong/gan-fast.pt"], depth=[1]))
    out = tmp_path / "gate"
    assert gate.main(["--benchmark", str(tmp_path / "bench"), "--out", str(out)]) == 0
    saved = json.loads((out / "confidence-gate.json").read_text())
    row = saved["rows"][0]
    benchmark_figures = bench["rows"][0]["test"]["fitted"]  # beside its blend and tie_tolerance
    assert row["test"]["fitted"] == {k: benchmark_figures[k] for k in row["test"]["fitted"]}
    assert row["fit"]["gated"]["regret"] <= row["fit"]["fitted"]["regret"] + 1e-12  # the grid holds the plain rule
    assert saved["command"].startswith("python scripts/confidence_gate.py --benchmark") and saved["git_revision"]
    assert gate.main(["--benchmark", str(tmp_path / "nowhere")]) == 2
    other = tmp_path / "other-states"  # same size, other games: not the set the benchmark measured
    make_states(StateSetConfig("pretrained/pong/dqn.pt", count=8, depths=(1,), states_per_game=2, stride=3,
                               seed=8000, max_game_steps=100), other, progress=False)
    assert gate.main(["--benchmark", str(tmp_path / "bench"), "--states", str(other)]) == 2


def test_partial_games_pairs_with_the_dqn_by_env_seed(tmp_path, capsys):
    """A row played from --seed 8 is compared with the DQN's games of env seeds 8 and 9, not its games 0 and 1;
    a seed the DQN row lacks is a one-line error."""
    script = load_script("partial_games")
    row = tmp_path / "row"
    row.mkdir()
    games = [{"episode": k, "score": 21.0, "length": 100, "truncated": False, "game_sha1": f"g{k}",
              "planned_decisions": 100, "overrides": 10} for k in range(2)]
    (row / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in [{"settings": {"seed": 8}}, *games]) + "\n")
    dqn = tmp_path / "dqn"
    dqn.mkdir()
    (dqn / "evaluation.json").write_text(json.dumps({"seed": 0, "scores": [21.0] * 8 + [19.0, 20.0]}))
    assert script.main([str(row), "--dqn", str(dqn)]) == 0
    assert "the DQN on the same env seeds 19.5" in capsys.readouterr().out
    (dqn / "evaluation.json").write_text(json.dumps({"seed": 0, "scores": [21.0] * 9}))
    assert script.main([str(row), "--dqn", str(dqn)]) == 2
    assert "holds no game of env seed 9 (game 1 of" in capsys.readouterr().err


def test_partial_games_takes_a_one_game_dqn_row_and_a_log_without_fingerprints(tmp_path, capsys):
    """Games are paired one by one: a DQN row of one game is enough; a game log from before the game_sha1
    fingerprint prints no distinct count rather than a KeyError."""
    script = load_script("partial_games")
    row = tmp_path / "row"
    row.mkdir()
    games = [{"episode": 0, "score": 21.0, "length": 100, "truncated": False, "planned_decisions": 100, "overrides": 10}]
    (row / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in [{"settings": {"seed": 3}}, *games]) + "\n")
    dqn = tmp_path / "dqn"
    dqn.mkdir()
    (dqn / "evaluation.json").write_text(json.dumps({"seed": 3, "scores": [19.0]}))
    assert script.main([str(row), "--dqn", str(dqn)]) == 0
    out = capsys.readouterr().out
    assert "the DQN on the same env seeds 19.0" in out and "distinct" not in out
    compare = load_script("compare_agents")
    with pytest.raises(ValueError, match="1 game\\(s\\); a comparison needs 2 or more"):
        compare.read_played(dqn)


def test_every_committed_evaluation_md_is_the_row_of_its_evaluation_json(tmp_path, capsys):
    """Every committed evaluation.md is what the code renders from the evaluation.json beside it
    (``scripts/agents_table.py --write-md`` writes them again); a stale one names itself."""
    from gantree.agent_evaluation import AGENT_TABLE_HEADER, agent_table_row

    folders = sorted(path.parent for path in ROOT.glob("results/**/evaluation.json"))
    assert len(folders) > 50
    stale = [str(f.relative_to(ROOT)) for f in folders if (f / "evaluation.md").read_text()
             != AGENT_TABLE_HEADER + agent_table_row(json.loads((f / "evaluation.json").read_text())) + "\n"]
    assert stale == [], f"stale: run python scripts/agents_table.py --write-md {' '.join(stale)}"
    # --write-md rewrites a copy's stale row (and only the row: the numbers are the json's).
    copy = tmp_path / "dqn"
    copy.mkdir()
    source = ROOT / "results" / "pong" / "agents" / "dqn"
    (copy / "evaluation.json").write_text((source / "evaluation.json").read_text())
    (copy / "evaluation.md").write_text("| old |\n")
    tool = load_script("agents_table")
    assert tool.main(["--write-md", str(copy)]) == 0
    assert (copy / "evaluation.md").read_text() == (source / "evaluation.md").read_text()
    assert tool.main(["--write-md", "--pool", str(tmp_path / "p"), str(copy)]) == 2
    capsys.readouterr()


def test_agents_table_names_each_rows_folder_on_request(capsys):
    tool = load_script("agents_table")
    agents = ROOT / "results" / "pong" / "agents"
    assert tool.main(["--name-folders", str(agents / "dqn-machado"), str(agents / "dqn-machado-pooled20")]) == 0
    rows = capsys.readouterr().out.strip().splitlines()[2:]
    assert [row.split(" | ")[1] for row in rows] == ["DQN, machado protocol [dqn-machado]",
                                                     "DQN, machado protocol [dqn-machado-pooled20]"]
    unnamed = [(agents / name / "evaluation.md").read_text().strip().splitlines()[2]
               for name in ("dqn-machado", "dqn-machado-pooled20")]
    assert [row.split(" | ")[2:] for row in rows] == [line.split(" | ")[2:] for line in unnamed]  # the same numbers


def fake_agent_checkpoint(path: Path, agent_steps: int) -> Path:
    """A minimal agent training checkpoint (what export_agent.py reads of one), without training an agent."""
    import torch

    from gantree.envs import env_settings
    from gantree.training.checkpoint import save_checkpoint

    return save_checkpoint({"kind": "agent", "qnet": {}, "weights": {"w": torch.zeros(2)},
                            "env": env_settings("pong").to_dict(), "train_config": {}, "gantree_version": "test",
                            "counters": {"agent_steps": agent_steps, "gradient_steps": 7}}, path)


def test_export_agent_names_the_evaluation_steps_for_a_checkpoint_between_them(tmp_path, capsys):
    """A checkpoint of the 10-minute timer (no evaluation at its step), missing arguments and a missing file
    are one-line errors with exit 2, not tracebacks; a checkpoint taken at an evaluation is exported."""
    from gantree.training.checkpoint import load_checkpoint

    script = load_script("export_agent")
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("\n".join(json.dumps(r) for r in [
        {"event": "train", "agent_steps": 50}, {"event": "eval", "agent_steps": 100, "score_mean": -20.0},
        {"event": "eval", "agent_steps": 200, "score_mean": -19.0}]) + "\n")
    between = fake_agent_checkpoint(tmp_path / "ckpt-150.pt", 150)
    assert script.main([str(between), str(metrics), str(tmp_path / "out.pt")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err and "150" in err and "100, 200" in err
    assert script.main([str(tmp_path / "none.pt"), str(metrics), str(tmp_path / "out.pt")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such checkpoint" in err
    with pytest.raises(SystemExit) as exit_:
        script.main([str(between)])
    assert exit_.value.code == 2 and "required: metrics, out" in capsys.readouterr().err
    at_eval = fake_agent_checkpoint(tmp_path / "ckpt-200.pt", 200)
    assert script.main([str(at_eval), str(metrics), str(tmp_path / "out.pt")]) == 0
    assert json.loads(load_checkpoint(tmp_path / "out.pt", kind="agent")["final_eval"])["score_mean"] == -19.0
    assert script.main([str(at_eval), str(tmp_path / "none.jsonl"), str(tmp_path / "again.pt")]) == 2
    assert "none.jsonl: cannot read the run's metrics" in capsys.readouterr().err
    # the exported model.pt itself (no run counters) is named for what it is
    assert script.main([str(tmp_path / "out.pt"), str(metrics), str(tmp_path / "again.pt")]) == 2
    assert "no training checkpoint (no counters)" in capsys.readouterr().err


def test_export_model_missing_checkpoint_is_a_one_line_error(tmp_path):
    """load_checkpoint's CheckpointError (a GantreeError, not a UsageError) is a one-line error, exit 2."""
    import subprocess

    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "export_model.py"), str(tmp_path / "none.pt"),
                           str(tmp_path / "out.pt")], capture_output=True, text=True)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr == f"export_model: error: {tmp_path / 'none.pt'}: no such checkpoint\n"


def test_partial_games_refuses_a_dqn_row_played_otherwise_and_a_folder_without_a_game_log(tmp_path, capsys):
    """A DQN row of another game, protocol, epsilon or no-op limit is refused (its env seeds do not start the same
    games), as compare_agents.py refuses it; a folder without episodes.jsonl is a one-line error."""
    script = load_script("partial_games")
    row = tmp_path / "row"
    row.mkdir()
    env = {"game": "pong", "protocol": "paper", "max_episode_steps": 27000}
    games = [{"episode": k, "score": 21.0, "length": 100, "truncated": False, "game_sha1": f"g{k}",
              "planned_decisions": 100, "overrides": 10} for k in range(2)]
    head = {"settings": {"seed": 0, "noop_max": 30, "epsilon": 0.0, "settings": env}}
    (row / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in [head, *games]) + "\n")
    alike = {"game": "pong", "protocol": "paper", "seed": 0, "scores": [20.0, 19.0, 18.0], "noop_max": 30,
             "epsilon": 0.0, "max_episode_steps": 27000}
    for name, change, named in [("same", {}, None), ("breakout", {"game": "breakout"}, "breakout"),
                                ("machado", {"protocol": "machado"}, "machado"), ("eps", {"epsilon": 0.01}, "epsilon"),
                                ("noops", {"noop_max": 0}, "noop_max 30 / 0")]:
        dqn = tmp_path / name
        dqn.mkdir()
        (dqn / "evaluation.json").write_text(json.dumps({**alike, **change}))
        code = script.main([str(row), "--dqn", str(dqn)])
        printed = capsys.readouterr()
        if named is None:
            assert code == 0 and "the DQN on the same env seeds 19.5" in printed.out
        else:
            assert code == 2 and named in printed.err and printed.err.count("\n") == 1, name
    assert script.main([str(tmp_path / "same")]) == 2  # a DQN folder: no game log
    assert capsys.readouterr().err == f"error: {tmp_path / 'same'} holds no game log (episodes.jsonl)\n"
    assert script.main([str(row), "--dqn", str(tmp_path / "nowhere")]) == 2
    assert "no evaluation.json" in capsys.readouterr().err


def test_path_lambda_q_history_of_one_keeps_no_past_frame():
    """The depth-1 node's Q input is the last q_history - 1 real frames and the predicted one: none of the real
    frames for a Q-network of history 1 (``frames[-0:]`` would be all of them)."""
    script = load_script("path_lambda")
    frames = np.arange(4 * 2 * 2, dtype=np.uint8).reshape(4, 2, 2)
    assert script.past_frames(frames, 1).shape == (0, 2, 2)
    assert np.array_equal(script.past_frames(frames, 4), frames[1:])
    assert np.array_equal(script.past_frames(frames, 2), frames[3:])


def test_compare_agents_says_so_where_both_rows_have_no_variance(tmp_path, capsys):
    """Two rows of one score each (all-21 Pong games) have no noise to weigh their difference against: said in
    words, not as nan."""
    script = load_script("compare_agents")

    def evaluation(name, scores):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "evaluation.json").write_text(json.dumps({"game": "pong", "protocol": "paper", "seed": 0,
                                                            "scores": scores}))
        return folder

    a, b, c = evaluation("a", [21.0] * 4), evaluation("b", [21.0] * 3), evaluation("c", [20.0] * 3)
    assert script.main([str(a), str(b)]) == 0
    printed = capsys.readouterr().out
    assert "nan" not in printed and "A - B: +0.0: both rows score 21 in every game (no variance)" in printed
    assert script.main([str(a), str(c)]) == 0
    printed = capsys.readouterr().out
    assert "nan" not in printed and "A - B: +1.0: A scores 21 and B 20 in every game (no variance" in printed
    assert script.compare(script.read_played(a), script.read_played(c))["welch_p"] is None


def test_confidence_gate_malformed_benchmark_is_a_one_line_error(tmp_path, capsys):
    """A benchmark json without its states, rows or a row's fields, or whose values file lacks a row's values,
    is a one-line error naming what is missing (exit 2), not a KeyError traceback."""
    gate = load_script("confidence_gate")
    row = {"dynamics": "gan.pt", "depth": 1, "values": "gan-d1", "q_scale": 0.99,
           "fitted": {"blend": 0.5, "tie_tolerance": 0.0}}
    whole = {"states": str(tmp_path / "states"), "rows": [row], "fit_states": 4, "test_states": 4}
    np.savez(tmp_path / "b-values.npz", other=np.zeros((8, 6)))
    for change, named in [({"states": None}, "'states'"), ({"rows": None}, "'rows'"),
                          ({"rows": [{**row, "q_scale": None}]}, "'q_scale'"),
                          ({"rows": [{k: v for k, v in row.items() if k != "fitted"}]}, "'fitted'"),
                          ({}, "holds no values 'gan-d1'")]:
        bench = {k: v for k, v in {**whole, **change}.items() if v is not None}
        if "rows" in bench:
            bench["rows"] = [{k: v for k, v in r.items() if v is not None} for r in bench["rows"]]
        (tmp_path / "b.json").write_text(json.dumps(bench))
        assert gate.main(["--benchmark", str(tmp_path / "b.json")]) == 2, named
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and named in err, err
    (tmp_path / "b.json").write_text("[1, 2]")
    assert gate.main(["--benchmark", str(tmp_path / "b.json")]) == 2
    assert "not a finished eval-planner benchmark" in capsys.readouterr().err


def test_movement_sampler_measures_real_pong_frames_and_draws_its_crops(pong_dataset, tmp_path):
    """On Pong's random play little of the frame moves, no clip changes half the screen, the per-game threshold
    accepts a tenth of the crops and returns crops that move more than random ones; a screen-wide flip is a
    fully changed clip, a still one none; the crops are drawn."""
    from gantree.data import open_dataset
    from gantree.data.windows import Windows

    sampler = load_script("movement_sampler")
    windows = Windows(open_dataset(pong_dataset), "train", history=4, action_history=0)
    row = sampler.measure(windows, 400, 0)
    assert 0 < row["moving px"] < 0.05 and row["half-frame clips"] == 0.0
    assert abs(row["32x32, game's p90: accept"] - 0.1) < 0.02 and row["32x32, game's p90: focus"] > 1.5
    still = np.zeros((2, 4, 8, 8), dtype=np.uint8)
    flipped = still.copy()
    flipped[1, 2:] = 255  # the second clip's screen changes at its third frame
    assert sampler.changed_share(flipped, flipped[:, -1]).tolist() == [0.0, 1.0]
    sampler.draw_crops(windows, str(tmp_path / "pong-crops.png"), "pong", count=4, scored=400)
    from PIL import Image

    assert Image.open(tmp_path / "pong-crops.png").size[0] > 300


def test_flash_error_splits_the_error_by_screen_change_and_band_by_hand_and_on_real_frames(breakout_dataset, tmp_path,
                                                                                           capsys):
    """By hand: a window whose screen changed (all its error) and one that did not (error only in the ship rows);
    on real frames the copy-last reference's groups add up to the whole error and the files are written."""
    flash = load_script("flash_error")
    last = np.zeros((2, 84, 84), np.uint8)
    truth = last.copy()
    truth[0] = 200  # the screen flashed
    truth[1, 66:72] = 10  # the ship's rows
    assert flash.changed_share(last, truth).tolist() == [1.0, pytest.approx(6 * 84 / 84**2)]
    figures = flash.group_errors(last, truth, np.array([True, False]))
    squared = 200.0**2 * 84 * 84, 100.0 * 6 * 84
    assert figures["screen change"]["error_share"] == pytest.approx(squared[0] / sum(squared))
    assert figures["the rest"]["psnr_pooled"] == pytest.approx(10 * np.log10(255**2 / (squared[1] / 84**2)))
    assert figures["ship rows"]["error_share"] == pytest.approx(squared[1] / sum(squared))
    assert figures["score rows"]["psnr_pooled"] == figures["lives rows"]["psnr_pooled"] == flash.EXACT_DB
    out = tmp_path / "flash"
    assert flash.main([str(ROOT / "pretrained" / "breakout" / "l2.pt"), "--names", "l2", "--data", str(breakout_dataset),
                       "--windows", "40", "--out", str(out)]) == 0
    result = json.loads((out / "flash-error.json").read_text())
    for name in ("l2", "copy_last"):
        groups = result["errors"][name]
        assert sum(groups[g]["error_share"] for g in flash.GROUPS) == pytest.approx(1.0)
        assert sum(groups[g]["window_share"] for g in flash.GROUPS) == pytest.approx(1.0)
    assert (out / "flash-error.md").read_text() in capsys.readouterr().out
    by_action = result["screen_change_by_action"]  # Breakout's 4 actions, all played at random
    assert len(by_action) == 4 and all(0.0 <= share <= 1.0 for share in by_action)


def test_scale_share_measures_how_far_the_added_scale_moves_real_frames(breakout_dataset, capsys):
    """An added scale at zero moves nothing (exact); a constant +4 levels on its output moves every pixel 4
    levels but those clipped at 255; a generator without a --refine-maps scale is refused with one line."""
    import torch

    from gantree.data import open_dataset
    from gantree.models.learned import GeneratorDynamics
    from gantree.models.multiscale import GeneratorConfig, MultiScaleGenerator

    share = load_script("scale_share")
    batch = open_dataset(breakout_dataset).windows("train", history=4, action_history=2).sample(
        8, np.random.default_rng(0), movement=False, movement_threshold=0.0)
    generator = MultiScaleGenerator(GeneratorConfig(scales=(2, 1, 1), feature_maps=((8,), (8,), (8,)),
                                                    kernel_sizes=((3, 3),) * 3, num_actions=4)).eval()
    figures = share.measure(GeneratorDynamics(generator, "grown", bf16=False), batch)
    assert figures["last_vs_before"] == share.EXACT_DB
    assert figures["last_vs_truth"] == figures["before_vs_truth"]
    with torch.no_grad():
        generator.nets[-1][-1].bias.fill_(4 / 127.5)
    last = np.asarray(batch["frames"])[:, -1].astype(np.float64)  # the untrained generator is copy-last
    expected = 10 * np.log10(255.0**2 / (np.minimum(last + 4, 255) - last).__pow__(2).mean())
    assert share.measure(GeneratorDynamics(generator, "grown", bf16=False), batch)["last_vs_before"] == pytest.approx(
        expected, abs=0.05)
    flat = MultiScaleGenerator(GeneratorConfig(scales=(2, 1), feature_maps=((8,), (8,)), kernel_sizes=((3, 3),) * 2,
                                               num_actions=4))
    with pytest.raises(ValueError, match="no --refine-maps scale"):
        share.measure(GeneratorDynamics(flat, "flat", bf16=False), batch)
    with pytest.raises(SystemExit, match="l2.pt: the generator's last two scales are not both at full resolution"):
        share.main([str(ROOT / "pretrained" / "breakout" / "l2.pt"), "--data", str(breakout_dataset), "--windows", "4"])


def test_action_effect_by_hand_on_real_counterfactual_pong_frames(pong_counterfactual, pong_dataset, capsys,
                                                                  tmp_path):
    """The emulator's own frames draw all of the action's change, copy-last none; the same-frame share is
    the pairs whose true frames match; a dataset without siblings, or an --out that
    holds results, is a one-line error."""
    from gantree.data.episodes import open_dataset

    action_effect = load_script("action_effect")
    data = action_effect.windows(open_dataset(pong_counterfactual), "train", count=40, seed=0, first=3)
    truth = data["next_frames"]
    count, actions = truth.shape[:2]
    assert data["frames"].shape == (count, 4, 84, 84) and count == 40
    taken = data["actions"][:, -1]
    same = [(truth[k, b] == truth[k, taken[k]]).all() for k in range(count) for b in range(actions) if b != taken[k]]
    copy_last = np.repeat(data["frames"][:, -1:], actions, axis=1)
    noisy = np.clip(truth.astype(np.int16) + (np.arange(truth.size).reshape(truth.shape) % 3) - 1, 0, 255)
    result = action_effect.measure(data, {"emulator": noisy.astype(np.uint8), "copy_last": copy_last})
    assert result["pairs"] == count * (actions - 1)
    assert result["same_frame_share"] == pytest.approx(np.mean(same))
    assert 0 < result["same_frame_share"] < 1  # random Pong: the paddle moves in some states, not in others
    copy = result["models"]["copy_last"]
    assert copy["drawn_share"] == 0 and copy["shuffle_gain"] == 0 and copy["same_frame_gain"] == 0
    emulator = result["models"]["emulator"]
    assert emulator["drawn_share"] == pytest.approx(1, abs=0.2) and emulator["shuffle_gain"] > 3
    assert emulator["counterfactual_psnr"] > 45 and abs(emulator["same_frame_gain"]) < 0.5
    with pytest.raises(SystemExit) as stop:
        action_effect.main([str(ROOT / "pretrained/pong/gan.pt"), "--data", str(pong_dataset)])
    error = capsys.readouterr().err
    assert stop.value.code == 2 and "holds no counterfactual frames" in error and len(error.splitlines()) == 1
    earlier = tmp_path / "effect"
    earlier.mkdir()
    (earlier / "action-effect.json").write_text("{}")
    with pytest.raises(SystemExit) as stop:  # refused before any model runs; the earlier file stays
        action_effect.main([str(ROOT / "pretrained/pong/gan.pt"), "--data", str(pong_counterfactual),
                            "--out", str(earlier)])
    error = capsys.readouterr().err
    assert stop.value.code == 2 and "--overwrite" in error and len(error.splitlines()) == 1
    assert (earlier / "action-effect.json").read_text() == "{}"
