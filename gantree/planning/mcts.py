"""Monte Carlo tree search over any world model, with the DQN at the nodes (registry name ``mcts``).

pUCT as in MuZero (muzero-general's ``Node``, ``MinMaxStats``, ``ucb_score`` and ``backpropagate``), over
a :class:`~gantree.planning.tree.TreeModel` (a learned model through its adapter, or the emulator oracle)
instead of a learned latent model:

- each simulation walks down from the root by ``argmax_a U(s, a)``, with ``U = c(N) * P(s, a) * sqrt(N) /
  (1 + n(s, a)) + normalise(r(s, a) + gamma * V(child))`` (``c(N) = c_puct + log((N + c_base + 1) / c_base)``,
  value term 0 for an unvisited child, or with ``unvisited = "q"`` its normalised Q(s, a); ties broken at
  random), until it reaches a node not yet evaluated;
- evaluating a node is one model prediction (its frame, reward and game over) and one Q call: its value is
  ``max_a Q(s, a)`` (0 after a game over, in ``return`` mode), its children's prior
  ``P(s, .) = softmax(Q(s, .) / temperature)``; nodes ``max_depth`` steps down get no children;
- the value goes back up the path, ``value <- r + gamma * value`` at each step (``q`` value mode: r = 0),
  each node keeping the mean (or, ``backup = "max"``, the best over its children) of what reached it.

The root value of a first action is ``r(a) + gamma * V(child a)``: the DQN's ``Q(root, a)`` in the same units
(an action no simulation tried keeps that ``Q``). The action comes from the decision rule the tree uses
(:mod:`gantree.planning.rule`: blend w with Q, ties within tau to the DQN's action). The search is a
function of the root and ``seed``: its random tie-breaks are seeded from both.

A batch of B roots runs its searches side by side: simulation k of every root evaluates its new node in
ONE model call and ONE Q call (a model with ``max_roots``, the oracle, takes one root at a time).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from ..errors import UsageError, check_number
from .planner import Plan, PlannerRequest, QValues
from .rule import DEFAULT_TIE_TOLERANCE, check_depth, choose_actions, decision_scores, planning_settings
from .tree import Nodes, SearchInputs, TreeModel


@dataclass(frozen=True)
class MCTSConfig:
    """Options of the Monte Carlo tree search."""

    simulations: int = 64
    """Simulations per decision and root; each evaluates at most one new node (one model prediction)."""
    max_depth: int = 8
    """Agent steps below the root where the tree stops: nodes there are evaluated but get no children."""
    c_puct: float = 1.25
    """pb_c_init: the weight of the prior against the value in U (muzero-general's 1.25)."""
    c_base: float = 19_652.0
    """pb_c_base, in visits: the prior's weight grows by log((N + c_base + 1) / c_base) with the parent's N."""
    temperature: float = 1.0
    """Prior = softmax(Q / temperature), in Q units; ``inf`` gives a uniform prior."""
    unvisited: Literal["zero", "q"] = "zero"
    """The value term of U for a child no simulation has reached: ``zero`` (MuZero's: the normalised value
    0, the bottom of the range, so a first action with a good value keeps being chosen at small budgets),
    or ``q``, the DQN's own estimate of it, Q(parent, a), normalised like a backed-up value."""
    backup: Literal["mean", "max"] = "mean"
    """A node's value: the ``mean`` of the values backed up through it (MuZero), or the ``max`` over its
    visited children (their own value before any), which on a fully expanded tree is the tree's value."""
    gamma: float = 0.99
    """Discount per agent step."""
    value_mode: Literal["auto", "q", "return"] = "auto"
    """``q``: no rewards; ``return``: the model's rewards and game over along the path (as the tree's);
    ``auto``: ``return`` when the model predicts rewards."""
    clip_rewards: bool = True
    """Clip rewards to [-1, 1] as DQN training does."""
    q_history: int = 4
    """Frames the Q-network stacks."""
    tie_tolerance: float = DEFAULT_TIE_TOLERANCE
    """tau, in value units: root scores within this of the best are ties, which go to the DQN's action."""
    blend: float = 1.0
    """w: each first action is scored ``w * value + (1 - w) * Q(root, a)``."""
    seed: int = 0
    """Seeds the tie-breaks (with a digest of each root)."""
    device: str = "cpu"
    """Where node histories live (the model and the Q-network move their inputs to their own device; the
    registry's builders leave this on the CPU)."""

    def __post_init__(self):
        if isinstance(self.simulations, bool) or not isinstance(self.simulations, int) or self.simulations < 1:
            raise UsageError(f"simulations must be an integer >= 1, got {self.simulations!r}")
        check_depth(self.max_depth)
        for name in ("c_puct", "c_base", "temperature", "gamma", "tie_tolerance", "blend"):
            check_number(name, getattr(self, name))
        checks = [(self.c_puct >= 0, f"c_puct must be >= 0, got {self.c_puct}"),
                  (self.c_base > 0, f"c_base must be > 0, got {self.c_base}"),
                  (self.temperature > 0, f"temperature must be > 0, got {self.temperature}"),
                  (self.backup in ("mean", "max"), f"backup must be mean or max, got {self.backup!r}"),
                  (self.unvisited in ("zero", "q"), f"unvisited must be zero or q, got {self.unvisited!r}"),
                  (0.0 < self.gamma <= 1.0, f"gamma must be in (0, 1], got {self.gamma}"),
                  (self.value_mode in ("auto", "q", "return"), f"value_mode must be auto, q or return, got "
                                                               f"{self.value_mode!r}"),
                  (self.tie_tolerance >= 0, f"tie_tolerance must be >= 0, got {self.tie_tolerance}"),
                  (0.0 <= self.blend <= 1.0, f"blend must be in [0, 1], got {self.blend}")]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)


