"""The decision rule (blend w, trust margin tau), planning defaults in checkpoints, and the offline
planning benchmark (`gantree eval-planner`) on real Pong states."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gantree.agents import load_agent
from gantree.benchmark_table import by_value_cell, overrides_cell, precision_cell
from gantree.errors import GantreeError, UsageError
from gantree.models.learned import load_dynamics
from gantree.planner_benchmark import (
    BenchmarkedSearch,
    EvalPlannerConfig,
    StateSetConfig,
    decision_metrics,
    export_planning,
    fit_rule,
    load_states,
    make_states,
    run_eval_planner,
    select_states,
)
from gantree.planning.tree import TreeSearchConfig, choose_actions, decision_scores
from tests.test_planning import VALUES, PathDynamics, PathQ, blank_history, planner

PONG_DQN = "pretrained/pong/dqn.pt"
PONG_GAN = "pretrained/pong/gan.pt"

# ---------------------------------------------------------------------------------------------
# The decision rule
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("blend,action", [(1.0, 1), (0.8, 1), (0.5, 0), (0.0, 0)])
def test_blend_mixes_the_dqn_q_with_the_tree_values(blend, action):
    # Depth 1: the tree values [0.5, 0.9, 0.1]; the DQN prefers action 0 (Q = [1, 0, 0]).
    q = PathQ(3, VALUES, root_q=[1.0, 0.0, 0.0])
    plan = planner(PathDynamics(), q, 3, depth=1, blend=blend, tie_tolerance=0.0).plan(blank_history())
    expected = blend * np.array([0.5, 0.9, 0.1]) + (1 - blend) * np.array([1.0, 0.0, 0.0]) / 0.99
    assert plan.scores.tolist() == pytest.approx(expected.tolist(), rel=1e-6)
    assert plan.root_values.tolist() == pytest.approx([0.5, 0.9, 0.1], rel=1e-6)  # the tree's, unblended
    assert plan.action == action and plan.greedy_action == 0 and plan.overrode == (action != 0)


def test_trust_margin_keeps_the_dqn_action_unless_the_tree_is_clearly_better():
    q = PathQ(3, VALUES, root_q=[1.0, 0.0, 0.0])  # tree: action 1 beats the DQN's action 0 by 0.4
    assert planner(PathDynamics(), q, 3, depth=1, tie_tolerance=0.39).plan(blank_history()).action == 1
    assert planner(PathDynamics(), q, 3, depth=1, tie_tolerance=0.41).plan(blank_history()).action == 0


def test_choose_actions_by_hand():
    scores = np.array([[0.1, 0.5, 0.45], [0.3, 0.3, 0.1], [0.2, 0.6, 0.6]])
    greedy = np.array([2, 0, 0])
    assert choose_actions(scores, greedy, 0.0).tolist() == [1, 0, 1]  # ties go to the DQN, else the lowest
    assert choose_actions(scores, greedy, 0.06).tolist() == [2, 0, 1]
    assert choose_actions(scores, greedy, 0.5).tolist() == [2, 0, 0]
    assert decision_scores(np.array([1.0]), np.array([2.0]), 0.25, 0.5).tolist() == [0.25 * 2 + 0.75 * 2.0]
    with pytest.raises(GantreeError, match="non-finite decision scores .* in 1 of 3 states"):
        choose_actions(np.where([[False, True, False], [False] * 3, [False] * 3], np.nan, scores), greedy, 0.0)
    with pytest.raises(UsageError, match="tie tolerance must be a number >= 0, got nan"):
        choose_actions(scores, greedy, float("nan"))  # it would tie nothing, not even the best: all action 0


@pytest.mark.parametrize("options,message", [({"blend": 1.5}, "blend must be in"), ({"tie_tolerance": -1}, "tie_tolerance"),
                                             ({"depth": 10**6}, "depth must be an integer in 1..64")])
def test_bad_rule_options(options, message):
    with pytest.raises(UsageError, match=message):
        TreeSearchConfig(**options)


# ---------------------------------------------------------------------------------------------
# Planning defaults stored with a model
# ---------------------------------------------------------------------------------------------


def test_planning_defaults_are_stored_with_the_model_and_used_by_load_agent(tmp_path):
    path = export_planning(PONG_GAN, tmp_path / "planning.pt", {"depth": 2, "blend": 0.3, "tie_tolerance": 0.01})
    assert load_dynamics(path).planning_defaults == {"depth": 2, "blend": 0.3, "tie_tolerance": 0.01}
    assert load_dynamics(PONG_GAN).planning_defaults is None
    config = load_agent(PONG_DQN, planner="tree", dynamics=path).planner.config
    assert (config.depth, config.blend, config.tie_tolerance) == (2, 0.3, 0.01)
    config = load_agent(PONG_DQN, planner="tree", dynamics=path, blend=0.5).planner.config
    assert (config.depth, config.blend, config.tie_tolerance) == (2, 0.5, 0.01)  # explicit arguments win
    # Another depth than the stored one: its own fitted rule where there is one, else the library's.
    config = load_agent(PONG_DQN, planner="tree", dynamics=path, depth=1).planner.config
    assert (config.depth, config.blend, config.tie_tolerance) == (1, 1.0, 0.02)
    per_depth = export_planning(PONG_GAN, tmp_path / "per-depth.pt", {
        "depth": 2, "blend": 0.3, "tie_tolerance": 0.01, "by_depth": {"1": {"blend": 0.6, "tie_tolerance": 0.0}}})
    config = load_agent(PONG_DQN, planner="tree", dynamics=per_depth, depth=1).planner.config
    assert (config.depth, config.blend, config.tie_tolerance) == (1, 0.6, 0.0)
    config = load_agent(PONG_DQN, planner="tree", dynamics=PONG_GAN).planner.config
    assert (config.depth, config.blend, config.tie_tolerance) == (1, 1.0, 0.02)  # the library's defaults


def test_the_benchmarks_stored_rule_is_the_one_an_agent_plays(tmp_path):
    """The "stored" row scores what load_agent would play: the tree the rule fitted at its depth, MCTS the
    rule of the file's own depth at any maximum depth."""
    from gantree.planner_benchmark import stored_planning_defaults, stored_rule

    per_depth = export_planning(PONG_GAN, tmp_path / "per-depth.pt", {
        "depth": 1, "blend": 0.3, "tie_tolerance": 0.0, "by_depth": {"2": {"blend": 0.9, "tie_tolerance": 0.1}}})
    defaults = stored_planning_defaults(per_depth)
    for name, depth in (("tree", 1), ("tree", 2), ("mcts", 1), ("mcts", 2)):
        config = load_agent(PONG_DQN, planner=name, depth=depth, dynamics=per_depth).planner.config
        assert stored_rule(defaults, depth, name) == (config.blend, config.tie_tolerance), (name, depth)
    assert stored_rule(defaults, 2, "mcts") == (0.3, 0.0) and stored_rule(defaults, 2) == (0.9, 0.1)


