import itertools
import re
from dataclasses import replace

import numpy as np
import pytest
import torch

from gantree.envs import AtariEnv, make_env
from gantree.errors import UsageError
from gantree.models.dynamics import CopyLastDynamics, Step
from gantree.planning import TreePlanner, TreeSearchConfig, as_tree_model
from gantree.planning.oracle import OracleDynamics, oracle_dynamics

# ---------------------------------------------------------------------------------------------
# Toy models: the path to a node is written into its frame, so values of paths are known exactly.
# ---------------------------------------------------------------------------------------------


class PathDynamics:
    """Writes action + 1 into the next free pixel of row 0: the frame spells the path taken.

    ``same_as`` maps actions to the action whose frame they produce (FIRE that acts like NOOP).
    ``outcomes`` maps a path (tuple of actions, this step's last) to (reward, done).
    """

    history = 1
    action_history = 1
    name = "path"

    def __init__(self, same_as=None, outcomes=None):
        self.same_as = same_as or {}
        self.outcomes = outcomes

    def step(self, frames, actions):
        next_frame = frames[:, -1].clone()
        rewards, dones = [], []
        for b in range(len(next_frame)):
            path = read_path(next_frame[b])
            action = int(actions[b, -1])
            if self.outcomes is not None:
                reward, done = self.outcomes.get((*path, action), (0.0, False))
                rewards.append(reward)
                dones.append(done)
            next_frame[b, 0, len(path)] = self.same_as.get(action, action) + 1
        if self.outcomes is None:
            return Step(next_frame)
        return Step(next_frame, torch.tensor(rewards, dtype=torch.float32), torch.tensor(dones))


class TwoActionPathDynamics(PathDynamics):
    """Sees the previous action too (j = 2), so siblings differ even where their frames do not."""

    action_history = 2


def read_path(frame):
    row = frame[0].tolist()
    return tuple(value - 1 for value in row[: row.index(0) if 0 in row else len(row)])


class PathQ:
    """Q(s, a) = value(path of s) - 0.1 * ((a + sum(path)) % A): max_a Q is value(path), taken at
    an action that depends on the path. At the root (empty path) Q is ``root_q`` if given."""

    def __init__(self, num_actions, values=None, default=None, root_q=None):
        self.num_actions = num_actions
        self.values = values or {}
        self.default = default or (lambda path: 0.01 * sum(path))
        self.root_q = root_q
        self.calls = []

    def __call__(self, frames):
        self.calls.append(frames.clone())
        out = []
        for frame in frames[:, -1]:
            path = read_path(frame)
            if not path and self.root_q is not None:
                out.append(list(self.root_q))
                continue
            value = self.values.get(path, self.default(path))
            out.append([value - 0.1 * ((a + sum(path)) % self.num_actions) for a in range(self.num_actions)])
        return torch.tensor(out, dtype=torch.float32)


def hashed_value(path):
    """A fixed pseudo-random value per path (for comparing searches on a rich tree)."""
    return float(np.random.default_rng(abs(hash(path)) % 2**32).normal())


def blank_history(frames=4, size=8):
    return np.zeros((frames, size, size), np.uint8)


def planner(model, q, num_actions, **options):
    return TreePlanner(model, q, num_actions, TreeSearchConfig(**options))


# ---------------------------------------------------------------------------------------------
# The search picks the best path
# ---------------------------------------------------------------------------------------------

VALUES = {(0,): 0.5, (1,): 0.9, (2,): 0.1, (2, 0): 5.0, (0, 2, 1): 9.0}


@pytest.mark.parametrize(
    "depth,action,root_values",
    [
        (1, 1, [0.5, 0.9, 0.1]),  # the greedy one-step choice ...
        (2, 2, [0.02, 0.03, 5.0]),  # ... is not the best two-step plan,
        (3, 0, [9.0, 0.05, 0.06]),  # nor the best three-step one.
    ],
)
def test_picks_the_first_action_of_the_best_path(depth, action, root_values):
    plan = planner(PathDynamics(), PathQ(3, VALUES), 3, depth=depth).plan(blank_history())
    assert plan.action == action
    assert plan.root_values.tolist() == pytest.approx(root_values, rel=1e-6)
    assert plan.value_mode == "q" and plan.model == "path" and plan.depth == depth
    assert plan.nodes_expanded == sum(3**k for k in range(1, depth + 1))
    assert plan.leaves_evaluated == 3**depth and plan.leaf_values.shape == (3**depth,)
    assert plan.model_calls == depth and plan.q_calls == 2 and plan.seconds > 0