class MinMaxStats:
    """The range of values seen in one search, to bring the value term of U into [0, 1]."""

    def __init__(self):
        self.maximum, self.minimum = -math.inf, math.inf

    def update(self, value: float) -> None:
        self.maximum, self.minimum = max(self.maximum, value), min(self.minimum, value)

    def normalize(self, value: float) -> float:
        return (value - self.minimum) / (self.maximum - self.minimum) if self.maximum > self.minimum else value


class Node:
    """One node: its prior, the action and step into it (reward, game over), its statistics, its children."""

    def __init__(self, prior: float, depth: int, action: int = -1, q_estimate: float = 0.0):
        self.prior, self.depth, self.action = prior, depth, action
        self.q_estimate = q_estimate
        """Q(parent, action): the DQN's estimate of reward + gamma * value before any visit (in ``q`` value
        mode, where a visited child's value carries no reward, this estimate still counts it)."""
        self.visits, self.value_sum, self.best = 0, 0.0, None
        self.reward, self.terminal = 0.0, False
        self.leaf_value: float | None = None
        """max_a Q of the node (0 when terminal); ``None`` until evaluated."""
        self.state: Nodes | None = None
        """The model's node (history, emulator snapshot), once evaluated."""
        self.children: dict[int, Node] = {}

    def value(self, backup: str) -> float:
        if backup == "max" and self.best is not None:
            return self.best
        return self.value_sum / self.visits if self.visits else 0.0


