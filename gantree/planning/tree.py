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
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch

from ..errors import UsageError, check_number
from ..models.dynamics import Dynamics
from .planner import Plan, PlannerRequest, QValues, checked_q
from .rule import (
    DEFAULT_TIE_TOLERANCE,
    MAX_DEPTH,
    check_depth,
    choose_actions,
    decision_scores,
    planning_settings,
)

__all__ = [  # the decision rule and the Plan live beside; importing them from here keeps working
    "DEFAULT_TIE_TOLERANCE", "MAX_DEPTH", "DynamicsTreeModel", "Expansion", "Nodes", "Plan", "QValues",
    "SearchInputs", "TreeModel", "TreePlanner", "TreeSearchConfig", "as_tree_model", "build", "check_depth",
    "choose_actions", "decision_scores", "history_keys",
]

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

    @staticmethod
    def cat(batches: list[Nodes]) -> Nodes:
        """The nodes of several batches, in order, as one batch."""
        states = None if batches[0].states is None else [state for nodes in batches for state in nodes.states]
        return Nodes(torch.cat([n.frames for n in batches]), torch.cat([n.actions for n in batches]), states)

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
    """Discount per agent step: of the rewards in ``return`` value mode; in ``q`` mode, gamma^d puts the leaves
    in Q's units for the blend."""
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
    """Where node histories live (the model and the Q-network move their inputs to their own device; the
    registry's builders leave this on the CPU)."""

    def __post_init__(self):
        check_depth(self.depth)
        for name in ("gamma", "tie_tolerance", "blend"):
            check_number(name, getattr(self, name))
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


def _as_frames(frames) -> torch.Tensor:
    if not isinstance(frames, torch.Tensor):
        frames = torch.from_numpy(np.ascontiguousarray(np.asarray(frames)))
    if frames.dtype != torch.uint8:
        raise UsageError(f"frames must be uint8, got {frames.dtype}")
    return frames


