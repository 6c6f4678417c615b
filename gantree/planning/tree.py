"""Breadth-first tree search over any world model (Algorithm 1 of the seed paper).

From the current history, every action is tried at every node down to depth ``d``; each leaf is
scored with the DQN, ``V(s) = max_a Q(s, a)``, and the agent takes the first action of the path
to the best leaf (like MPC). All nodes of one depth go through the model in ONE batched call
(``A**k`` nodes at depth ``k``) and all leaves through the Q-network in ONE call.

A model enters the tree through a small node-expansion interface, :class:`TreeModel`:
``root(frames, actions) -> Nodes`` and ``expand(nodes, actions) -> Expansion``. A node is the
recent past along its path (frames and actions, what learned models and the Q-network see) plus,
for the emulator oracle only, an emulator snapshot. :class:`DynamicsTreeModel` adapts any learned
:class:`~gantree.models.dynamics.Dynamics`; :class:`~gantree.planning.oracle.OracleDynamics` is the
emulator of a live env.

Paths are numbered in base ``A`` with the first action most significant: path ``p`` at depth
``k + 1`` is path ``p // A`` at depth ``k`` followed by action ``p % A``.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import torch

from ..errors import UsageError
from ..models.dynamics import Dynamics

DEFAULT_TIE_TOLERANCE = 0.02
"""tau's default: root scores within 0.02 of the best are ties, and a tie goes to the DQN's action.

Measured on Pong (pretrained/pong/dqn.pt, depth 1 over the oracle): the successors of one state
differ by a paddle's pixel, their values by ~0.04 on average against ~0.10 between the DQN's own
Q(s, a), and a strict argmax over them agreed with the DQN's choice in 20% of 600 decisions: mostly
noise. Over 10 games it scored -14.9 against the DQN's -3.6, and +3.2 with 0.02 (results/pong/README.md).
``gantree eval-planner`` fits tau (and the blend w) for a model on states of its own."""

MAX_DEPTH = 64
"""A sanity bound on d (the leaf count A**d is capped separately by ``max_leaves``)."""


def check_depth(depth) -> int:
    """``depth`` as the tree depth d, an integer in 1..MAX_DEPTH, or a one-line UsageError."""
    if isinstance(depth, bool) or not isinstance(depth, int | np.integer) or not 1 <= depth <= MAX_DEPTH:
        shown = repr(depth) if len(repr(depth)) <= 20 else repr(depth)[:17] + "..."
        raise UsageError(f"tree depth must be an integer in 1..{MAX_DEPTH}, got {shown}")
    return int(depth)


def decision_scores(root_q, root_values, blend: float, q_scale: float):
    """Scores of the first actions, ``blend * root_values + (1 - blend) * root_q / q_scale`` (numpy or
    torch, any leading batch shape; float64). ``q_scale`` is ``gamma**d`` in ``q`` value mode, else 1."""
    return blend * root_values + (1.0 - blend) * root_q / q_scale


def choose_actions(scores: np.ndarray, greedy: np.ndarray, tie_tolerance: float) -> np.ndarray:
    """Algorithm 1's choice with a trust margin, batched: scores float [S, A], the DQN's actions int [S]
    -> int64 [S]. Scores within ``tie_tolerance`` of the best are tied; a tie goes to the DQN's action,
    else to the lowest tied index."""
    scores = np.asarray(scores, dtype=np.float64)
    greedy = np.asarray(greedy, dtype=np.int64)
    rows = np.arange(len(scores))
    tied = scores >= scores.max(axis=1, keepdims=True) - tie_tolerance
    return np.where(tied[rows, greedy], greedy, tied.argmax(axis=1)).astype(np.int64)


QValues = Callable[[torch.Tensor], torch.Tensor]
"""A Q-network: frames uint8 [B, q_history, H, W] (or [B, q_history, C, H, W]) -> float [B, A]."""


# ---------------------------------------------------------------------------------------------
# Nodes and the node-expansion interface
# ---------------------------------------------------------------------------------------------


@dataclass
class Nodes:
    """A batch of B tree nodes: the recent past along the path to each."""

    frames: torch.Tensor
    """uint8 [B, K, H, W] (or [B, K, C, H, W]): the last K frames on the path, oldest first: the
    root's own history, then the frames the model produced."""
    actions: torch.Tensor
    """int64 [B, J]: the last J actions on the path, oldest first (the root's past actions, then
    the path's); the one that produced the last frame is last."""
    states: list | None = None
    """One model state per node that frames cannot carry (the oracle's emulator snapshots);
    ``None`` for learned models."""

    def __len__(self) -> int:
        return self.frames.shape[0]

    def take(self, index: torch.Tensor) -> Nodes:
        """The nodes at ``index`` (int64 [N], repeats allowed), in that order."""
        states = None if self.states is None else [self.states[i] for i in index.tolist()]
        device_index = index.to(self.frames.device)
        return Nodes(self.frames[device_index], self.actions[device_index], states)

    def extend(self, next_frames: torch.Tensor, actions: torch.Tensor, states: list | None = None) -> Nodes:
        """The children reached by taking ``actions`` (int64 [B]) here and seeing ``next_frames``
        (uint8 [B, H, W]): the oldest frame and action drop out, so K and J stay fixed."""
        frames = torch.cat([self.frames[:, 1:], next_frames[:, None].to(self.frames.device)], dim=1)
        if self.actions.shape[1]:
            past = torch.cat([self.actions[:, 1:], actions[:, None].to(self.actions.device)], dim=1)
        else:
            past = self.actions
        return Nodes(frames, past, states)