def test_benchmark_rows_name_the_precision_the_cpu_plans_in(monkeypatch):
    """On a machine with a bf16 GPU and a CPU without native bf16, the benchmark (which plans on the CPU)
    labels its rows fp32, as its models run: a later --values-from finds them."""
    import gantree.planner_benchmark as benchmark
    import gantree.precision as precision

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(precision, "native_bf16", lambda device: torch.device(device).type == "cuda")
    assert precision.resolve_bf16(None) is True  # the trainers' default would pick the GPU's
    assert benchmark.benchmark_precision(None) == "fp32"
    assert benchmark.benchmark_precision(True) == "bf16" and benchmark.benchmark_precision(False) == "fp32"


def test_malformed_planning_defaults_are_refused(tmp_path):
    from gantree.training.checkpoint import CheckpointError

    path = export_planning(PONG_GAN, tmp_path / "bad.pt", {"depth": 2, "blend": 3.0, "tie_tolerance": 0.01})
    with pytest.raises(CheckpointError, match="out of range"):
        load_dynamics(path)


# ---------------------------------------------------------------------------------------------
# The benchmark's figures
# ---------------------------------------------------------------------------------------------


def test_decision_metrics_by_hand():
    oracle = np.array([[1.0, 0.5, 0.2], [0.3, 0.9, 0.1], [0.2, 0.2, 0.5]])
    greedy = np.array([0, 0, 2])
    chosen = np.array([1, 1, 2])
    m = decision_metrics(chosen, greedy, oracle)
    # The oracle's actions: 0, 1, 2. Regrets: 0.5, 0, 0 (the DQN's: 0, 0.6, 0).
    assert m["regret"] == pytest.approx(0.5 / 3) and m["dqn_regret"] == pytest.approx(0.2)
    assert m["regret_ratio"] == pytest.approx((0.5 / 3) / 0.2)
    assert m["agreement"] == pytest.approx(2 / 3)
    assert m["opportunity_states"] == 1 and m["opportunity_agreement"] == 1.0  # state 1
    assert m["risk_keep"] == 0.5  # states 0 and 2: left the oracle's action in state 0
    assert m["override_rate"] == pytest.approx(2 / 3)
    assert m["override_precision"] == 0.5  # state 1's override is better, state 0's is not
    assert m["neutral_override_rate"] == 0.0 and m["effective_override_precision"] == 0.5
    # A fourth state whose override picks a twin (the oracle values it exactly as the DQN's action).
    m = decision_metrics(np.append(chosen, 1), np.append(greedy, 0), np.vstack([oracle, [0.4, 0.4, 0.1]]))
    assert m["override_rate"] == 0.75 and m["neutral_override_rate"] == 0.25
    assert m["override_precision"] == pytest.approx(1 / 3) and m["effective_override_precision"] == 0.5
    assert overrides_cell(m) == "75.0% (25.0% neutral)" and precision_cell(m) == "33.3% (50.0% effective)"
    # Risk states 0, 2, 3: state 3 left the oracle's action for its twin, which keeps it by value.
    assert m["risk_keep"] == pytest.approx(1 / 3) and m["risk_zero_regret"] == pytest.approx(2 / 3)
    assert m["opportunity_zero_regret"] == 1.0
    assert by_value_cell(m, "risk") == "33.3% (66.7% by value)" and by_value_cell(m, "opportunity") == "100.0%"
    twins = decision_metrics(np.array([1]), np.array([0]), np.array([[0.4, 0.4, 0.1]]))
    assert twins["effective_override_precision"] is None and precision_cell(twins) == "0.0% (all neutral)"
    big = decision_metrics(np.array([0]), np.array([0]), np.array([[5.0, 5.00003, 1.0]]))  # a float tie at |v| 5
    assert big["risk_keep"] == big["risk_zero_regret"] == 1.0
    old = {k: v for k, v in m.items() if k not in ("neutral_override_rate", "effective_override_precision")}
    assert overrides_cell(old) == "75.0%" and precision_cell(old) == "33.3%"  # rows from before the count


@pytest.fixture(scope="module")
def pong_states(tmp_path_factory):
    folder = tmp_path_factory.mktemp("states") / "pong"
    cfg = StateSetConfig(PONG_DQN, count=24, depths=(1,), states_per_game=6, stride=3, seed=7000,
                         max_game_steps=200)
    make_states(cfg, folder, progress=False)
    return folder