class MCTSPlanner:
    """pUCT search over a model with the DQN's Q as prior and value (see the module docstring).

    Args:
        model: a learned :class:`~gantree.models.dynamics.Dynamics` or any :class:`TreeModel`.
        q_values: the Q-network, frames uint8 [B, q_history, ...] -> float [B, num_actions].
        num_actions: A, the actions at every node.
        config: search options.
    """

    name = "mcts"

    def __init__(self, model, q_values: QValues, num_actions: int, config: MCTSConfig | None = None):
        self.config = config = config or MCTSConfig()
        self.inputs = SearchInputs(model, q_values, num_actions, config.q_history, config.device)
        self.model: TreeModel = self.inputs.model
        self.num_actions = self.inputs.num_actions
        self.frames_kept, self.actions_kept = self.inputs.frames_kept, self.inputs.actions_kept

    def settings(self) -> dict[str, Any]:
        c = self.config
        return {"depth": c.max_depth, "tie_tolerance": c.tie_tolerance, "blend": c.blend,
                "simulations": c.simulations, "c_puct": c.c_puct, "temperature": c.temperature, "backup": c.backup,
                "unvisited": c.unvisited, **({"value_reader": True} if self.inputs.value_reader else {})}

    @property
    def gamma(self) -> float:
        """The discount per agent step the search plans at."""
        return self.config.gamma

    def describe(self) -> str:
        return f"MCTS {self.config.simulations} simulations, depth <= {self.config.max_depth}"

    def q_scale(self, mode: str) -> float:
        """1: a first action's value, r + gamma * V(child), is in Q's units in both value modes (in ``q`` mode,
        where r = 0, gamma^k max Q at depth k estimates Q(root, a) as far as the DQN's Q is Bellman-consistent
        with the model's frames; the tree's leaves, all at depth d, are scaled by gamma^d instead)."""
        return 1.0

    @torch.no_grad()
    def plan(self, frames, actions=None) -> Plan:
        """Search from one history (as :meth:`gantree.planning.tree.TreePlanner.plan`)."""
        return self._search(self.inputs.roots(frames, actions, batched=False))[0]

    @torch.no_grad()
    def plan_batch(self, frames, actions=None) -> list[Plan]:
        """Search from B histories side by side (frames uint8 [B, T, ...], actions int [B, T'] or None)."""
        return self._search(self.inputs.roots(frames, actions, batched=True))

    # --- one search per root, in lockstep ------------------------------------------------------
    def _search(self, roots: Nodes) -> list[Plan]:
        started = time.perf_counter()
        count = len(roots)
        root_q = self.inputs.q(roots.frames)
        trees = [_Search(self, roots.take(torch.tensor([b])), root_q[b], key)
                 for b, key in enumerate(self.model.keys(roots))]
        self.mode, calls = None, 0
        for _ in range(self.config.simulations):
            paths = [tree.select() for tree in trees]
            pending = [(tree, path) for tree, path in zip(trees, paths, strict=True) if path[-1].leaf_value is None]
            if pending:
                self._evaluate(pending)
                calls += 1
            for tree, path in zip(trees, paths, strict=True):
                tree.backpropagate(path)
        seconds = (time.perf_counter() - started) / count
        return self._plans(trees, root_q, seconds, calls)

    def _evaluate(self, pending: list) -> None:
        """Evaluate the new leaf of each (search, path): one model call and one Q call for all."""
        parents = Nodes.cat([path[-2].state for _, path in pending])
        actions = torch.tensor([path[-1].action for _, path in pending])
        expansion = self.inputs.expand(parents, actions)
        self.mode = self.mode or self.inputs.value_mode(expansion, self.config.value_mode)
        step = self.inputs.step_rewards(expansion, self.mode, self.config.clip_rewards)
        q = self.inputs.q(expansion.children.frames, predicted=True)
        for i, (tree, path) in enumerate(pending):
            reward, done = (0.0, False) if step is None else (float(step[0][i]), bool(step[1][i]))
            tree.expand(path[-1], expansion.children.take(torch.tensor([i])), reward, done, q[i])

    def _plans(self, trees: list, root_q: torch.Tensor, seconds: float, calls: int) -> list[Plan]:
        config, gamma = self.config, self.config.gamma
        values = torch.tensor([[c.reward + gamma * c.value(config.backup) if c.visits else float(root_q[b, a])
                                for a, c in sorted(t.root.children.items())] for b, t in enumerate(trees)],
                              dtype=torch.float64)
        greedy = root_q.argmax(dim=1)
        scores = decision_scores(root_q.double(), values, config.blend, self.q_scale(self.mode or "q"))
        chosen = choose_actions(scores.numpy(), greedy.numpy(), config.tie_tolerance)
        plans = []
        for b, tree in enumerate(trees):
            visits = torch.tensor([c.visits for _, c in sorted(tree.root.children.items())], dtype=torch.int64)
            plans.append(Plan(
                action=int(chosen[b]), root_values=values[b], scores=scores[b], greedy_action=int(greedy[b]),
                root_q=root_q[b], leaf_values=torch.tensor(tree.evaluated, dtype=torch.float64),
                depth=tree.deepest, model=self.model.name, value_mode=self.mode or "q",
                nodes_expanded=len(tree.evaluated), leaves_evaluated=len(tree.evaluated), seconds=seconds,
                model_calls=calls, q_calls=1 + calls, first_frames=tree.first_frames(),
                extras={"visits": visits, "simulations": config.simulations, "max_depth": config.max_depth}))
        return plans