@dataclass
class Expansion:
    """What expanding B nodes with one action each gives."""

    children: Nodes
    """The B child nodes (their last frame is the predicted or emulated next frame)."""
    rewards: torch.Tensor | None = None
    """float [B]: raw reward of each step, when the model gives rewards."""
    dones: torch.Tensor | None = None
    """bool [B]: the step ended the game, when the model gives termination."""


@runtime_checkable
class TreeModel(Protocol):
    """What the tree search needs from a world: a root and batched expansion."""

    name: str
    """What the model is (``oracle`` for the emulator), recorded in every :class:`Plan`."""
    history: int
    """Frames of context ``expand`` reads (the last ``history`` of ``Nodes.frames``)."""
    action_history: int
    """Actions of context ``expand`` reads, counting the one being taken."""

    def root(self, frames: torch.Tensor, actions: torch.Tensor) -> Nodes:
        """One node from a history: frames uint8 [K, H, W], past actions int64 [J]."""
        ...

    def expand(self, nodes: Nodes, actions: torch.Tensor) -> Expansion:
        """Take ``actions[b]`` (int64 [B]) at ``nodes[b]``, all B in one batch."""
        ...

    def keys(self, nodes: Nodes) -> list[bytes]:
        """One digest per node, equal exactly when two nodes expand identically (for merging)."""
        ...


def history_keys(nodes: Nodes, extra: list[bytes] | None = None) -> list[bytes]:
    """Digests of each node's frames and actions (plus ``extra[b]``, e.g. an emulator state)."""
    frames = nodes.frames.cpu().numpy()
    actions = nodes.actions.cpu().numpy()
    keys = []
    for b in range(len(nodes)):
        digest = hashlib.blake2b(frames[b].tobytes(), digest_size=16)
        digest.update(actions[b].tobytes())
        if extra is not None:
            digest.update(extra[b])
        keys.append(digest.digest())
    return keys


class DynamicsTreeModel:
    """Any learned :class:`Dynamics` as a :class:`TreeModel`: nodes carry frame and action
    histories, and expanding calls ``dynamics.step`` once on the whole batch."""

    def __init__(self, dynamics: Dynamics):
        self.dynamics = dynamics
        self.name = getattr(dynamics, "name", type(dynamics).__name__)
        self.history = int(dynamics.history)
        self.action_history = int(dynamics.action_history)
        self.frame_shape = getattr(dynamics, "frame_shape", None)

    def root(self, frames: torch.Tensor, actions: torch.Tensor) -> Nodes:
        return Nodes(frames[None], actions[None])

    def expand(self, nodes: Nodes, actions: torch.Tensor) -> Expansion:
        j = self.action_history
        actions = actions.to(nodes.actions.device)
        with_new = torch.cat([nodes.actions, actions[:, None]], dim=1)
        step = self.dynamics.step(nodes.frames[:, -self.history :], with_new[:, with_new.shape[1] - j :])
        expected = (len(nodes), *nodes.frames.shape[2:])
        if tuple(step.next_frame.shape) != expected or step.next_frame.dtype != torch.uint8:
            raise UsageError(
                f"the {self.name} model predicted {step.next_frame.dtype} frames {tuple(step.next_frame.shape)} "
                f"from frames {tuple(nodes.frames.shape[2:])}; expected uint8 {expected}: "
                "is it trained for this frame size?"
            )
        return Expansion(nodes.extend(step.next_frame, actions), step.reward, step.done)

    def keys(self, nodes: Nodes) -> list[bytes]:
        return history_keys(nodes)