def test_state_set_holds_real_labelled_states(pong_states):
    states = load_states(pong_states)
    assert states.frames.shape == (24, 4, 84, 84) and states.frames.dtype == np.uint8
    assert states.actions.shape == (24, 3) and states.q.shape == (24, 6) and states.oracle[1].shape == (24, 6)
    assert sorted(set(states.game.tolist())) == [0, 1, 2, 3]
    assert states.meta["config"]["gamma"] == 0.99  # the agent's own discount, recorded resolved
    assert len(states.split("fit")) == len(states.split("test")) == 12
    # The stored Q is the agent's on the stored frames.
    qnet = load_agent(PONG_DQN).qnet
    assert np.allclose(qnet.q_values(torch.from_numpy(states.frames)).numpy(), states.q, atol=1e-5)
    # The oracle labels are r + gamma max Q(next stack), by hand on the emulator: game 0 replayed as the set
    # played it (its env seed and epsilon-greedy draws), each action tried from a snapshot at every kept state.
    from gantree.envs import AtariEnv
    from gantree.playing import evaluation_settings

    cfg = StateSetConfig(**{k: v for k, v in states.meta["config"].items() if k in ("agent", "count", "seed",
                            "stride", "states_per_game", "epsilon", "max_game_steps", "protocol", "noop_max")})
    agent = load_agent(PONG_DQN)
    env = AtariEnv(evaluation_settings(agent.settings, cfg.protocol, cfg.max_game_steps, cfg.noop_max))
    rng, kept = np.random.default_rng([cfg.seed, 0]), np.flatnonzero(states.game == 0)
    observation, _ = env.reset(seed=cfg.seed)
    frames = np.repeat(observation[None], 4, axis=0)
    for step in range(int(states.step[kept[-1]]) + 1):
        q = qnet.q_values(torch.from_numpy(frames[None]))[0].float().numpy()
        if step % cfg.stride == 0:
            index = kept[step // cfg.stride]
            assert np.array_equal(states.frames[index], frames)  # the same game, state for state
            snapshot, by_hand = env.clone_state(), []
            for action in range(6):
                env.restore_state(snapshot)
                following, reward, terminated, _, _ = env.step(action)
                after = np.concatenate([frames[1:], following[None]])
                future = 0.0 if terminated else float(qnet.q_values(torch.from_numpy(after[None]))[0].max())
                by_hand.append(reward + 0.99 * future)
            env.restore_state(snapshot)
            np.testing.assert_allclose(states.oracle[1][index], by_hand, rtol=0, atol=1e-5)
        action = int(rng.integers(6)) if rng.random() < cfg.epsilon else int(q.argmax())
        observation = env.step(action)[0]
        frames = np.concatenate([frames[1:], observation[None]])
    assert len(kept) == 6 and np.abs(states.oracle[1] - states.q).max() > 1e-4  # labels are not the Q-values
    with pytest.raises(UsageError, match="already holds a state set"):
        make_states(StateSetConfig(PONG_DQN, count=4, depths=(1,)), pong_states, progress=False)


def test_a_truncated_state_set_is_a_one_line_error(pong_states, tmp_path):
    """A states.npz cut short (a copy that stopped part way) names the folder, not a zipfile traceback."""
    import shutil

    cut = tmp_path / "cut"
    shutil.copytree(pong_states, cut)
    whole = (cut / "states.npz").read_bytes()
    (cut / "states.npz").write_bytes(whole[:500])
    with pytest.raises(UsageError, match=r"cut: not a readable state set \(BadZipFile"):
        load_states(cut)


def test_a_state_set_is_labelled_at_the_agents_own_discount(tmp_path):
    """An agent trained at gamma 0.9 gets its states labelled at 0.9 (recorded), not at 0.99."""
    from gantree.checkpoints import load_checkpoint

    state = load_checkpoint(PONG_DQN, kind="agent")
    state["train_config"] = json.dumps({**json.loads(state["train_config"]), "gamma": 0.9})
    torch.save(state, tmp_path / "dqn-0.9.pt")
    settings = dict(count=2, depths=(1,), states_per_game=2, stride=1, seed=7000, max_game_steps=20)
    low = make_states(StateSetConfig(str(tmp_path / "dqn-0.9.pt"), **settings), tmp_path / "low", progress=False)
    usual = make_states(StateSetConfig(PONG_DQN, **settings), tmp_path / "usual", progress=False)
    assert low.meta["config"]["gamma"] == 0.9 and usual.meta["config"]["gamma"] == 0.99
    assert np.array_equal(low.frames, usual.frames)  # the same play, labelled at another discount
    assert not np.allclose(low.oracle[1], usual.oracle[1])


def test_select_states_takes_every_nth_and_checks_the_depths(pong_states):
    states = load_states(pong_states)
    third = select_states(states, 3, [1], pong_states)
    assert len(third) == 8 and np.array_equal(third.frames, states.frames[::3])
    assert np.array_equal(third.oracle[1], states.oracle[1][::3]) and np.array_equal(third.game, states.game[::3])
    assert select_states(states, 1, [], pong_states) is states
    with pytest.raises(UsageError, match="--every must be >= 1, got 0"):
        select_states(states, 0, [1], pong_states)
    with pytest.raises(UsageError, match=r"labelled at depths \[1\], not \[2\]"):
        select_states(states, 2, [1, 2], pong_states)


def test_planning_the_states_resumes_where_it_stopped(pong_states, tmp_path, monkeypatch):
    """A stopped plan_states resumes from its partial values: it plans only the states left, to the values an
    unstopped run gives; a partial file made with other settings is planned again; a finished benchmark
    leaves no partial values behind."""
    import gantree.planner_benchmark as benchmark

    states, qnet = load_states(pong_states), load_agent(PONG_DQN).qnet
    whole = benchmark.plan_states(states, qnet, BenchmarkedSearch(PONG_GAN, 1, bf16=False), progress=False)
    real, planned, stop = benchmark.benchmark_planner, [], {"at": 10}

    def counted(*args, **kwargs):
        name, model, search = real(*args, **kwargs)
        plan = search.plan

        def plan_one(*a, **k):
            if len(planned) == stop["at"]:
                raise KeyboardInterrupt
            planned.append(1)
            return plan(*a, **k)

        search.plan = plan_one
        return name, model, search

    monkeypatch.setattr(benchmark, "benchmark_planner", counted)
    path = tmp_path / "partial" / "row0.npz"

    def run(key):
        return benchmark.plan_states(states, qnet, BenchmarkedSearch(PONG_GAN, 1, bf16=False), progress=False,
                                     partial=benchmark.PartialValues(path, key, every_seconds=0))

    with pytest.raises(KeyboardInterrupt):
        run({"model": "gan"})
    stop["at"], planned[:] = None, []
    resumed = run({"model": "gan"})
    assert len(planned) == len(states) - 10
    np.testing.assert_allclose(resumed.values, whole.values, atol=1e-6)
    planned[:] = []
    run({"model": "another"})
    assert len(planned) == len(states)
    monkeypatch.undo()
    out = tmp_path / "bench"
    run_eval_planner(EvalPlannerConfig(states=pong_states, out=out, depth=[1], quiet=True, dynamics=["copy"]))
    assert (out / "benchmark.json").exists() and not (out / "partial").exists()

def test_eval_planner_end_to_end(pong_states, tmp_path, monkeypatch):
    cfg = EvalPlannerConfig(states=pong_states, out=tmp_path / "bench", dynamics=["copy", PONG_GAN], depth=[1],
                            quiet=True, export=tmp_path / "planning.pt", bf16=False)
    with pytest.raises(UsageError, match="first --dynamics"):
        run_eval_planner(cfg)
    cfg.dynamics = [PONG_GAN, "copy"]
    result = run_eval_planner(cfg, command="test")
    gan, copy = result["rows"]
    assert gan["dynamics"] == PONG_GAN and copy["dynamics"] == "copy"
    assert gan["precision"] == "fp32" and copy["precision"] is None  # as asked, whatever the CPU's native one
    # The DQN alone has the DQN's regret; copy-last's tree sees no difference between actions, so every
    # rule over it is the DQN.
    for row in (gan, copy):
        dqn = row["test"]["dqn"]
        assert dqn["override_rate"] == 0 and dqn["regret"] == pytest.approx(dqn["dqn_regret"])
    assert all(rule["override_rate"] == 0 for rule in copy["test"].values())
    # The fitted rule is the best of the grid on the fit states: no worse there than the DQN or the tree.
    fit = gan["fit"]
    assert fit["fitted"]["regret"] <= min(fit["dqn"]["regret"], fit["tree"]["regret"]) + 1e-12
    saved = json.loads((tmp_path / "bench" / "benchmark.json").read_text())
    assert saved["rows"][0]["fitted"] == gan["fitted"]
    assert "| gan | 1 | DQN alone |" in (tmp_path / "bench" / "benchmark.md").read_text()
    assert load_dynamics(tmp_path / "planning.pt").planning_defaults == {"depth": 1, **gan["fitted"],
                                                                         "by_depth": {1: gan["fitted"]}}
    with pytest.raises(UsageError, match="already holds benchmark.json"):
        run_eval_planner(cfg)
    assert "stored" not in gan["test"]  # the plain GAN carries no rule
    # The exported model's stored rule, measured again: the same weights and rule, so the fitted figures.
    # Given rules (--rule W TAU ...) are scored beside: the fitted one and the tie rule again, the same figures.
    given = (gan["fitted"]["blend"], gan["fitted"]["tie_tolerance"], 1.0, 0.02)
    again_cfg = EvalPlannerConfig(states=pong_states, out=tmp_path / "again", depth=[1], quiet=True, rule=given[:3],
                                  dynamics=[str(tmp_path / "planning.pt")], bf16=False)
    with pytest.raises(UsageError, match="--rule takes pairs W TAU, got 3 numbers"):
        run_eval_planner(again_cfg)
    again_cfg.rule = (1.5, 0.0)
    with pytest.raises(UsageError, match=r"--rule 1.5 0: the blend weight W must be in \[0, 1\]"):
        run_eval_planner(again_cfg)
    again_cfg.rule = (1.0, float("nan"))  # a NaN margin would tie nothing: every choice action 0
    with pytest.raises(UsageError, match=r"--rule 1 nan: the trust margin TAU must be a number >= 0"):
        run_eval_planner(again_cfg)
    again_cfg.rule = given
    again = run_eval_planner(again_cfg)
    assert again["rows"][0]["test"]["stored"] == gan["test"]["fitted"] == again["rows"][0]["test"]["given 1"]
    assert again["rows"][0]["fit"]["stored"] == gan["fit"]["fitted"] == again["rows"][0]["fit"]["given 1"]
    assert again["rows"][0]["test"]["given 2"] == gan["test"]["tree_ties_0.02"]
    table = (tmp_path / "again" / "benchmark.md").read_text()
    assert f"| planning | 1 | stored: w {gan['fitted']['blend']:g}," in table
    assert "| planning | 1 | given: w 1, tau 0.02 |" in table
    # --values-from takes the root values planned there (same file by digest) instead of planning again.
    import gantree.planner_benchmark as benchmark

    def no_planning(*args, **kwargs):
        raise AssertionError("planned again")

    monkeypatch.setattr(benchmark, "plan_states", no_planning)
    rescored = run_eval_planner(EvalPlannerConfig(states=pong_states, out=tmp_path / "rescored", depth=[1], quiet=True,
                                                  dynamics=[str(tmp_path / "planning.pt")], bf16=False, rule=(0.3, 0.0),
                                                  values_from=tmp_path / "again"))
    row = rescored["rows"][0]
    assert row["values_from"] == str(tmp_path / "again") and row["fitted"] == again["rows"][0]["fitted"]
    assert row["test"]["stored"] == again["rows"][0]["test"]["stored"] and "given 1" in row["test"]
    # --export-rule given ships the first --rule pair (fitted elsewhere) with its figures measured here.
    run_eval_planner(EvalPlannerConfig(states=pong_states, out=tmp_path / "given", depth=[1], quiet=True,
                                       dynamics=[str(tmp_path / "planning.pt")], bf16=False, rule=(0.3, 0.0, 1.0, 0.02),
                                       values_from=tmp_path / "again", export=tmp_path / "given.pt",
                                       export_rule="given"))
    shipped = load_dynamics(tmp_path / "given.pt")
    assert shipped.planning_defaults == {"depth": 1, "blend": 0.3, "tie_tolerance": 0.0,
                                         "by_depth": {1: {"blend": 0.3, "tie_tolerance": 0.0}}}
    fitted_on = torch.load(tmp_path / "given.pt", weights_only=True)["planning"]["fitted_on"]
    assert fitted_on["test"]["1"] == row["test"]["given 1"] and fitted_on["rule"].startswith("given (--rule)")
    with pytest.raises(UsageError, match="another state set or --every"):
        run_eval_planner(EvalPlannerConfig(states=pong_states, out=tmp_path / "other", depth=[1], quiet=True, every=2,
                                           dynamics=[PONG_GAN], bf16=False, values_from=tmp_path / "again"))
    with pytest.raises(UsageError, match="no values.npz there"):
        (tmp_path / "again" / "values.npz").unlink()
        run_eval_planner(EvalPlannerConfig(states=pong_states, out=tmp_path / "other", depth=[1], quiet=True,
                                           dynamics=[PONG_GAN], bf16=False, values_from=tmp_path / "again"))
    monkeypatch.undo()
    cfg.overwrite, cfg.depth, cfg.export = True, [2], None
    with pytest.raises(UsageError, match="labelled at depths"):
        run_eval_planner(cfg)


def test_eval_planner_scores_mcts_through_the_registry(pong_states, tmp_path):
    from gantree.planner_benchmark import plan_states

    states = load_states(pong_states)
    agent = load_agent(PONG_DQN, planner="mcts", dynamics=PONG_GAN, depth=1, simulations=8, tie_tolerance=0.0,
                       blend=1.0)
    values = plan_states(states, agent.qnet, BenchmarkedSearch(PONG_GAN, 1, "mcts", {"simulations": 8}), progress=False)
    assert values.planner == "mcts" and values.values.shape == (24, 6) and values.q_scale == 1.0
    # The benchmark's MCTS is the agent's: the same root values from the same state.
    plan = agent.planner.plan(states.frames[5], states.actions[5, 3 - agent.planner.actions_kept:])
    assert values.values[5].tolist() == pytest.approx(plan.root_values.tolist())

    cfg = EvalPlannerConfig(states=pong_states, out=tmp_path / "mcts", dynamics=[PONG_GAN, "copy"], depth=[1],
                            planner="mcts", simulations=64, quiet=True, bf16=False)
    gan, copy = run_eval_planner(cfg)["rows"]
    assert gan["planner"] == copy["planner"] == "mcts" and gan["planner_options"] == {"simulations": 64}
    assert gan["fit"]["fitted"]["regret"] <= min(gan["fit"]["dqn"]["regret"], gan["fit"]["tree"]["regret"]) + 1e-12
    # Over copy-last, 64 simulations at depth 1 visit every first action, each worth gamma max Q(root): all
    # equal, so every rule keeps the DQN's action.
    assert all(rule["override_rate"] == 0 for rule in copy["test"].values())
    assert "| gan | 1 | MCTS 64 sims, strict |" in (tmp_path / "mcts" / "benchmark.md").read_text()


def test_consensus_overrides_the_dqn_only_where_every_member_tree_agrees(pong_states):
    """On real Pong states: the consensus takes the members' common action where their own trees agree,
    the DQN's elsewhere; a consensus of one model twice is that model's tree; bad members are refused."""
    states = load_states(pong_states)
    fast = "pretrained/pong/gan-fast.pt"
    consensus = load_agent(PONG_DQN, planner="consensus", dynamics=PONG_GAN, members=[fast]).planner
    members = [load_agent(PONG_DQN, planner="tree", dynamics=m).planner for m in (PONG_GAN, fast)]
    twice = load_agent(PONG_DQN, planner="consensus", dynamics=PONG_GAN, members=[PONG_GAN]).planner
    agreed = disagreed = 0
    for s in range(len(states)):
        frames, actions = states.frames[s], states.actions[s, 3 - consensus.actions_kept:]
        plan = consensus.plan(frames, actions)
        own = [m.plan(frames, actions[len(actions) - m.actions_kept:]).action for m in members]
        assert plan.extras["member_actions"] == own
        expected = own[0] if own[0] == own[1] else plan.greedy_action
        assert plan.action == expected
        agreed += own[0] == own[1] != plan.greedy_action
        disagreed += own[0] != own[1]
        assert twice.plan(frames, actions).action == own[0]
    assert agreed and disagreed  # both cases met: the check can fail
    assert consensus.describe() == "consensus of 2 trees d=1" and len(consensus.settings()["members"]) == 2
    with pytest.raises(UsageError, match="needs further models"):
        load_agent(PONG_DQN, planner="consensus", dynamics=PONG_GAN)
    with pytest.raises(UsageError, match="must be a list"):
        load_agent(PONG_DQN, planner="consensus", dynamics=PONG_GAN, members=fast)
    with pytest.raises(UsageError, match="different depths"):
        planning = export_planning(PONG_GAN, pong_states.parent / "d2.pt", {"depth": 2, "blend": 1.0, "tie_tolerance": 0.0})
        load_agent(PONG_DQN, planner="consensus", dynamics=planning, members=[fast])


def test_consensus_members_load_where_the_agent_runs(monkeypatch):
    """load_agent(device=...) loads a consensus' members from their paths on the agent's device, as it loads
    --dynamics (a GPU agent's members would else run on the CPU)."""
    import gantree.agents as agents
    import gantree.models.learned as learned

    loaded, real = [], learned.load_dynamics
    agents_device = torch.device("cpu")  # this very object: told apart from resolve_dynamics' default "cpu"
    monkeypatch.setattr(agents, "resolve_device", lambda device: agents_device)

    def recording(name, bf16=None, device="auto"):
        loaded.append((Path(name).name, device is agents_device))
        return real(name, bf16=False, device=device)

    monkeypatch.setattr(learned, "load_dynamics", recording)
    agent = load_agent(PONG_DQN, planner="consensus", dynamics=PONG_GAN, members=["pretrained/pong/gan-fast.pt"])
    assert loaded == [("gan.pt", True), ("gan-fast.pt", True)]
    assert len(agent.planner.trees) == 2


@pytest.mark.parametrize("options,message", [
    ({"simulations": 8}, "--simulations is an option of --planner mcts"),
    ({"unvisited": "q"}, "--unvisited is an option of --planner mcts"),
    ({"planner": "mcts", "export": "x.pt"}, "--export stores the tree's planning defaults"),
    ({"export": "x.pt", "export_rule": "given"}, "--export-rule given stores the first --rule pair; give one"),
    ({"planner": "none"}, "plans over no model"),
    ({"min_override": 1.5}, "--min-override must be a share in"),
    ({"min_override": float("nan")}, "--min-override must be a share in"),
    ({"every": 0}, "--every must be an integer >= 1"),
    ({"export": "x.pt", "dynamics": ["pong/nothing"]}, "--export: pong/nothing: no such checkpoint"),
])
def test_eval_planner_refuses_bad_planner_options(pong_states, tmp_path, options, message):
    if "export" in options:
        options["export"] = tmp_path / options["export"]
    options = {"dynamics": [PONG_GAN], **options}
    cfg = EvalPlannerConfig(states=pong_states, out=tmp_path / "bench", quiet=True, **options)
    with pytest.raises(UsageError, match=message):
        run_eval_planner(cfg)
    assert not (tmp_path / "bench").exists()  # refused before anything is made


def test_eval_planner_refuses_a_second_writer_on_its_out_and_exports_a_shipped_model(pong_states, tmp_path):
    """One run per --out (its rows, files and export under one lock); --export takes a shipped model's name;
    a --states folder holding another command's meta.json (a dataset's) is refused, not overwritten."""
    from gantree.locks import LockedError, writer_lock

    out = tmp_path / "bench"
    cfg = EvalPlannerConfig(states=pong_states, out=out, dynamics=["pong/gan"], depth=[1], quiet=True, bf16=False,
                            export=tmp_path / "planning.pt")
    with writer_lock(out, "another eval-planner"), pytest.raises(LockedError, match="another gantree process"):
        run_eval_planner(cfg)
    assert not (out / "benchmark.json").exists()
    run_eval_planner(cfg)
    assert load_dynamics(tmp_path / "planning.pt").planning_defaults["depth"] == 1
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["benchmark.json", "benchmark.md",
                                                                                    "values.npz"]
    dataset = tmp_path / "dataset"
    (dataset / "episodes").mkdir(parents=True)
    (dataset / "meta.json").write_text('{"game": "pong"}')
    with pytest.raises(UsageError, match="holds a meta.json that is not a state set's"):
        run_eval_planner(EvalPlannerConfig(states=dataset, agent=PONG_DQN, out=tmp_path / "b2", dynamics=["copy"],
                                           quiet=True))
    assert (dataset / "meta.json").read_text() == '{"game": "pong"}'


def test_eval_planner_takes_a_shipped_agent_by_name(pong_states, tmp_path):
    cfg = EvalPlannerConfig(states=pong_states, out=tmp_path / "bench", dynamics=["copy"], depth=[1], agent="pong",
                            quiet=True)
    run_eval_planner(cfg)
    bench = json.loads((tmp_path / "bench" / "benchmark.json").read_text())
    assert bench["agent"] == "pong" and [row["dynamics"] for row in bench["rows"]] == ["copy"]
    assert bench["rows"][0]["test"]["tree"]["override_rate"] == 0.0  # copy-last: every action the same future


def test_eval_planner_refuses_bf16_without_a_learned_model(pong_states, tmp_path):
    cfg = EvalPlannerConfig(states=pong_states, out=tmp_path / "bench", dynamics=["copy"], quiet=True, bf16=True)
    with pytest.raises(UsageError, match="--bf16 sets a learned model's precision; --dynamics copy has none"):
        run_eval_planner(cfg)
    assert not (tmp_path / "bench").exists()


@pytest.mark.parametrize("options,message", [
    ({"state_seed": 5}, "made with --state-seed 7000, not 5"),
    ({"num_states": 10}, "made with --num-states 24, not 10"),
    ({"state_seed": 1000}, "made with --state-seed 7000, not 1000"),  # given at its default: still refused
    ({"state_behaviour": "copy"}, "made with --state-behaviour None, not copy"),
    ({"label_depths": [1, 3]}, r"labelled at depths \[1\], not \[3\]"),
])
def test_eval_planner_refuses_state_options_an_existing_set_ignores(pong_states, tmp_path, options, message):
    """A state set is made once: an option that would have shaped it differently is refused, not ignored;
    one that matches the set is accepted."""
    cfg = EvalPlannerConfig(states=pong_states, out=tmp_path / "bench", dynamics=["copy"], quiet=True, **options)
    with pytest.raises(UsageError, match=message):
        run_eval_planner(cfg)
    assert not (tmp_path / "bench").exists()
    matching = EvalPlannerConfig(states=pong_states, out=tmp_path / "same", dynamics=["copy"], quiet=True,
                                 state_seed=7000, num_states=24, every=8)
    assert run_eval_planner(matching)["rows"]


def test_a_new_state_set_gets_the_defaults_of_the_options_not_given(tmp_path, monkeypatch):
    import gantree.planner_benchmark as benchmark

    made = []

    class Made(Exception):
        pass

    def capture(config, folder, progress):
        made.append(config)
        raise Made

    monkeypatch.setattr(benchmark, "make_states", capture)
    for options in ({}, {"state_seed": 7000, "label_depths": [3], "num_states": 24}):
        cfg = EvalPlannerConfig(states=tmp_path / "states", out=tmp_path / "bench", agent=PONG_DQN, depth=[2],
                                quiet=True, **options)
        with pytest.raises(Made):
            run_eval_planner(cfg)
    default, given = made
    assert (default.count, default.seed, default.depths, default.epsilon, default.stride) == (2000, 1000, (1, 2), 0.05, 8)
    assert (given.count, given.seed, given.depths, given.epsilon) == (24, 7000, (2, 3), 0.05)


def test_fit_rule_respects_the_override_floor(pong_states):
    from gantree.planner_benchmark import PlannerValues

    states = load_states(pong_states)
    index = states.split("fit")
    tree = PlannerValues("oracle", 1, states.oracle[1], 1.0, "return", 0.0)  # the oracle's own tree: no regret
    blend, tau = fit_rule(states, tree, states.oracle[1], index)
    assert blend == 1.0 and tau == 0.0
    with pytest.raises(UsageError, match="overrides the DQN"):
        fit_rule(states, tree, states.oracle[1], index, min_override=1.01)


# ---------------------------------------------------------------------------------------------
# Joint training: the value-consistency loss
# ---------------------------------------------------------------------------------------------


def test_value_consistency_loss_is_zero_for_the_true_frame_and_grows_with_a_shift(pong_dataset):
    from gantree.data.episodes import open_dataset
    from gantree.models.dynamics import to_unit
    from gantree.training.dynamics import value_consistency_loss

    qnet = load_agent(PONG_DQN).qnet
    for parameter in qnet.parameters():
        parameter.requires_grad_(False)
    windows = open_dataset(pong_dataset).windows("train", history=4, action_history=2)
    batch = windows.batch(np.arange(200, 216))
    history = to_unit(batch["frames"].float())
    truth = to_unit(batch["next_frame"].float())[:, None]
    assert value_consistency_loss(qnet, history, truth, truth, 1).item() == 0.0
    losses = []
    for shift in (1, 4):  # the ball and paddles moved by `shift` pixels
        predicted = torch.roll(truth, shifts=shift, dims=-1).requires_grad_(True)
        loss = value_consistency_loss(qnet, history, predicted, truth, 1)
        loss.backward()
        assert predicted.grad is not None and predicted.grad.abs().sum() > 0
        losses.append(loss.item())
    assert 0 < losses[0] < losses[1]
    assert all(p.grad is None for p in qnet.parameters())


def test_train_model_with_the_value_loss(pong_dataset, tmp_path):
    from gantree.training.dynamics import TrainModelConfig, train_model

    cfg = TrainModelConfig(data=pong_dataset, out=tmp_path / "run", preset="tiny", iterations=4, eval_every=2,
                           eval_windows=16, progress=False, value_weight=10.0, value_agent=PONG_DQN)
    train_model(cfg)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    values = [r["loss/value"] for r in records if "loss/value" in r]
    assert values and all(np.isfinite(values))
    with pytest.raises(UsageError, match="go together"):
        train_model(TrainModelConfig(data=pong_dataset, out=tmp_path / "bad", preset="tiny", value_weight=1.0))
    with pytest.raises(UsageError, match="plays breakout"):
        train_model(TrainModelConfig(data=pong_dataset, out=tmp_path / "bad2", preset="tiny", value_weight=1.0,
                                     value_agent="pretrained/breakout/dqn.pt"))


def test_other_actions_are_uniform_over_the_actions_not_taken():
    from gantree.training.dynamics import other_actions

    taken = np.repeat(np.arange(6), 3000)
    drawn = other_actions(taken, 6, np.random.default_rng(0))
    assert not (drawn == taken).any()
    counts = np.bincount(drawn[taken == 2], minlength=6)
    assert counts[2] == 0 and (np.abs(counts[counts > 0] - 600) < 100).all()


def test_train_model_with_the_counterfactual_pixel_loss(pong_counterfactual, pong_dataset, tmp_path):
    """--sibling-pixel-weight: each window is also predicted under another action and scored against the
    emulator's frame for that action (a model that predicts exactly those frames has zero loss, one that
    ignores the action does not; gradients reach the generator); the run logs it and states its extra
    emulator steps; refused without sibling frames or without action input."""
    from gantree.data.episodes import open_dataset
    from gantree.training.dynamics import Trainer, TrainModelConfig, prepare, targets_at_scales, train_model, unit_frame

    cfg = TrainModelConfig(data=pong_counterfactual, out=tmp_path / "run", preset="tiny", iterations=4, eval_every=2,
                           eval_windows=16, progress=False, sibling_pixel_weight=1.0)
    trainer = Trainer(cfg)
    dataset = open_dataset(pong_counterfactual)
    windows = dataset.windows("train", history=4, action_history=2, siblings=True)
    siblings = windows.sibling_frames.reshape(*windows.sibling_frames.shape[:2], -1)  # [frames, actions, pixels]
    differ = np.flatnonzero((siblings != siblings[:, :1]).any(axis=(1, 2)))  # states where actions matter
    positions = np.flatnonzero(np.isin(windows.positions, differ))[:16]
    assert len(positions) == 16
    batch = windows.batch(positions)
    frames, actions = prepare(batch, trainer.device)
    sizes = trainer.generator.sizes_for(*frames.shape[-2:])

    def emulator(frames, acted):  # the frame the emulator gave for the action in the last slot
        return targets_at_scales(unit_frame(batch["sibling_frames"][torch.arange(len(acted)), acted[:, -1]], "cpu"), sizes)

    trainer.g_train = emulator
    l2, gdl, _ = trainer.sibling_losses(batch, frames, actions, None, sizes)
    assert l2.item() == 0.0 and gdl.item() == 0.0
    trainer.g_train = lambda frames, acted: targets_at_scales(unit_frame(batch["next_frame"], "cpu"), sizes)
    assert trainer.sibling_losses(batch, frames, actions, None, sizes)[0].item() > 0  # the taken action's frame
    trainer.g_train = trainer.generator
    trainer.sibling_losses(batch, frames, actions, None, sizes)[0].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainer.generator.parameters())

    summary = train_model(cfg)
    assert summary["sibling_emulator_steps"] == dataset.sibling_steps > 0
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss/sibling_l2"]) for r in records) and records
    assert all("loss/sibling_second_l2" not in r for r in records)
    with pytest.raises(UsageError, match="holds none \\(collect it with --counterfactual\\)"):
        train_model(TrainModelConfig(data=pong_dataset, out=tmp_path / "bad", preset="tiny", sibling_pixel_weight=1.0))
    with pytest.raises(UsageError, match="needs a model with action input"):
        train_model(TrainModelConfig(data=pong_counterfactual, out=tmp_path / "bad2", preset="tiny", model="mathieu",
                                     sibling_pixel_weight=1.0))