class SearchInputs:
    """What a search over a :class:`TreeModel` with a DQN at its nodes shares, whatever its order: the
    checks of the root histories it is given, and the checked calls of the model and the Q-network.

    Args:
        model: a learned :class:`Dynamics` or any :class:`TreeModel` (e.g. the emulator oracle).
        q_values: the Q-network, frames uint8 [B, q_history, ...] -> float [B, num_actions].
        num_actions: A, the actions tried at every node.
        q_history: frames the Q-network stacks.
        device: where node histories live (the model and the Q-network move their inputs to their own device).
    """

    def __init__(self, model: TreeModel | Dynamics, q_values: QValues, num_actions: int, q_history: int,
                 device: str | torch.device = "cpu"):
        reader = getattr(model, "value_reader", None)
        self.model = as_tree_model(model)
        self.q_values = q_values
        # A model may carry a Q-network distilled to read its own predicted frames: it scores the nodes
        # the model made; the agent's Q-network scores the real root.
        self.node_q_values: QValues = reader.q_values if reader is not None else q_values
        self.value_reader = reader is not None
        self.num_actions = int(num_actions)
        self.q_history = int(q_history)
        if self.num_actions < 1:
            raise UsageError(f"num_actions must be >= 1, got {num_actions}")
        model_actions = getattr(self.model, "num_actions", None)
        if model_actions is not None and model_actions != self.num_actions:
            raise UsageError(f"the {self.model.name} model has {model_actions} actions, the planner {self.num_actions}")
        if self.model.history < 1 or self.model.action_history < 0:
            raise UsageError(f"the {self.model.name} model needs history >= 1 and action_history >= 0")
        # Nodes keep enough past for both the model and the Q-network.
        self.frames_kept = max(self.model.history, self.q_history)
        self.actions_kept = max(self.model.action_history - 1, 0)
        self.device = torch.device(device)

    def roots(self, frames, actions, batched: bool) -> Nodes:
        """The root nodes of histories: one (``batched=False``: frames [T, ...], actions [J] or None) or B
        (frames [B, T, ...], actions [B, J] or None), checked; a model with ``max_roots`` takes no more."""
        frames = _as_frames(frames)
        if not batched:
            if frames.ndim not in (3, 4):
                raise UsageError(f"frames must be a history [T, H, W] (gray) or [T, C, H, W] (RGB), got shape "
                                 f"{tuple(frames.shape)}")
            frames = frames[None]
            if actions is not None:
                actions = np.asarray(actions)
                if actions.ndim != 1:  # a batch's [B, J] given to plan() would be read as one long history
                    raise UsageError(f"a history's past actions must be [J], got shape {actions.shape}: "
                                     "plan_batch takes a batch")
                actions = actions.reshape(1, -1)
        elif frames.ndim not in (4, 5):
            raise UsageError(f"frames must be a batch of histories [B, T, H, W] (gray) or [B, T, C, H, W] (RGB), "
                             f"got shape {tuple(frames.shape)}")
        count, name = frames.shape[0], self.model.name
        limit = getattr(self.model, "max_roots", None)
        if limit is not None and count > limit:
            raise UsageError(f"the {name} model plans at most {limit} root(s) at a time, got {count}")
        if frames.shape[1] < self.frames_kept:
            raise UsageError(f"the history has {frames.shape[1]} frames; the {name} model needs {self.model.history} "
                             f"and the Q-network {self.q_history}")
        model_shape = getattr(self.model, "frame_shape", None)
        if model_shape is not None and tuple(model_shape) != tuple(frames.shape[2:]):
            raise UsageError(f"the {name} model works on frames {tuple(model_shape)}, the history has frames "
                             f"{tuple(frames.shape[2:])}")
        kept = self._past_actions(actions, count)
        frames = frames[:, frames.shape[1] - self.frames_kept:].to(self.device)
        kept = kept.to(self.device)
        return Nodes.cat([self.model.root(frames[b], kept[b]) for b in range(count)])

    def _past_actions(self, actions, count: int) -> torch.Tensor:
        """The last ``actions_kept`` past actions of each root, int64 [B, actions_kept], checked."""
        actions = torch.as_tensor(np.zeros((count, 0)) if actions is None else np.asarray(actions), dtype=torch.int64)
        if actions.ndim != 2 or actions.shape[0] != count:
            raise UsageError(f"past actions must be [B, J] for {count} roots, got shape {tuple(actions.shape)}")
        if actions.shape[1] < self.actions_kept:
            raise UsageError(f"the {self.model.name} model sees {self.model.action_history} actions, so it needs the "
                             f"last {self.actions_kept} past actions; got {actions.shape[1]}")
        kept = actions[:, actions.shape[1] - self.actions_kept:]
        if kept.numel() and not bool(((kept >= 0) & (kept < self.num_actions)).all()):
            shown = kept[0].tolist() if count == 1 else kept.tolist()
            raise UsageError(f"past actions {shown} are out of range 0..{self.num_actions - 1}")
        return kept

    def q(self, frames: torch.Tensor, predicted: bool = False) -> torch.Tensor:
        """Q-values float32 [B, A] (CPU) of nodes' frame histories uint8 [B, K, ...]; ``predicted``: nodes
        the model made (scored by its value reader where it has one), else the real root."""
        q = (self.node_q_values if predicted else self.q_values)(frames[:, -self.q_history:])
        return checked_q(q, frames.shape[0], self.num_actions)

    def expand(self, nodes: Nodes, actions: torch.Tensor) -> Expansion:
        """The model's expansion of ``nodes`` by ``actions`` (int64 [B]), checked."""
        expansion = self.model.expand(nodes, actions)
        count = len(nodes)
        if len(expansion.children) != count:
            raise UsageError(f"the {self.model.name} model returned {len(expansion.children)} children for {count}")
        for name in ("rewards", "dones"):
            value = getattr(expansion, name)
            if value is not None and tuple(value.shape) != (count,):
                raise UsageError(f"the {self.model.name} model returned {name} {tuple(value.shape)}; "
                                 f"expected ({count},)")
        return expansion

    def value_mode(self, expansion: Expansion, mode: str) -> str:
        """``mode`` (auto, q or return) resolved for a model from its first expansion."""
        if mode == "return" and expansion.rewards is None:
            raise UsageError(f"value_mode='return' needs rewards, and the {self.model.name} model predicts none")
        if mode == "auto":
            mode = "q" if expansion.rewards is None else "return"
        return mode

    def step_rewards(self, expansion: Expansion, mode: str, clip: bool) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(float64 [B] rewards, clipped to [-1, 1] with ``clip``; bool [B] dones) of a step, or None in ``q`` mode."""
        if mode == "q":
            return None
        if expansion.rewards is None:
            raise UsageError(f"the {self.model.name} model predicted rewards at one depth and not another")
        rewards = expansion.rewards.detach().to("cpu", torch.float64)
        if clip:
            rewards = rewards.clamp(-1.0, 1.0)
        count = len(expansion.children)
        dones = torch.zeros(count, dtype=torch.bool) if expansion.dones is None else expansion.dones.detach().cpu()
        return rewards, dones.bool()


class TreePlanner:
    """Depth-d breadth-first search over a model with a DQN at the leaves (see the module docstring), for a
    batch of roots at once: the nodes of one depth of all B roots go through the model in ONE call, all
    B * A**d leaves through the Q-network in one.

    Args:
        model: a learned :class:`Dynamics` or any :class:`TreeModel` (e.g. the emulator oracle).
        q_values: the Q-network, frames uint8 [B, q_history, ...] -> float [B, num_actions].
        num_actions: A, the actions tried at every node.
        config: search options.
    """

    name = "tree"

    def __init__(self, model: TreeModel | Dynamics, q_values: QValues, num_actions: int,
                 config: TreeSearchConfig | None = None):
        self.config = config = config or TreeSearchConfig()
        self.inputs = SearchInputs(model, q_values, num_actions, config.q_history, config.device)
        self.model, self.q_values, self.num_actions = self.inputs.model, q_values, self.inputs.num_actions
        self.frames_kept, self.actions_kept = self.inputs.frames_kept, self.inputs.actions_kept
        self.device = self.inputs.device
        leaves = self.num_actions**config.depth
        if leaves > config.max_leaves:
            shown = f"{leaves:,}" if leaves < 10**12 else f"{self.num_actions}^{config.depth}"
            raise UsageError(
                f"depth {config.depth} with {self.num_actions} actions makes {shown} leaves, "
                f"over max_leaves={config.max_leaves:,}: lower the depth or raise the cap"
            )

    def settings(self) -> dict[str, Any]:
        settings = {"depth": self.config.depth, "tie_tolerance": self.config.tie_tolerance, "blend": self.config.blend}
        if self.inputs.value_reader:
            settings["value_reader"] = True
        return settings

    @property
    def gamma(self) -> float:
        """The discount per agent step the tree plans at."""
        return self.config.gamma

    def describe(self) -> str:
        return f"tree d={self.config.depth}"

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

    def _plans(self, root_q, leaf_values, mode, seconds, counts: list[dict], first_frames=None) -> list[Plan]:
        """One Plan per root: root_q float32 [B, A], leaf_values float64 [B, A**d], per-root counts."""
        count = len(root_q)
        root_values = leaf_values.view(count, self.num_actions, -1).amax(dim=2)
        greedy = root_q.argmax(dim=1)
        scores = decision_scores(root_q.double(), root_values, self.config.blend, self.q_scale(mode))
        actions = choose_actions(scores.numpy(), greedy.numpy(), self.config.tie_tolerance)
        return [Plan(action=int(actions[b]), root_values=root_values[b].clone(), scores=scores[b].clone(),
                     greedy_action=int(greedy[b]), root_q=root_q[b].clone(), leaf_values=leaf_values[b].clone(),
                     depth=self.config.depth, model=self.model.name, value_mode=mode, seconds=seconds,
                     first_frames=None if first_frames is None else first_frames[b].clone(), **counts[b])
                for b in range(count)]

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
        return self._search(self.inputs.roots(frames, actions, batched=False))[0]

    @torch.no_grad()
    def plan_batch(self, frames, actions=None) -> list[Plan]:
        """Search from B histories at once (frames uint8 [B, T, ...], actions int [B, T'] or None; each as in
        :meth:`plan`): one model call per depth and one Q call for all leaves; the plans are those of
        ``plan`` one root at a time (up to the float rounding batch sizes may bring to a network)."""
        return self._search(self.inputs.roots(frames, actions, batched=True))

    def _search(self, nodes: Nodes) -> list[Plan]:
        started = time.perf_counter()
        config, num_actions, roots = self.config, self.num_actions, len(nodes)
        root_q = self.inputs.q(nodes.frames)
        node_of_path = torch.arange(roots)  # root b's path p at depth k is b * A**k + p
        owner = torch.arange(roots)  # the root of each node (after merging: of its first occurrence)
        expanded = torch.zeros(roots, dtype=torch.int64)
        returns = torch.zeros(roots, dtype=torch.float64)
        alive = torch.ones(roots, dtype=torch.bool)
        mode = None
        all_actions = torch.arange(num_actions)
        if config.merge_duplicates and roots > 1:  # identical roots (envs in one state) expand once
            first, inverse = _unique(self.model.keys(nodes))
            nodes, node_of_path, owner = nodes.take(first), inverse[node_of_path], owner[first]
        for k in range(config.depth):
            parents = len(nodes)
            expansion = self.inputs.expand(nodes.take(torch.arange(parents).repeat_interleave(num_actions)),
                                           all_actions.repeat(parents))
            expanded += torch.bincount(owner, minlength=roots) * num_actions
            owner = owner.repeat_interleave(num_actions)
            mode = mode or self.inputs.value_mode(expansion, config.value_mode)
            # Child of node u by action a is u * A + a; path p then a is path p * A + a.
            node_of_path = (node_of_path[:, None] * num_actions + all_actions).reshape(-1)
            step = self.inputs.step_rewards(expansion, mode, config.clip_rewards)
            if step is not None:
                step = step[0][node_of_path], step[1][node_of_path]
            returns, alive = self._accumulate(
                returns.repeat_interleave(num_actions), alive.repeat_interleave(num_actions), step, config.gamma**k
            )
            nodes = expansion.children
            if k == 0:
                first_frames = nodes.frames[node_of_path.to(nodes.frames.device), -1].cpu()
                first_frames = first_frames.reshape(roots, num_actions, *first_frames.shape[1:])
            if config.merge_duplicates and k < config.depth - 1:
                first, inverse = _unique(self.model.keys(nodes))
                nodes, node_of_path, owner = nodes.take(first), inverse[node_of_path], owner[first]
        leaf_of_path = node_of_path
        if config.merge_duplicates:
            first, inverse = _unique(_digest_frames(nodes.frames[:, -config.q_history:]))
            nodes, leaf_of_path, owner = nodes.take(first), inverse[node_of_path], owner[first]
        leaf_q = self.inputs.q(nodes.frames, predicted=True)
        leaf_values = self._leaf_values(returns, alive, leaf_q[leaf_of_path], mode).view(roots, -1)
        total = sum(num_actions**k for k in range(1, config.depth + 1))
        leaves = torch.bincount(owner, minlength=roots)
        counts = [dict(nodes_expanded=int(expanded[b]), leaves_evaluated=int(leaves[b]),
                       merged_nodes=total - int(expanded[b]), merged_leaves=num_actions**config.depth - int(leaves[b]),
                       model_calls=config.depth, q_calls=2) for b in range(roots)]
        return self._plans(root_q, leaf_values, mode, (time.perf_counter() - started) / roots, counts, first_frames)

    @torch.no_grad()
    def reference_plan(self, frames, actions=None) -> Plan:
        """The same search one node at a time (depth-first, batch 1): slow, for tests and benchmarks."""
        started = time.perf_counter()
        config = self.config
        root = self.inputs.roots(frames, actions, batched=False)
        root_q = self.inputs.q(root.frames)
        leaf_values: list[torch.Tensor] = []
        mode = None
        counts = {"nodes_expanded": 0, "model_calls": 0, "q_calls": 1}

        def search(node: Nodes, returns: torch.Tensor, alive: torch.Tensor, k: int) -> None:
            nonlocal mode
            if k == config.depth:
                counts["q_calls"] += 1
                leaf_values.append(self._leaf_values(returns, alive, self.inputs.q(node.frames, predicted=True), mode))
                return
            for action in range(self.num_actions):
                expansion = self.inputs.expand(node, torch.tensor([action]))
                counts["nodes_expanded"] += 1
                counts["model_calls"] += 1
                mode = mode or self.inputs.value_mode(expansion, config.value_mode)
                step = self.inputs.step_rewards(expansion, mode, config.clip_rewards)
                search(expansion.children, *self._accumulate(returns, alive, step, config.gamma**k), k + 1)

        search(root, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.bool), 0)
        leaves = torch.cat(leaf_values)
        counts["leaves_evaluated"] = len(leaves)
        return self._plans(root_q, leaves[None], mode, time.perf_counter() - started, [counts])[0]


def build(request: PlannerRequest) -> TreePlanner:
    """The registry's builder: the tree over ``request.model``; depth, tie tolerance and blend left
    ``None`` come from the model's checkpoint or the defaults (:func:`~gantree.planning.rule.planning_settings`)."""
    if request.options:
        raise UsageError(f"the tree planner takes no option {', '.join(sorted(request.options))}")
    settings = planning_settings(request.model, request.depth, request.tie_tolerance, request.blend)
    return TreePlanner(request.model, request.q_values, request.num_actions,
                       TreeSearchConfig(gamma=request.gamma, q_history=request.q_history, **settings))