def as_tree_model(model: TreeModel | Dynamics) -> TreeModel:
    """A :class:`TreeModel` as is; a :class:`Dynamics` wrapped in :class:`DynamicsTreeModel`."""
    if all(hasattr(model, name) for name in ("root", "expand", "keys")):
        return model
    if isinstance(model, Dynamics):
        return DynamicsTreeModel(model)
    raise UsageError(f"{type(model).__name__} is neither a Dynamics (history, action_history, step) nor a TreeModel")


# ---------------------------------------------------------------------------------------------
# Search
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TreeSearchConfig:
    """Options of the breadth-first tree search."""

    depth: int = 1
    """d: agent steps looked ahead, >= 1 (the paper used 1). There are A**d leaves."""
    gamma: float = 0.99
    """Discount per agent step, used in ``return`` value mode."""
    value_mode: Literal["auto", "q", "return"] = "auto"
    """How a leaf is scored. ``q``: max_a Q(leaf), the paper's V(s). ``return``: the discounted
    path reward sum_{k<d} gamma^k r_k + gamma^d max_a Q(leaf), where a path stops at predicted
    game over (a terminal node is worth its rewards only, so are the nodes below it); needs a
    model that predicts rewards (done is optional: none means never over). ``auto``: ``return``
    when the model predicts rewards, else ``q``."""
    clip_rewards: bool = True
    """Clip path rewards to [-1, 1] as DQN training does, so rewards and Q-values share one scale."""
    q_history: int = 4
    """Frames the Q-network stacks (its input channels)."""
    max_leaves: int = 100_000
    """Refuse trees with more than this many leaves (A**d): time and memory grow as A**d."""
    merge_duplicates: bool = False
    """Expand nodes that are identical for the model (same frames, action history and model
    state) once, and score leaves with identical Q-input once. Values are unchanged. A model
    that sees j >= 2 actions tells siblings apart by their last action, so only leaves merge."""
    tie_tolerance: float = DEFAULT_TIE_TOLERANCE
    """tau, the trust margin: root scores within this much of the best (value units) count as tied;
    ties go to the DQN's own greedy action at the root, else to the lowest action index. So the tree
    overrides the DQN only where its margin exceeds tau (0: the paper's strict argmax)."""
    blend: float = 1.0
    """w: each first action is scored ``w * V_tree(a) + (1 - w) * Q(root, a) / c``, the tree's backed-up
    value blended with the DQN's own Q, where ``c = gamma**d`` in ``q`` value mode (the tree's values
    are undiscounted max Q at the leaves) and 1 in ``return`` mode. 1 is Algorithm 1 (the tree alone),
    0 the DQN alone."""
    device: str = "cpu"
    """Where node histories live and the model and Q-network are called."""

    def __post_init__(self):
        check_depth(self.depth)
        if not 0.0 < self.gamma <= 1.0:
            raise UsageError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.value_mode not in ("auto", "q", "return"):
            raise UsageError(f"value_mode must be auto, q or return, got {self.value_mode!r}")
        if self.q_history < 1:
            raise UsageError(f"q_history must be >= 1, got {self.q_history}")
        if self.max_leaves < 1:
            raise UsageError(f"max_leaves must be >= 1, got {self.max_leaves}")
        if not self.tie_tolerance >= 0:
            raise UsageError(f"tie_tolerance must be >= 0, got {self.tie_tolerance}")
        if not 0.0 <= self.blend <= 1.0:
            raise UsageError(f"blend must be in [0, 1], got {self.blend}")