def test_the_counterfactual_pixel_loss_two_steps_off_the_path(pong_pairs, pong_counterfactual, tmp_path):
    """--sibling-horizon 2: the prediction under the pair's first action is fed back and scored against the
    emulator's frame after the second (a model predicting exactly the emulator's frames scores 0, one that
    is right at step 1 only does not; a pair cut short by a game over scores step 1 only); gradients reach
    the generator through both steps; refused without pairs."""
    from gantree.data.episodes import open_dataset
    from gantree.training.dynamics import Trainer, TrainModelConfig, prepare, targets_at_scales, train_model, unit_frame

    cfg = TrainModelConfig(data=pong_pairs, out=tmp_path / "run", preset="tiny", iterations=4, eval_every=2,
                           eval_windows=16, progress=False, sibling_pixel_weight=1.0, sibling_horizon=2)
    trainer = Trainer(cfg)
    windows = open_dataset(pong_pairs).windows("train", history=4, action_history=2, siblings=True, pairs=True)
    moving = np.flatnonzero((windows.pair_frames[windows.positions, 0] != windows.frames[windows.positions]).any(axis=(1, 2)))
    batch = windows.batch(moving[:16])
    frames, actions = prepare(batch, trainer.device)
    sizes = trainer.generator.sizes_for(*frames.shape[-2:])
    rows = torch.arange(len(frames))
    first = targets_at_scales(unit_frame(batch["sibling_frames"][rows, batch["pair_actions"][:, 0, 0]], "cpu"), sizes)
    second = targets_at_scales(unit_frame(batch["pair_frames"][:, 0], "cpu"), sizes)
    calls = []

    def emulator(frames, acted):  # step 1: a1's frame (a1 in the last action slot); step 2: the pair's frame
        calls.append(acted.clone())
        return first if len(calls) % 2 == 1 else second

    trainer.g_train = emulator
    l2, gdl, second_l2 = trainer.sibling_losses(batch, frames, actions, None, sizes)
    assert l2.item() == 0.0 and gdl.item() == 0.0 and second_l2.item() == 0.0
    np.testing.assert_array_equal(calls[0][:, -1], batch["pair_actions"][:, 0, 0])  # one pair (K = 1): its a1
    np.testing.assert_array_equal(calls[1][:, -2:], batch["pair_actions"][:, 0])  # then (a1, a2)
    trainer.g_train = lambda frames, acted: first  # right at step 1, the frame stands still at step 2
    assert trainer.sibling_losses(batch, frames, actions, None, sizes)[0].item() > 0
    batch["sibling_dones"][:] = True  # every a1 ended the game: no second frame to score
    assert trainer.sibling_losses(batch, frames, actions, None, sizes)[0].item() == 0.0
    batch["sibling_dones"][:] = False
    fed = []

    def generator(frames, acted, *pyramid):  # step 1 exact (no loss, no gradient of its own), step 2 the net
        fed.append(frames)
        out = trainer.generator(frames, acted, *pyramid)
        return [t + (o - o.detach()) for t, o in zip(first, out)] if len(fed) == 1 else out

    trainer.g_train = generator
    l2, _, second_l2 = trainer.sibling_losses(batch, frames, actions, None, sizes)
    assert l2.item() == second_l2.item() > 0
    assert fed[1].requires_grad  # the step-1 prediction is fed back with its gradient
    l2.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainer.generator.parameters())

    summary = train_model(cfg)
    assert summary["sibling_emulator_steps"] == 600 * (6 + 2)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert records and all(np.isfinite(r["loss/sibling_second_l2"]) for r in records if "loss/sibling_l2" in r)
    with pytest.raises(UsageError, match="needs two-step action pairs"):
        train_model(TrainModelConfig(data=pong_counterfactual, out=tmp_path / "bad", preset="tiny",
                                     sibling_pixel_weight=1.0, sibling_horizon=2))
    with pytest.raises(UsageError, match="needs --sibling-pixel-weight"):
        train_model(TrainModelConfig(data=pong_pairs, out=tmp_path / "bad2", preset="tiny", sibling_horizon=2))