def test_each_depth_is_one_model_call_and_leaves_one_q_call():
    calls = []

    class Counting(PathDynamics):
        def step(self, frames, actions):
            calls.append(len(frames))
            return super().step(frames, actions)

    q = PathQ(3)
    planner(Counting(), q, 3, depth=3).plan(blank_history())
    assert calls == [3, 9, 27]
    assert [len(frames) for frames in q.calls] == [1, 27]  # the root's greedy call, then all leaves


def test_histories_along_paths():
    """Frames along a path are the root history then predicted frames; actions the root's past
    actions then the path's, the last one acting on the last frame."""
    seen = []

    class Recording:
        history, action_history, name = 3, 3, "recording"

        def step(self, frames, actions):
            seen.append((frames.clone(), actions.clone()))
            depth = len(seen)
            return Step(torch.full_like(frames[:, -1], 100 * depth) + actions[:, -1, None, None].to(torch.uint8))

    history = np.stack([np.full((8, 8), 10 + t, np.uint8) for t in range(5)])
    q = PathQ(3)
    planner(Recording(), q, 3, depth=2).plan(history, actions=[0, 2, 1])
    frames, actions = seen[0]
    assert frames.shape == (3, 3, 8, 8) and actions.tolist() == [[2, 1, 0], [2, 1, 1], [2, 1, 2]]
    assert (frames[:, :, 0, 0] == torch.tensor([12, 13, 14])).all()
    frames, actions = seen[1]
    path = 1 * 3 + 2  # first action 1, then 2
    assert actions[path].tolist() == [1, 1, 2]
    assert frames[path, :, 0, 0].tolist() == [13, 14, 101]
    assert q.calls[1].shape == (9, 4, 8, 8)
    assert q.calls[1][path, :, 0, 0].tolist() == [13, 14, 101, 202]


# ---------------------------------------------------------------------------------------------
# Ties, batched = one node at a time, merging
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "values,root_q,action",
    [
        ({(0,): 1.0, (1,): 5.0, (2,): 5.0}, [0.0, 0.0, 1.0], 2),  # tied, and the DQN prefers 2
        ({(0,): 1.0, (1,): 5.0, (2,): 5.0}, [0.0, 1.0, 0.0], 1),
        ({(0,): 5.0, (1,): 5.0, (2,): 1.0}, [0.0, 0.0, 1.0], 0),  # the DQN's choice is not tied
        ({(0,): 1.0, (1,): 5.0, (2,): 5.0 - 1e-9}, [0.0, 0.0, 1.0], 2),  # within tie_tolerance
    ],
)
def test_ties_go_to_the_greedy_action(values, root_q, action):
    plan = planner(PathDynamics(), PathQ(3, values, root_q=root_q), 3).plan(blank_history())
    assert plan.greedy_action == int(np.argmax(root_q)) and plan.action == action


def test_no_tie_tolerance_means_ties_only_within_float_noise():
    """tau 0: 1e-4 apart is a preference; a few fp32 units in the last place (as one leaf evaluated at two
    positions of a batch can differ on some CPUs) is a tie, which goes to the DQN."""
    values = {(0,): 1.0, (1,): 5.0, (2,): 5.0 - 1e-4}
    plan = planner(PathDynamics(), PathQ(3, values, root_q=[0, 0, 1]), 3, tie_tolerance=0.0).plan(blank_history())
    assert plan.action == 1
    values = {(0,): 1.0, (1,): 5.0, (2,): 5.0 - 2e-6}
    plan = planner(PathDynamics(), PathQ(3, values, root_q=[0, 0, 1]), 3, tie_tolerance=0.0).plan(blank_history())
    assert plan.action == 2


RANDOM_OUTCOMES = {
    path: (float(np.random.default_rng(n).integers(-2, 3)), bool(np.random.default_rng(n + 99).random() < 0.2))
    for n, path in enumerate(p for k in range(1, 4) for p in itertools.product(range(4), repeat=k))
}


