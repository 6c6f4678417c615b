import numpy as np
import pytest
import torch

from gantree.errors import UsageError
from gantree.planning import MCTSConfig, MCTSPlanner
from gantree.planning.oracle import OracleDynamics
from tests.test_planning import (
    RANDOM_OUTCOMES,
    ROOT_PATHS,
    VALUES,
    PathDynamics,
    PathQ,
    blank_history,
    hashed_value,
    path_history,
    planner,
    replay,
)

EXHAUSTIVE = dict(c_puct=1e9, temperature=float("inf"))
"""A prior that outweighs every value and is uniform: each simulation takes the least visited child, so
A + A^2 + ... + A^d simulations evaluate every node of the depth-d tree once."""


def mcts(model, q, num_actions, **options):
    return MCTSPlanner(model, q, num_actions, MCTSConfig(**options))


def full_tree(num_actions, depth):
    return sum(num_actions**k for k in range(1, depth + 1))


@pytest.mark.parametrize("outcomes", [None, RANDOM_OUTCOMES], ids=["q", "return"])
@pytest.mark.parametrize("num_actions,depth", [(3, 1), (3, 2), (3, 3), (4, 3)])
def test_a_full_budget_with_max_backup_is_the_tree(outcomes, num_actions, depth):
    dynamics = PathDynamics(outcomes=outcomes)
    q = PathQ(num_actions, {**VALUES, **{(0, 2, 1): 9.0}} if outcomes is None else {}, default=hashed_value)
    tree = planner(dynamics, q, num_actions, depth=depth, gamma=0.9, tie_tolerance=0.0).plan(blank_history())
    search = mcts(dynamics, q, num_actions, simulations=full_tree(num_actions, depth), max_depth=depth, gamma=0.9,
                  backup="max", tie_tolerance=0.0, **EXHAUSTIVE)
    plan = search.plan(blank_history())
    # The tree's q-mode values are its leaves' max Q; MCTS discounts each step, so it is gamma^d of them.
    scale = 0.9**depth if outcomes is None else 1.0
    assert plan.root_values.tolist() == pytest.approx((scale * tree.root_values).tolist(), rel=1e-9, abs=1e-12)
    assert plan.action == tree.action and plan.value_mode == tree.value_mode and plan.depth == depth
    if outcomes is None:  # no game over: every node of the tree evaluated once
        assert plan.nodes_expanded == full_tree(num_actions, depth) == tree.nodes_expanded
        assert plan.extras["visits"].tolist() == [full_tree(num_actions, depth) // num_actions] * num_actions


def test_picks_what_the_tree_picks_at_each_depth():
    """VALUES hides the best path deeper at each depth (see test_planning): MCTS follows it at the default
    mean backup and exploration, given the budget of the full tree and the same maximum depth."""
    for depth, action in [(1, 1), (2, 2), (3, 0)]:
        tree = planner(PathDynamics(), PathQ(3, VALUES), 3, depth=depth).plan(blank_history())
        plan = mcts(PathDynamics(), PathQ(3, VALUES), 3, simulations=4 * full_tree(3, depth), max_depth=depth,
                    temperature=float("inf")).plan(blank_history())
        assert tree.action == action == plan.action, depth


def test_mean_values_of_a_hand_built_tree():
    """Two actions, depth 2, 6 simulations, everything visited evenly: action 1 ends the game at once.

    child 0: r = 1, V = 1; its children r = 0.5, V = 4 and r = 0, V = 0: backups 1, 0.5 + 0.5 * 4, 0 + 0.5 * 0,
    mean 3.5 / 3, so the root value of action 0 is 1 + 0.5 * 3.5 / 3. child 1: r = 0, game over: value 0."""
    outcomes = {(0,): (1.0, False), (1,): (0.0, True), (0, 0): (0.5, False), (0, 1): (0.0, False)}
    values = {(0,): 1.0, (1,): 2.0, (0, 0): 4.0, (0, 1): 0.0}
    search = mcts(PathDynamics(outcomes=outcomes), PathQ(2, values), 2, simulations=6, max_depth=2, gamma=0.5,
                  clip_rewards=False, **EXHAUSTIVE)
    plan = search.plan(blank_history())
    assert plan.value_mode == "return" and plan.extras["visits"].tolist() == [3, 3]
    assert plan.root_values.tolist() == pytest.approx([1 + 0.5 * 3.5 / 3, 0.0], rel=1e-12)
    assert plan.action == 0 and plan.nodes_expanded == 4  # the terminal child is evaluated once, then re-valued
    q_mode = mcts(PathDynamics(), PathQ(2, {**values, (1, 0): 1.0, (1, 1): 3.0}), 2, simulations=6, max_depth=2,
                  gamma=0.5, **EXHAUSTIVE).plan(blank_history())
    # child 0: backups 1, 0.5 * 4, 0.5 * 0 -> 1; child 1: 2, 0.5 * 1, 0.5 * 3 -> 4 / 3; then one step of 0.5
    assert q_mode.value_mode == "q" and q_mode.root_values.tolist() == pytest.approx([0.5, 2 / 3], rel=1e-12)
    assert q_mode.action == 1 and q_mode.leaf_values.shape == (6,)


def test_deterministic_given_a_seed_and_the_root():
    q = PathQ(3, default=hashed_value)
    options = dict(simulations=20, max_depth=4, temperature=float("inf"))
    first = mcts(PathDynamics(), q, 3, seed=1, **options)
    plans = [first.plan(path_history(path)) for path in ROOT_PATHS]
    again = mcts(PathDynamics(), q, 3, seed=1, **options)
    for path, plan in zip(reversed(ROOT_PATHS), reversed(plans), strict=True):  # another order: the same plans
        other = again.plan(path_history(path))
        assert torch.equal(other.root_values, plan.root_values) and torch.equal(other.leaf_values, plan.leaf_values)
        assert torch.equal(other.extras["visits"], plan.extras["visits"])
    seeds = {tuple(mcts(PathDynamics(), q, 3, seed=seed, **options).plan(blank_history()).leaf_values.tolist())
             for seed in range(6)}
    assert len(seeds) > 1  # the seed does decide the tie-breaks


def test_a_batch_of_roots_is_one_root_at_a_time_in_one_model_call_per_simulation():
    calls = []

    class Counting(PathDynamics):
        def step(self, frames, actions):
            calls.append(len(frames))
            return super().step(frames, actions)

    search = mcts(Counting(outcomes=RANDOM_OUTCOMES), PathQ(4, default=hashed_value), 4, simulations=30, max_depth=3)
    histories = np.stack([path_history(path) for path in ROOT_PATHS])
    alone = [search.plan(history) for history in histories]
    calls.clear()
    batch = search.plan_batch(histories)
    assert len(calls) <= 30 and max(calls) == len(ROOT_PATHS)
    for one, many in zip(alone, batch, strict=True):
        assert torch.equal(one.root_values, many.root_values) and one.action == many.action
        assert torch.equal(one.extras["visits"], many.extras["visits"])


def test_mcts_over_the_oracle_on_real_pong_frames():
    prefix = [t % 4 for t in range(25)]
    live, untouched = replay("pong", prefix), replay("pong", prefix)
    history = np.stack([live.observation] * 4)
    before = live.observation.copy()
    weights = torch.linspace(-1, 1, 6, dtype=torch.float64)

    def q_values(stacks):  # the frames' brightness, a value that differs between states
        return (stacks[:, -1].double().mean(dim=(1, 2))[:, None] * weights / 1000).float()

    plan = mcts(OracleDynamics(live), q_values, 6, simulations=40, max_depth=3).plan(history)
    assert plan.model == "oracle" and plan.value_mode == "return" and 6 <= plan.nodes_expanded <= 40
    assert plan.extras["visits"].sum() == 40 and plan.depth == 3
    truth = []
    for action in range(6):
        twin = replay("pong", prefix)
        truth.append(twin.step(action)[0])
    assert plan.first_frames is not None
    assert all(np.array_equal(plan.first_frames[a].numpy(), truth[a]) for a in range(6))
    assert np.array_equal(live.observation, before)
    for t in range(30):
        got, want = live.step((3 * t) % 6), untouched.step((3 * t) % 6)
        assert np.array_equal(got[0], want[0]) and got[1:] == want[1:]


def test_unvisited_children_valued_by_q_widen_a_small_search():
    # Depth 1, the children worth 0.5, 0.9, 0.1; the DQN's Q at the root ranks action 1 second.
    q = PathQ(3, VALUES, root_q=[0.6, 0.55, 0.2])
    zero = mcts(PathDynamics(), q, 3, simulations=6, max_depth=1, tie_tolerance=0.0).plan(blank_history())
    # MuZero's zero value for unvisited children: the first child reached keeps every later simulation.
    assert (zero.extras["visits"] > 0).sum() == 1 and zero.nodes_expanded == 1
    by_q = mcts(PathDynamics(), q, 3, simulations=6, max_depth=1, tie_tolerance=0.0, unvisited="q").plan(blank_history())
    # Valued by Q(root, a), the unvisited children stay in the race: the best one is found and taken.
    assert by_q.extras["visits"][1] > 0 and by_q.action == 1
    assert by_q.root_values[1] == pytest.approx(0.99 * 0.9)


@pytest.mark.parametrize(
    "options,message",
    [
        ({"simulations": 0}, "simulations must be an integer >= 1"),
        ({"max_depth": 0}, "depth must be an integer in 1..64"),
        ({"backup": "min"}, "backup must be mean or max"),
        ({"temperature": 0.0}, "temperature must be > 0"),
        ({"blend": 2.0}, "blend must be in"),
        ({"unvisited": "prior"}, "unvisited must be zero or q"),
    ],
)
def test_bad_options(options, message):
    with pytest.raises(UsageError, match=message):
        MCTSConfig(**options)