def test_models_plan_in_bf16_only_where_it_is_native():
    from gantree.precision import cpu_has_native_bf16, native_bf16

    with open("/proc/cpuinfo") as handle:
        flags = next(line for line in handle if line.startswith("flags")).split()
    assert cpu_has_native_bf16() == bool({"amx_bf16", "avx512_bf16"} & set(flags))
    assert load_dynamics(PONG_GAN).bf16 == native_bf16("cpu")
    assert load_dynamics(PONG_GAN, bf16=True).bf16 is True


def test_native_bf16_is_read_from_the_cpus_own_flags():
    """x86 needs AMX-BF16 or AVX512-BF16 in ``flags``; arm64 needs ``bf16`` in ``Features`` (a Graviton 2 or
    Cortex-A72 has none: emulated, as slow as on an AVX2 x86)."""
    from gantree.precision import cpuinfo_has_native_bf16

    x86 = "processor\t: 0\nflags\t\t: fpu sse avx2 {}\n"
    assert cpuinfo_has_native_bf16(x86.format("avx512_bf16"), "x86_64")
    assert cpuinfo_has_native_bf16(x86.format("amx_bf16 amx_tile"), "x86_64")
    assert not cpuinfo_has_native_bf16(x86.format("avx512f avx512_vnni"), "x86_64")
    arm = "processor\t: 0\nFeatures\t: fp asimd {}\nCPU implementer\t: 0x41\n"
    assert cpuinfo_has_native_bf16(arm.format("sve i8mm bf16"), "aarch64")
    assert not cpuinfo_has_native_bf16(arm.format("atomics crc32"), "aarch64")
    assert not cpuinfo_has_native_bf16(arm.format("bf16"), "x86_64")  # an arm feature on an x86 flags key: no
    assert not cpuinfo_has_native_bf16("", "aarch64")