@pytest.mark.parametrize("outcomes", [None, RANDOM_OUTCOMES], ids=["q", "return"])
@pytest.mark.parametrize("num_actions,depth", [(3, 1), (3, 2), (4, 3)])
@pytest.mark.parametrize("merge", [False, True])
def test_batched_equals_one_node_at_a_time(num_actions, depth, outcomes, merge):
    dynamics = PathDynamics(same_as={1: 0}, outcomes=outcomes)
    search = planner(
        dynamics, PathQ(num_actions, default=hashed_value), num_actions, depth=depth, gamma=0.9, merge_duplicates=merge
    )
    batched, reference = search.plan(blank_history()), search.reference_plan(blank_history())
    assert torch.equal(batched.leaf_values, reference.leaf_values)
    assert torch.equal(batched.root_values, reference.root_values)
    assert batched.action == reference.action and batched.value_mode == reference.value_mode
    assert reference.nodes_expanded == sum(num_actions**k for k in range(1, depth + 1))
    assert reference.model_calls == reference.nodes_expanded and reference.q_calls == 1 + num_actions**depth
    if merge:
        assert batched.merged_nodes > 0 or depth == 1
        assert batched.merged_leaves > 0
    else:
        assert batched.nodes_expanded == reference.nodes_expanded and batched.merged_nodes == 0


def test_merging_counts_saved_nodes():
    # Action 1 acts like action 0: 2 distinct children per node.
    search = planner(PathDynamics(same_as={1: 0}), PathQ(3, default=hashed_value), 3, depth=3, merge_duplicates=True)
    plan = search.plan(blank_history())
    assert plan.nodes_expanded == 3 + 2 * 3 + 4 * 3 and plan.merged_nodes == (3 + 9 + 27) - plan.nodes_expanded
    assert plan.leaves_evaluated == 8 and plan.merged_leaves == 27 - 8
    assert torch.equal(plan.leaf_values, search.reference_plan(blank_history()).leaf_values)


def test_a_model_that_sees_two_actions_merges_only_leaves():
    search = planner(
        TwoActionPathDynamics(same_as={1: 0}), PathQ(3, default=hashed_value), 3, depth=2, merge_duplicates=True
    )
    plan = search.plan(blank_history(), actions=[0])
    assert plan.merged_nodes == 0 and plan.leaves_evaluated == 4
    assert torch.equal(plan.leaf_values, search.reference_plan(blank_history(), actions=[0]).leaf_values)


# ---------------------------------------------------------------------------------------------
# Path rewards and game over
# ---------------------------------------------------------------------------------------------

OUTCOMES = {
    (0,): (1.0, False),
    (1,): (3.0, True),  # game over: what follows is never counted
    (0, 0): (0.0, False),
    (0, 1): (2.0, True),  # a terminal leaf: worth its rewards only
    (1, 0): (100.0, False),
    (1, 1): (100.0, False),
}


def constant_q(value, num_actions, root_q=None):
    def q_values(frames):
        out = torch.full((len(frames), num_actions), float(value))
        if root_q is not None and len(frames) == 1:
            out[0] = torch.tensor(root_q)
        return out

    return q_values


def test_discounted_path_values_stop_at_game_over():
    search = planner(PathDynamics(outcomes=OUTCOMES), constant_q(10, 2), 2, depth=2, gamma=0.5, clip_rewards=False)
    plan = search.plan(blank_history())
    assert plan.value_mode == "return"
    assert plan.leaf_values.tolist() == [1 + 0.5 * 0 + 0.25 * 10, 1 + 0.5 * 2, 3.0, 3.0]
    assert plan.root_values.tolist() == [3.5, 3.0] and plan.action == 0
    assert torch.equal(plan.leaf_values, search.reference_plan(blank_history()).leaf_values)


def test_rewards_are_clipped_like_dqn_training():
    plan = planner(PathDynamics(outcomes=OUTCOMES), constant_q(10, 2), 2, depth=2, gamma=0.5).plan(blank_history())
    assert plan.leaf_values.tolist() == [3.5, 1.5, 1.0, 1.0]  # 2 and 3 clip to 1


def test_q_mode_ignores_rewards():
    q = constant_q(10, 2, root_q=[0.0, 1.0])
    plan = planner(PathDynamics(outcomes=OUTCOMES), q, 2, depth=2, value_mode="q").plan(blank_history())
    assert plan.value_mode == "q" and plan.leaf_values.tolist() == [10.0] * 4
    assert plan.action == 1 == plan.greedy_action  # all tied