@dataclass
class Plan:
    """The result of one search: the action to take and what led to it."""

    action: int
    """First action of the best path."""
    root_values: torch.Tensor
    """float64 [A]: best leaf value reachable through each first action."""
    greedy_action: int
    """argmax_a Q(root, a): the DQN's own choice, which wins ties."""
    root_q: torch.Tensor
    """float32 [A]: Q(root, .)."""
    leaf_values: torch.Tensor
    """float64 [A**d]: value of every path (path numbering in the module docstring)."""
    depth: int
    """d: the tree's depth."""
    model: str
    """Name of the model that expanded the tree (``oracle`` for the emulator)."""
    value_mode: str
    """``q`` or ``return``: how leaves were scored (``auto`` resolved)."""
    nodes_expanded: int
    """Tree nodes the model produced (one prediction each); A + A^2 + ... + A^d unmerged."""
    leaves_evaluated: int
    """Leaves the Q-network scored; A**d unmerged."""
    merged_nodes: int = 0
    """Model predictions saved by merging identical nodes."""
    merged_leaves: int = 0
    """Q-network evaluations saved by merging leaves with identical Q-input."""
    seconds: float = 0.0
    """Wall-clock time of the search."""
    model_calls: int = 0
    """Batched ``expand`` calls made."""
    first_frames: torch.Tensor | None = None
    """uint8 [A, H, W] (or [A, C, H, W]), CPU: the model's next frame x_{t+1} for each first action (the
    emulator's for the oracle); what a drawing of the decision shows. ``None`` from ``reference_plan``."""
    q_calls: int = 0
    """Q-network calls made (the root's greedy call included)."""
    scores: torch.Tensor | None = None
    """float64 [A]: what the choice maximised: the root values blended with Q(root, .) (``blend``);
    equal to ``root_values`` with the tree alone."""

    @property
    def overrode(self) -> bool:
        """The plan takes another action than the DQN's own greedy one."""
        return self.action != self.greedy_action


def _digest_frames(frames: torch.Tensor) -> list[bytes]:
    array = frames.cpu().numpy()
    return [hashlib.blake2b(array[b].tobytes(), digest_size=16).digest() for b in range(len(array))]


def _unique(keys: list[bytes]) -> tuple[torch.Tensor, torch.Tensor]:
    """(index of the first of each distinct key, int64 [U]; key number of every entry, int64 [N])."""
    number: dict[bytes, int] = {}
    inverse = [number.setdefault(key, len(number)) for key in keys]
    first = [0] * len(number)
    for position in reversed(range(len(keys))):
        first[inverse[position]] = position
    return torch.tensor(first, dtype=torch.int64), torch.tensor(inverse, dtype=torch.int64)