def test_trainers_default_to_bf16_only_where_it_is_native(pong_dataset, tmp_path):
    """Emulated bf16 is many times slower than fp32: train-model (its preset's bf16), train-agent and
    train-reward use it by default only where the device computes it natively; an explicit flag wins."""
    from gantree.configs import TrainAgentConfig, TrainModelConfig
    from gantree.precision import native_bf16
    from gantree.training import dqn, dynamics

    native = native_bf16("cpu")
    model = dynamics.resolve_config(TrainModelConfig(data=pong_dataset, out=tmp_path / "m", preset="cpu", device="cpu"))
    assert model.bf16 is native
    assert dynamics.resolve_config(TrainModelConfig(data=pong_dataset, out=tmp_path / "m", preset="cpu",
                                                    device="cpu", bf16=True)).bf16 is True
    assert dqn.resolve_config(TrainAgentConfig(out=tmp_path / "a", device="cpu")).bf16 is native
    assert dqn.resolve_config(TrainAgentConfig(out=tmp_path / "a", device="cpu", bf16=True)).bf16 is True


def test_state_sets_of_a_planners_own_play(pong_states, tmp_path):
    """behaviour=copy is the DQN's own play (its tree always ties), state for state; behaviour=oracle visits
    other states (the oracle tree overrides the DQN), labelled the same way."""
    dqn_play = load_states(pong_states)
    settings = dict(count=24, depths=(1,), states_per_game=6, stride=3, seed=7000, max_game_steps=200)
    copy_play = make_states(StateSetConfig(PONG_DQN, behaviour="copy", **settings), tmp_path / "copy", progress=False)
    assert np.array_equal(copy_play.frames, dqn_play.frames) and np.array_equal(copy_play.oracle[1], dqn_play.oracle[1])
    assert copy_play.meta["config"]["behaviour"] == "copy" and copy_play.meta["behaviour_planner"]["depth"] == 1
    oracle_play = make_states(StateSetConfig(PONG_DQN, behaviour="oracle", **{**settings, "count": 12}),
                              tmp_path / "oracle", progress=False)
    assert oracle_play.frames.shape == (12, 4, 84, 84) and sorted(set(oracle_play.game.tolist())) == [0, 1]
    assert np.array_equal(oracle_play.frames[0], dqn_play.frames[0])  # the same first state of game 0
    assert not np.array_equal(oracle_play.frames, dqn_play.frames[:12])
    qnet = load_agent(PONG_DQN).qnet
    assert np.allclose(qnet.q_values(torch.from_numpy(oracle_play.frames)).numpy(), oracle_play.q, atol=1e-5)
    result = run_eval_planner(EvalPlannerConfig(states=tmp_path / "oracle", out=tmp_path / "bench", quiet=True))
    assert "the play of the tree over oracle" in (tmp_path / "bench" / "benchmark.md").read_text()
    assert result["rows"][0]["test"]["dqn"]["regret_ratio"] in (None, pytest.approx(1.0))