# ---------------------------------------------------------------------------------------------
# Real frames: copy-last and a conv Q-network
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pong_history():
    env = make_env("pong", seed=0)
    frames = [env.observation]
    for t in range(40):
        frames.append(env.step(t % 6)[0])
    return np.stack(frames[-4:]), [t % 6 for t in range(40)]


def test_copy_last_dynamics_plans_like_the_dqn(pong_history):
    frames, _ = pong_history
    weights = torch.linspace(-1, 1, 6)

    def q_values(stacks):
        return (stacks.double().mean(dim=(1, 2, 3))[:, None] * weights).float()  # float64: no batch-size rounding

    plan = planner(CopyLastDynamics(), q_values, 6, depth=2).plan(frames)
    root_q = q_values(torch.from_numpy(frames)[None])[0]
    assert torch.equal(plan.root_q, root_q) and plan.greedy_action == int(root_q.argmax())
    assert plan.action == plan.greedy_action and plan.model == "copy"
    # Every depth-2 leaf sees the history [x3, x4, x4, x4]: all tied.
    leaf = q_values(torch.from_numpy(frames[[2, 3, 3, 3]])[None])[0]
    assert torch.equal(plan.root_values, torch.full((6,), float(leaf.max()), dtype=torch.float64))
    merged = planner(CopyLastDynamics(), q_values, 6, depth=2, merge_duplicates=True).plan(frames)
    assert torch.equal(merged.leaf_values, plan.leaf_values)
    assert merged.nodes_expanded == 6 + 6 and merged.merged_nodes == 30 and merged.leaves_evaluated == 1


def test_conv_q_network_on_real_frames(pong_history):
    frames, actions = pong_history

    class Shift:
        """Shifts the last frame sideways by 3 pixels per action index (a deterministic toy world)."""

        history, action_history, name = 2, 2, "shift"

        def step(self, frames, actions):
            shifts = 3 * actions[:, -1] - actions[:, 0]
            return Step(torch.stack([torch.roll(f[-1], int(s), dims=-1) for f, s in zip(frames, shifts)]))

    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(4, 4, 8, stride=4), torch.nn.ReLU(), torch.nn.Flatten(), torch.nn.Linear(4 * 20 * 20, 6)
    )

    def q_values(stacks):
        return net(stacks.float() / 255)

    search = planner(Shift(), q_values, 6, depth=2)
    batched, reference = search.plan(frames, actions), search.reference_plan(frames, actions)
    # Batch size can change a conv's float rounding, hence a tolerance here (and none for toy models).
    assert torch.allclose(batched.leaf_values, reference.leaf_values, rtol=0, atol=1e-5)
    assert batched.leaf_values.std() > 0


# ---------------------------------------------------------------------------------------------
# The emulator oracle
# ---------------------------------------------------------------------------------------------

BREAKOUT_RANDOM = [int(a) for a in np.random.default_rng(1).integers(4, size=40)]


def replay(game, actions, protocol="paper"):
    env = make_env(game, protocol=protocol, seed=0)
    for action in actions:
        env.step(action)
    return env


def true_path_outcomes(game, prefix, num_actions, depth):
    """Per path (base-A numbering): rewards, game-over flags and last frame, played on a separate env."""
    env = replay(game, prefix)
    start = env.clone_state()
    outcomes = []
    for path in itertools.product(range(num_actions), repeat=depth):
        env.restore_state(start)
        steps = [env.step(action) for action in path]
        outcomes.append(([s[1] for s in steps], [s[2] for s in steps], steps[-1][0]))
    return outcomes