class _Search:
    """The tree of one root: selection, expansion and backup (muzero-general's, with a TreeModel)."""

    def __init__(self, planner: MCTSPlanner, root: Nodes, root_q: torch.Tensor, key: bytes):
        self.config, self.num_actions = planner.config, planner.num_actions
        self.rng = np.random.default_rng([self.config.seed, int.from_bytes(key[:8], "little")])
        self.stats = MinMaxStats()
        self.root = Node(1.0, 0)
        self.root.state, self.root.leaf_value = root, float(root_q.max())
        self._add_children(self.root, root_q)
        self.evaluated: list[float] = []
        """The value of each node evaluated, in order."""
        self.deepest = 0

    def _add_children(self, node: Node, q: torch.Tensor) -> None:
        temperature = self.config.temperature
        logits = torch.zeros_like(q, dtype=torch.float64) if math.isinf(temperature) else q.double() / temperature
        for action, (prior, estimate) in enumerate(zip(torch.softmax(logits, dim=0).tolist(), q.tolist(),
                                                       strict=True)):
            node.children[action] = Node(prior, node.depth + 1, action, estimate)

    def ucb(self, parent: Node, child: Node) -> float:
        c = self.config
        weight = math.log((parent.visits + c.c_base + 1) / c.c_base) + c.c_puct
        prior = weight * math.sqrt(parent.visits) / (child.visits + 1) * child.prior
        if child.visits:
            value = self.stats.normalize(child.reward + c.gamma * child.value(c.backup))
        else:
            value = self.stats.normalize(child.q_estimate) if c.unvisited == "q" else 0.0
        return prior + value

    def select(self) -> list[Node]:
        """The path from the root to the node this simulation evaluates (or, at the bottom, re-values)."""
        node, path = self.root, [self.root]
        while node.children:
            scores = [self.ucb(node, child) for child in node.children.values()]
            best = max(scores)
            tied = [a for a, score in zip(node.children, scores, strict=True) if score == best]
            node = node.children[tied[0] if len(tied) == 1 else int(self.rng.choice(tied))]
            path.append(node)
        return path

    def expand(self, node: Node, state: Nodes, reward: float, done: bool, q: torch.Tensor) -> None:
        """Give ``node`` its model state, step and value; children below ``max_depth`` unless the game ended."""
        node.state, node.reward, node.terminal = state, reward, done
        node.leaf_value = 0.0 if done else float(q.max())
        self.evaluated.append(node.leaf_value)
        self.deepest = max(self.deepest, node.depth)
        if not done and node.depth < self.config.max_depth:
            self._add_children(node, q)

    def backpropagate(self, path: list[Node]) -> None:
        gamma, backup = self.config.gamma, self.config.backup
        value = path[-1].leaf_value
        for node in reversed(path):
            node.value_sum += value
            node.visits += 1
            if backup == "max":
                seen = [c.reward + gamma * c.value(backup) for c in node.children.values() if c.visits]
                node.best = max(seen) if seen else node.leaf_value
                value = node.best
            self.stats.update(node.reward + gamma * node.value(backup))
            value = node.reward + gamma * value

    def first_frames(self) -> torch.Tensor | None:
        """uint8 [A, ...]: the next frame of each first action, when every one was evaluated."""
        children = [self.root.children[a] for a in range(self.num_actions)]
        if any(c.state is None for c in children):
            return None
        return torch.cat([c.state.frames[:, -1] for c in children]).cpu()


MCTS_OPTIONS = ("simulations", "c_puct", "c_base", "temperature", "unvisited", "backup", "seed", "value_mode")
"""The planner options ``build`` takes from a request (``load_agent(..., simulations=...)``)."""


def build(request: PlannerRequest) -> MCTSPlanner:
    """The registry's builder: MCTS over ``request.model``; tie tolerance and blend left ``None`` come from
    the model's checkpoint or the defaults, the maximum depth from ``request.depth`` or :class:`MCTSConfig`.
    A checkpoint's rule was fitted for the tree at its depth: give ``tie_tolerance`` and ``blend`` to MCTS
    explicitly where that matters."""
    unknown = sorted(set(request.options) - set(MCTS_OPTIONS))
    if unknown:
        raise UsageError(f"MCTS takes no option {', '.join(unknown)} (its options: {', '.join(MCTS_OPTIONS)})")
    rule = planning_settings(request.model, None, request.tie_tolerance, request.blend)
    options = {k: v for k, v in request.options.items() if v is not None}
    if request.depth is not None:
        options["max_depth"] = check_depth(request.depth)
    config = MCTSConfig(gamma=request.gamma, q_history=request.q_history, tie_tolerance=rule["tie_tolerance"],
                        blend=rule["blend"], **options)
    return MCTSPlanner(request.model, request.q_values, request.num_actions, config)