def test_eval_planner_help_states_the_state_sets_own_defaults():
    """eval-planner's state-set options default to "not given" (None): their help names StateSetConfig's
    defaults in words, which must be the defaults a new set is made with."""
    import ast
    import dataclasses
    import inspect
    import re

    from gantree import configs
    from gantree.planner_benchmark import _STATE_FLAGS

    tree = ast.parse(inspect.getsource(configs.EvalPlannerConfig))
    body = tree.body[0].body
    helps = {node.target.id: body[i + 1].value.value for i, node in enumerate(body[:-1])
             if isinstance(node, ast.AnnAssign) and isinstance(body[i + 1], ast.Expr)}
    defaults = {f.name: f.default for f in dataclasses.fields(StateSetConfig)}
    checked = 0
    for option, state_field in _STATE_FLAGS.items():
        found = re.search(r"default ([0-9.]+)", helps[option])
        if found:
            assert float(found.group(1)) == defaults[state_field], option
            checked += 1
    assert checked == 5  # num_states, state_seed, state_epsilon, state_stride, state_per_game
    assert "the default" in helps["state_protocol"] and defaults["protocol"] == "agent"
    depths = " ".join(str(d) for d in defaults["depths"])
    assert f"(default {depths})" in helps["label_depths"]


def test_state_behaviour_is_matched_by_file_digest(tmp_path, monkeypatch):
    """--state-behaviour names a model file by its content: another spelling of its path matches the set,
    a file changed since the set was made does not."""
    from gantree.files import file_digest
    from gantree.planner_benchmark import _check_state_flags

    model = tmp_path / "planning.pt"
    model.write_bytes(b"weights")
    meta = {"config": {"behaviour": str(model)}, "behaviour_sha1": file_digest(model)}
    monkeypatch.chdir(tmp_path)
    same = EvalPlannerConfig(states=tmp_path / "states", out=tmp_path / "bench", state_behaviour="./planning.pt")
    _check_state_flags(same, meta)  # accepted
    model.write_bytes(b"other weights")
    with pytest.raises(UsageError, match="made with --state-behaviour .*other than the one it was made with"):
        _check_state_flags(same, meta)
    _check_state_flags(EvalPlannerConfig(states=tmp_path / "s", out=tmp_path / "b"), meta)  # not given: fine


@pytest.mark.parametrize("options,message", [
    (dict(stride=0), "--state-stride must be >= 1, got 0"),
    (dict(states_per_game=-1), "--state-per-game must be >= 0, got -1"),
    (dict(max_game_steps=0), "max_game_steps must be >= 1, got 0"),
])
def test_state_set_options_name_the_one_that_is_wrong(options, message):
    with pytest.raises(UsageError, match=f"^{message}$"):
        StateSetConfig(agent="pretrained/pong/dqn.pt", **options)


def test_eval_planner_says_which_rule_it_exported(pong_states, tmp_path, capsys):
    from gantree.cli import main

    base = ["eval-planner", "--states", str(pong_states), "--dynamics", PONG_GAN, "--depth", "1", "--bf16", "False",
            "--quiet", "--rule", "0.3", "0"]
    assert main([*base, "--out", str(tmp_path / "a"), "--export", str(tmp_path / "a.pt"), "--export-rule", "given"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == f"wrote {tmp_path / 'a.pt'} (depth 1, w 0.3, tau 0; given)"
    assert load_dynamics(tmp_path / "a.pt").planning_defaults["blend"] == 0.3