@pytest.mark.parametrize(
    "game,prefix,depth,expect",
    [
        ("pong", [0] * 63, 1, "reward"),  # the opponent scores on the next step
        ("pong", [0] * 62, 2, "reward"),
        ("breakout", BREAKOUT_RANDOM[:31], 1, "reward"),  # a brick is hit
        ("breakout", BREAKOUT_RANDOM[:30], 2, "reward"),
        ("breakout", [1] * 120, 2, "done"),  # the last ball is lost
    ],
)
def test_oracle_gives_true_frames_rewards_and_game_over(game, prefix, depth, expect):
    env = replay(game, prefix)
    num_actions = env.settings.num_actions
    history = np.stack([env.observation] * 4)
    q = PathQ(num_actions, default=lambda path: 10.0)  # the frames are real: every leaf is worth 10
    oracle = oracle_dynamics(env)
    plan = planner(oracle, q, num_actions, depth=depth, gamma=0.5, clip_rewards=False).plan(history, prefix)
    truth = true_path_outcomes(game, prefix, num_actions, depth)
    expected = []
    for rewards, dones, _ in truth:
        value, alive = 0.0, True
        for k, (reward, done) in enumerate(zip(rewards, dones)):
            value += 0.5**k * reward if alive else 0.0
            alive = alive and not done
        expected.append(value + (0.5**depth * 10.0 if alive else 0.0))
    assert plan.model == "oracle" and plan.value_mode == "return"
    assert plan.leaf_values.tolist() == expected
    leaf_frames = q.calls[1][:, -1].numpy()
    assert all(np.array_equal(leaf_frames[p], frame) for p, (_, _, frame) in enumerate(truth))
    if depth == 1:  # what a drawing of the decision shows: the true next frame of each first action
        assert plan.first_frames.shape == (num_actions, *history.shape[1:])
        assert all(np.array_equal(plan.first_frames[a].numpy(), frame) for a, (_, _, frame) in enumerate(truth))
    if expect == "reward":
        assert any(any(rewards) for rewards, _, _ in truth)
    else:
        assert any(any(dones) for _, dones, _ in truth)
    merged = planner(oracle, q, num_actions, depth=depth, gamma=0.5, clip_rewards=False, merge_duplicates=True).plan(
        history, prefix
    )
    assert torch.equal(merged.leaf_values, plan.leaf_values)


@pytest.mark.parametrize("game,protocol", [("pong", "paper"), ("breakout", "machado")])
def test_oracle_leaves_the_live_env_untouched(game, protocol):
    prefix = [t % 4 for t in range(25)]
    live, untouched = replay(game, prefix, protocol), replay(game, prefix, protocol)
    num_actions = live.settings.num_actions
    before = live.observation.copy()
    plan = planner(OracleDynamics(live), constant_q(0, num_actions), num_actions, depth=2).plan(
        np.stack([live.observation] * 4)
    )
    assert plan.nodes_expanded == num_actions + num_actions**2
    assert np.array_equal(live.observation, before)
    for t in range(40):
        action = (3 * t) % num_actions
        got, want = live.step(action), untouched.step(action)
        assert np.array_equal(got[0], want[0]) and got[1:] == want[1:]


def test_oracle_predicts_the_live_step_under_sticky_actions():
    """The snapshot holds the RNG that draws the sticky repeats: the frame the live env shows after
    an action is the one the oracle predicted for it, step after step."""
    live = replay("breakout", BREAKOUT_RANDOM[:10], "machado")
    num_actions = live.settings.num_actions
    history = np.stack([live.observation] * 4)
    search = planner(OracleDynamics(live), constant_q(0, num_actions), num_actions, depth=1)
    # the same game without sticky actions, from the same snapshot: it must come apart from the live one
    unsticky = AtariEnv(replace(live.settings, repeat_action_probability=0.0))
    unsticky.restore_state(live.clone_state())
    apart = 0
    for t in range(60):
        plan = search.plan(history)
        action = BREAKOUT_RANDOM[t % 40]
        observation, *_ = live.step(action)
        assert np.array_equal(plan.first_frames[action].numpy(), observation), t
        history = np.concatenate([history[1:], observation[None]])
        apart += not np.array_equal(unsticky.step(action)[0], observation)
    assert apart > 0  # the sticky repeats changed the game


def test_oracle_errors():
    env = replay("pong", [0] * 5)
    history = np.stack([env.observation] * 4)
    with pytest.raises(UsageError, match="not the live env's current observation"):
        planner(OracleDynamics(env), constant_q(0, 6), 6).plan(np.zeros_like(history))
    with pytest.raises(UsageError, match="oracle model has 6 actions, the planner 4"):
        planner(OracleDynamics(env), constant_q(0, 4), 4)
    with pytest.raises(UsageError, match=r"oracle model works on frames \(84, 84\)"):
        planner(OracleDynamics(env), constant_q(0, 6), 6).plan(blank_history())
    with pytest.raises(UsageError, match="AtariEnv"):
        OracleDynamics(object())
    assert not hasattr(OracleDynamics(env), "step")  # never usable as a learned Dynamics