class TreePlanner:
    """Depth-d breadth-first search over a model with a DQN at the leaves (see the module docstring).

    Args:
        model: a learned :class:`Dynamics` or any :class:`TreeModel` (e.g. the emulator oracle).
        q_values: the Q-network, frames uint8 [B, q_history, ...] -> float [B, num_actions].
        num_actions: A, the actions tried at every node.
        config: search options.
    """

    def __init__(
        self,
        model: TreeModel | Dynamics,
        q_values: QValues,
        num_actions: int,
        config: TreeSearchConfig | None = None,
    ):
        self.model = as_tree_model(model)
        self.q_values = q_values
        self.config = config = config or TreeSearchConfig()
        self.num_actions = int(num_actions)
        if self.num_actions < 1:
            raise UsageError(f"num_actions must be >= 1, got {num_actions}")
        model_actions = getattr(self.model, "num_actions", None)
        if model_actions is not None and model_actions != self.num_actions:
            raise UsageError(f"the {self.model.name} model has {model_actions} actions, the planner {self.num_actions}")
        leaves = self.num_actions**config.depth
        if leaves > config.max_leaves:
            shown = f"{leaves:,}" if leaves < 10**12 else f"{self.num_actions}^{config.depth}"
            raise UsageError(
                f"depth {config.depth} with {self.num_actions} actions makes {shown} leaves, "
                f"over max_leaves={config.max_leaves:,}: lower the depth or raise the cap"
            )
        if self.model.history < 1 or self.model.action_history < 0:
            raise UsageError(f"the {self.model.name} model needs history >= 1 and action_history >= 0")
        # Nodes keep enough past for both the model and the Q-network.
        self.frames_kept = max(self.model.history, config.q_history)
        self.actions_kept = max(self.model.action_history - 1, 0)
        self.device = torch.device(config.device)

    # Inputs ------------------------------------------------------------------------------------
    def _root(self, frames, actions) -> Nodes:
        if not isinstance(frames, torch.Tensor):
            frames = torch.from_numpy(np.ascontiguousarray(np.asarray(frames)))
        if frames.dtype != torch.uint8:
            raise UsageError(f"frames must be uint8, got {frames.dtype}")
        if frames.ndim not in (3, 4):
            raise UsageError(
                f"frames must be a history [T, H, W] (gray) or [T, C, H, W] (RGB), got shape {tuple(frames.shape)}"
            )
        if frames.shape[0] < self.frames_kept:
            raise UsageError(
                f"the history has {frames.shape[0]} frames; the {self.model.name} model needs {self.model.history} "
                f"and the Q-network {self.config.q_history}"
            )
        model_shape = getattr(self.model, "frame_shape", None)
        if model_shape is not None and tuple(model_shape) != tuple(frames.shape[1:]):
            raise UsageError(
                f"the {self.model.name} model works on frames {tuple(model_shape)}, "
                f"the history has frames {tuple(frames.shape[1:])}"
            )
        actions = torch.as_tensor(np.asarray([] if actions is None else actions), dtype=torch.int64).reshape(-1)
        if actions.shape[0] < self.actions_kept:
            raise UsageError(
                f"the {self.model.name} model sees {self.model.action_history} actions, so it needs the last "
                f"{self.actions_kept} past actions; got {actions.shape[0]}"
            )
        kept = actions[actions.shape[0] - self.actions_kept :]
        if kept.numel() and not bool(((kept >= 0) & (kept < self.num_actions)).all()):
            raise UsageError(f"past actions {kept.tolist()} are out of range 0..{self.num_actions - 1}")
        return self.model.root(frames[-self.frames_kept :].to(self.device), kept.to(self.device))

    def _q(self, frames: torch.Tensor) -> torch.Tensor:
        """Q-values float32 [B, A] (CPU) of nodes' frame histories uint8 [B, K, ...]."""
        q = self.q_values(frames[:, -self.config.q_history :])
        shape = (frames.shape[0], self.num_actions)
        if not isinstance(q, torch.Tensor) or tuple(q.shape) != shape:
            got = tuple(q.shape) if isinstance(q, torch.Tensor) else type(q).__name__
            raise UsageError(
                f"the Q-network returned {got} for {shape[0]} histories; expected {list(shape)} "
                f"(num_actions={self.num_actions})"
            )
        return q.detach().float().cpu()

    def _expand(self, nodes: Nodes, actions: torch.Tensor) -> Expansion:
        expansion = self.model.expand(nodes, actions)
        count = len(nodes)
        if len(expansion.children) != count:
            raise UsageError(f"the {self.model.name} model returned {len(expansion.children)} children for {count}")
        for name in ("rewards", "dones"):
            value = getattr(expansion, name)
            if value is not None and tuple(value.shape) != (count,):
                raise UsageError(
                    f"the {self.model.name} model returned {name} {tuple(value.shape)}; expected ({count},)"
                )
        return expansion

    def _value_mode(self, expansion: Expansion) -> str:
        mode = self.config.value_mode
        if mode == "return" and expansion.rewards is None:
            raise UsageError(f"value_mode='return' needs rewards, and the {self.model.name} model predicts none")
        if mode == "auto":
            mode = "q" if expansion.rewards is None else "return"
        return mode

    def _step_rewards(self, expansion: Expansion, mode: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(float64 [B] rewards, bool [B] dones) of a step, or None in ``q`` mode."""
        if mode == "q":
            return None
        if expansion.rewards is None:
            raise UsageError(f"the {self.model.name} model predicted rewards at one depth and not another")
        rewards = expansion.rewards.detach().to("cpu", torch.float64)
        if self.config.clip_rewards:
            rewards = rewards.clamp(-1.0, 1.0)
        count = len(expansion.children)
        dones = torch.zeros(count, dtype=torch.bool) if expansion.dones is None else expansion.dones.detach().cpu()
        return rewards, dones.bool()

    # The same arithmetic for the batched and the one-node-at-a-time search, so values match bit for bit.
    @staticmethod
    def _accumulate(returns, alive, step, discount: float):
        if step is None:
            return returns, alive
        rewards, dones = step
        return returns + torch.where(alive, discount * rewards, 0.0), alive & ~dones

    def _leaf_values(self, returns, alive, q: torch.Tensor, mode: str) -> torch.Tensor:
        discount = self.config.gamma**self.config.depth if mode == "return" else 1.0
        return returns + torch.where(alive, discount * q.double().amax(dim=1), 0.0)

    def q_scale(self, mode: str) -> float:
        """What Q(root, .) is divided by to share the root values' units (see ``blend``)."""
        return self.config.gamma**self.config.depth if mode == "q" else 1.0

    def _plan(self, root_q, leaf_values, mode, started, **counts) -> Plan:
        root_values = leaf_values.view(self.num_actions, -1).amax(dim=1)
        greedy = int(root_q[0].argmax())
        scores = decision_scores(root_q[0].double(), root_values, self.config.blend, self.q_scale(mode))
        action = int(choose_actions(scores[None].numpy(), np.array([greedy]), self.config.tie_tolerance)[0])
        return Plan(
            action=action,
            root_values=root_values,
            scores=scores,
            greedy_action=greedy,
            root_q=root_q[0],
            leaf_values=leaf_values,
            depth=self.config.depth,
            model=self.model.name,
            value_mode=mode,
            seconds=time.perf_counter() - started,
            **counts,
        )

    # The searches ------------------------------------------------------------------------------
    @torch.no_grad()
    def plan(self, frames, actions=None) -> Plan:
        """Search from a history and return the :class:`Plan`.

        Args:
            frames: uint8 [T, H, W] (or [T, C, H, W]) numpy or torch, oldest first; the last is the
                current observation. T >= max(model history, q_history).
            actions: int [T'] past actions, oldest first (the last produced the last frame);
                at least ``action_history - 1`` of them; ``None`` when the model needs none.
        """
        started = time.perf_counter()
        config, num_actions = self.config, self.num_actions
        nodes = self._root(frames, actions)
        root_q = self._q(nodes.frames)
        node_of_path = torch.zeros(1, dtype=torch.int64)
        returns = torch.zeros(1, dtype=torch.float64)
        alive = torch.ones(1, dtype=torch.bool)
        mode, expanded = None, 0
        all_actions = torch.arange(num_actions)
        for k in range(config.depth):
            parents = len(nodes)
            expansion = self._expand(
                nodes.take(torch.arange(parents).repeat_interleave(num_actions)), all_actions.repeat(parents)
            )
            expanded += parents * num_actions
            mode = mode or self._value_mode(expansion)
            # Child of node u by action a is u * A + a; path p then a is path p * A + a.
            node_of_path = (node_of_path[:, None] * num_actions + all_actions).reshape(-1)
            step = self._step_rewards(expansion, mode)
            if step is not None:
                step = step[0][node_of_path], step[1][node_of_path]
            returns, alive = self._accumulate(
                returns.repeat_interleave(num_actions), alive.repeat_interleave(num_actions), step, config.gamma**k
            )
            nodes = expansion.children
            if k == 0:
                first_frames = nodes.frames[:, -1].cpu()
            if config.merge_duplicates and k < config.depth - 1:
                first, inverse = _unique(self.model.keys(nodes))
                nodes, node_of_path = nodes.take(first), inverse[node_of_path]
        leaf_of_path = node_of_path
        if config.merge_duplicates:
            first, inverse = _unique(_digest_frames(nodes.frames[:, -config.q_history :]))
            nodes, leaf_of_path = nodes.take(first), inverse[node_of_path]
        leaf_q = self._q(nodes.frames)
        leaf_values = self._leaf_values(returns, alive, leaf_q[leaf_of_path], mode)
        total = sum(num_actions**k for k in range(1, config.depth + 1))
        return self._plan(
            root_q,
            leaf_values,
            mode,
            started,
            nodes_expanded=expanded,
            leaves_evaluated=len(nodes),
            merged_nodes=total - expanded,
            merged_leaves=num_actions**config.depth - len(nodes),
            model_calls=config.depth,
            q_calls=2,
            first_frames=first_frames,
        )

    @torch.no_grad()
    def reference_plan(self, frames, actions=None) -> Plan:
        """The same search one node at a time (depth-first, batch 1): slow, for tests and benchmarks."""
        started = time.perf_counter()
        config = self.config
        root = self._root(frames, actions)
        root_q = self._q(root.frames)
        leaf_values: list[torch.Tensor] = []
        mode = None
        counts = {"nodes_expanded": 0, "model_calls": 0, "q_calls": 1}

        def search(node: Nodes, returns: torch.Tensor, alive: torch.Tensor, k: int) -> None:
            nonlocal mode
            if k == config.depth:
                counts["q_calls"] += 1
                leaf_values.append(self._leaf_values(returns, alive, self._q(node.frames), mode))
                return
            for action in range(self.num_actions):
                expansion = self._expand(node, torch.tensor([action]))
                counts["nodes_expanded"] += 1
                counts["model_calls"] += 1
                mode = mode or self._value_mode(expansion)
                step = self._step_rewards(expansion, mode)
                search(expansion.children, *self._accumulate(returns, alive, step, config.gamma**k), k + 1)

        search(root, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.bool), 0)
        leaves = torch.cat(leaf_values)
        return self._plan(root_q, leaves, mode, started, leaves_evaluated=len(leaves), **counts)