# ---------------------------------------------------------------------------------------------
# Clear errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "options,message",
    [
        ({"depth": 0}, "depth must be an integer in 1..64"),
        ({"gamma": 0.0}, "gamma must be in"),
        ({"value_mode": "mean"}, "value_mode must be"),
        ({"q_history": 0}, "q_history must be"),
    ],
)
def test_bad_options(options, message):
    with pytest.raises(UsageError, match=message):
        TreeSearchConfig(**options)


def test_too_many_leaves():
    with pytest.raises(UsageError, match="104,976 leaves, over max_leaves=100,000"):
        planner(CopyLastDynamics(), constant_q(0, 18), 18, depth=4)
    planner(CopyLastDynamics(), constant_q(0, 18), 18, depth=4, max_leaves=200_000)


def test_bad_inputs():
    search = planner(CopyLastDynamics(), constant_q(0, 3), 3)
    with pytest.raises(UsageError, match="frames must be uint8"):
        search.plan(blank_history().astype(np.float32))
    with pytest.raises(UsageError, match=r"frames must be a history \[T, H, W\]"):
        search.plan(blank_history()[0])
    with pytest.raises(UsageError, match="the history has 2 frames; the copy model needs 1 and the Q-network 4"):
        search.plan(blank_history(2))
    two_actions = planner(TwoActionPathDynamics(), constant_q(0, 3), 3)
    with pytest.raises(UsageError, match="the path model sees 2 actions, so it needs the last 1 past actions; got 0"):
        two_actions.plan(blank_history())
    with pytest.raises(UsageError, match=r"past actions \[7\] are out of range 0..2"):
        two_actions.plan(blank_history(), actions=[7])
    with pytest.raises(UsageError, match=r"a history's past actions must be \[J\], got shape \(2, 1\)"):
        two_actions.plan(blank_history(), actions=[[1], [2]])  # a batch's actions: not one long history



def test_a_model_of_another_game_is_refused_by_its_game():
    """A Breakout model under the Pong agent: the error names the games, not only the action counts."""
    from gantree.agents import load_agent

    with pytest.raises(UsageError, match="the gan dynamics was trained on breakout, the agent on pong"):
        load_agent("pretrained/pong/dqn.pt", planner="tree", dynamics="pretrained/breakout/gan.pt")

def test_q_network_action_count_mismatch():
    with pytest.raises(UsageError, match=r"Q-network returned \(1, 4\) for 1 histories; expected \[1, 6\]"):
        planner(CopyLastDynamics(), constant_q(0, 4), 6).plan(blank_history())


def test_dynamics_frame_size_mismatch():
    class Sized(CopyLastDynamics):
        frame_shape = (84, 84)

    with pytest.raises(UsageError, match=r"copy model works on frames \(84, 84\), the history has frames \(8, 8\)"):
        planner(Sized(), constant_q(0, 3), 3).plan(blank_history())

    class Wrong(CopyLastDynamics):
        def step(self, frames, actions):
            return Step(torch.zeros(len(frames), 4, 4, dtype=torch.uint8))

    with pytest.raises(UsageError, match=r"predicted torch.uint8 frames \(3, 4, 4\) from frames \(8, 8\)"):
        planner(Wrong(), constant_q(0, 3), 3).plan(blank_history())


def test_return_mode_needs_rewards_and_models_must_fit():
    with pytest.raises(UsageError, match="value_mode='return' needs rewards, and the copy model predicts none"):
        planner(CopyLastDynamics(), constant_q(0, 3), 3, value_mode="return").plan(blank_history())
    with pytest.raises(UsageError, match="neither a Dynamics"):
        as_tree_model(object())


# ---------------------------------------------------------------------------------------------
# A batch of roots
# ---------------------------------------------------------------------------------------------


def path_history(path, frames=4, size=8):
    """A history whose last frame spells ``path`` (PathDynamics continues it)."""
    history = blank_history(frames, size)
    history[-1, 0, : len(path)] = np.asarray(path, np.uint8) + 1
    return history


ROOT_PATHS = [(), (2,), (0, 1), (1, 1, 2)]


@pytest.mark.parametrize("outcomes", [None, RANDOM_OUTCOMES], ids=["q", "return"])
@pytest.mark.parametrize("merge", [False, True])
def test_a_batch_of_roots_plans_as_one_root_at_a_time(outcomes, merge):
    dynamics = PathDynamics(same_as={1: 0}, outcomes=outcomes)
    calls = []

    class Counting(PathDynamics):
        def step(self, frames, actions):
            calls.append(len(frames))
            return dynamics.step(frames, actions)

    search = planner(Counting(), PathQ(3, default=hashed_value), 3, depth=2, gamma=0.9, merge_duplicates=merge,
                     tie_tolerance=0.05, blend=0.7)
    histories = np.stack([path_history(path) for path in ROOT_PATHS])
    alone = [search.plan(history) for history in histories]
    calls.clear()
    batch = search.plan_batch(histories)
    assert len(calls) == 2 and (merge or calls == [4 * 3, 4 * 9])  # one model call per depth for all roots
    for one, many in zip(alone, batch, strict=True):
        for name in ("leaf_values", "root_values", "scores", "root_q", "first_frames"):
            assert torch.equal(getattr(one, name), getattr(many, name)), name
        assert (one.action, one.greedy_action, one.value_mode) == (many.action, many.greedy_action, many.value_mode)
        assert (one.nodes_expanded, one.leaves_evaluated) == (many.nodes_expanded, many.leaves_evaluated)
    assert len({plan.action for plan in batch}) > 1  # the roots differ


def test_merging_across_roots_counts_each_node_once():
    search = planner(PathDynamics(), PathQ(3, default=hashed_value), 3, depth=2, merge_duplicates=True)
    twins = search.plan_batch(np.stack([path_history((1,))] * 2))
    assert torch.equal(twins[0].leaf_values, twins[1].leaf_values)
    assert twins[0].nodes_expanded == 3 + 9 and twins[1].nodes_expanded == 0  # the second root's tree is the first's
    assert twins[0].leaves_evaluated == 9 and twins[1].leaves_evaluated == 0


def test_batch_inputs():
    search = planner(TwoActionPathDynamics(), PathQ(3), 3)
    histories = np.stack([blank_history()] * 2)
    plans = search.plan_batch(histories, actions=[[0], [2]])
    assert len(plans) == 2 and all(plan.nodes_expanded == 3 for plan in plans)
    with pytest.raises(UsageError, match=r"past actions must be \[B, J\] for 2 roots"):
        search.plan_batch(histories, actions=[0, 2])
    with pytest.raises(UsageError, match=r"frames must be a batch of histories \[B, T, H, W\]"):
        search.plan_batch(blank_history())


def test_the_oracle_plans_one_root_at_a_time():
    env = replay("pong", [0] * 5)
    history = np.stack([env.observation] * 4)
    search = planner(OracleDynamics(env), constant_q(0, 6), 6)
    assert search.plan_batch(history[None])[0].nodes_expanded == 6
    with pytest.raises(UsageError, match=r"the oracle model plans at most 1 root\(s\) at a time, got 2"):
        search.plan_batch(np.stack([history] * 2))


def test_consensus_names_the_history_it_was_given():
    """A history shorter than the members keep is refused with its own length (as a lone tree says it)."""
    from gantree.planning.consensus import ConsensusPlanner

    def q(frames):
        return torch.zeros(len(frames), 3)

    trees = [TreePlanner(CopyLastDynamics(), q, 3, TreeSearchConfig(depth=1, q_history=4))
             for _ in range(2)]
    with pytest.raises(UsageError, match="the history has 3 frames"):
        trees[0].plan(blank_history(3))
    with pytest.raises(UsageError, match="the history has 3 frames"):
        ConsensusPlanner(trees).plan(blank_history(3))


@pytest.mark.parametrize("returned,got", [(torch.zeros(1, 4), "(1, 4)"), (np.zeros((1, 3)), "ndarray")])
def test_a_q_network_of_the_wrong_shape_is_named_by_every_planner(returned, got):
    """A Q-network with another number of actions than the agent's (or not returning a tensor): the tree and
    the DQN alone both refuse it in one line rather than planning over the wrong actions."""
    from gantree.planning.greedy import GreedyPlanner

    def q(frames):
        return returned

    message = rf"the Q-network returned {re.escape(got)} for 1 histories; expected \[1, 3\]"
    with pytest.raises(UsageError, match=message):
        GreedyPlanner(q, 3, 4).plan(blank_history())
    with pytest.raises(UsageError, match=message):
        planner(CopyLastDynamics(), q, 3, depth=1).plan(blank_history())
