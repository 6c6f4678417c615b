"""What a planner is: the :class:`Planner` protocol, its decision record :class:`Plan`, and the
:class:`PlannerRequest` a planner is built from (the registry, :mod:`gantree.planning.registry`,
maps names to builders).

A planner decides for a *batch* of roots at once, one per environment: ``plan_batch(frames [B, T, ...],
actions [B, J]) -> list[Plan]``, where a model-based planner expands the nodes of all B roots
together (the tree: one model call per depth). ``plan(frames [T, ...], actions [J])`` is one root.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import torch

from ..errors import UsageError

QValues = Callable[[torch.Tensor], torch.Tensor]
"""A Q-network: frames uint8 [B, q_history, H, W] (or [B, q_history, C, H, W]) -> float [B, A]."""


@dataclass
class Plan:
    """One decision of a planner at one root: the action to take and what led to it."""

    action: int
    """The action chosen (by the shared decision rule, :mod:`gantree.planning.rule`)."""
    root_values: torch.Tensor
    """float64 [A]: each first action's value (the tree: best leaf value below it; MCTS: mean backed-up
    value; the DQN alone: its Q)."""
    greedy_action: int
    """argmax_a Q(root, a): the DQN's own choice, which wins ties."""
    root_q: torch.Tensor
    """float32 [A]: Q(root, .)."""
    leaf_values: torch.Tensor
    """float64: the tree: [A**d], the value of every path (numbering in :mod:`gantree.planning.tree`);
    MCTS: the value of each node evaluated, in order; the DQN alone: its Q."""
    depth: int
    """d: the tree's depth (MCTS: the deepest node reached; the DQN alone: 0)."""
    model: str
    """Name of the model that expanded the tree (``oracle`` for the emulator, ``none`` without one)."""
    value_mode: str
    """``q`` or ``return``: how leaves were scored (``auto`` resolved)."""
    nodes_expanded: int
    """Tree nodes the model produced (one prediction each); A + A^2 + ... + A^d for an unmerged tree."""
    leaves_evaluated: int
    """Nodes the Q-network scored below the root (the root's greedy call not counted); A**d for an unmerged
    tree; the DQN alone: 1, the root's call, its only one."""
    merged_nodes: int = 0
    """Model predictions saved by merging identical nodes."""
    merged_leaves: int = 0
    """Q-network evaluations saved by merging leaves with identical Q-input."""
    seconds: float = 0.0
    """Wall-clock time of the search; a batch of B roots gives each its share, batch time / B."""
    model_calls: int = 0
    """Batched ``expand`` calls made (shared by the roots of a batch)."""
    first_frames: torch.Tensor | None = None
    """uint8 [A, H, W] (or [A, C, H, W]), CPU: the model's next frame x_{t+1} for each first action (the
    emulator's for the oracle); what a drawing of the decision shows. ``None`` where not computed."""
    q_calls: int = 0
    """Q-network calls made (the root's greedy call included; shared by the roots of a batch)."""
    scores: torch.Tensor | None = None
    """float64 [A]: what the choice maximised: the root values blended with Q(root, .) (``blend``);
    equal to ``root_values`` with the planner alone; ``None`` for the DQN alone; a consensus: the mean of its
    members' scores (its action is theirs where they agree, else the DQN's, not this mean's argmax)."""
    extras: dict[str, Any] = field(default_factory=dict)
    """What a planner adds (MCTS: ``visits``, int64 [A], simulations through each first action)."""

    @property
    def overrode(self) -> bool:
        """The plan takes another action than the DQN's own greedy one."""
        return self.action != self.greedy_action


@runtime_checkable
class Planner(Protocol):
    """What agents, training and evaluation need from a planner."""

    name: str
    """The planner's registry name (``none``, ``tree``, ``mcts``)."""
    model: Any
    """The :class:`~gantree.planning.tree.TreeModel` it plans over, or ``None`` (the DQN alone)."""
    frames_kept: int
    """Frames of history each root needs (``T`` in ``plan``)."""
    actions_kept: int
    """Past actions each root needs (``J`` in ``plan``)."""

    def settings(self) -> dict[str, Any]:
        """What an evaluation records of it: ``depth`` (0 without a model), ``tie_tolerance`` and ``blend``
        (``None`` without a model), then its own options (e.g. ``simulations``)."""
        ...

    def describe(self) -> str:
        """How a table names it: ``tree d=2``, ``MCTS 64 simulations, depth <= 8``."""
        ...

    def q_scale(self, mode: str) -> float:
        """What Q(root, .) is divided by in a blended score to share the root values' units, for the
        value mode ``mode`` (the tree: gamma**d in ``q`` mode; MCTS and the DQN alone: 1)."""
        ...

    def plan(self, frames, actions=None) -> Plan:
        """One root: frames uint8 [T, H, W] (or [T, C, H, W]), oldest first; past actions int [J] or None."""
        ...

    def plan_batch(self, frames, actions=None) -> list[Plan]:
        """B roots: frames uint8 [B, T, ...]; past actions int [B, J] or None -> B plans, in order."""
        ...


@dataclass(frozen=True)
class PlannerRequest:
    """What the registry builds a planner from (``gantree.agents.build_planner`` fills it in)."""

    q_values: QValues
    """The DQN: frames uint8 [B, q_history, ...] -> float [B, A]."""
    num_actions: int
    """A: the actions tried at every node."""
    q_history: int
    """Frames the Q-network stacks."""
    model: Any = None
    """A :class:`~gantree.models.dynamics.Dynamics` or TreeModel, already resolved (``None`` for the DQN alone)."""
    depth: int | None = None
    """Agent steps looked ahead (the tree's d, MCTS's maximum depth); ``None``: the default."""
    tie_tolerance: float | None = None
    """tau, in value units; ``None``: the model checkpoint's, else the default (:mod:`gantree.planning.rule`)."""
    blend: float | None = None
    """w in [0, 1]; ``None``: the model checkpoint's, else 1 (the planner alone)."""
    gamma: float = 0.99
    """Discount per agent step."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """The planner's own options by name (MCTS: ``simulations``, ``c_puct``, ...); unknown ones are refused."""


def checked_q(q, count: int, num_actions: int) -> torch.Tensor:
    """A Q-network's output for ``count`` histories as float32 [count, num_actions] on the CPU, or a one-line
    UsageError naming what it returned (a network with another number of actions, or not a tensor)."""
    shape = (count, num_actions)
    if not isinstance(q, torch.Tensor) or tuple(q.shape) != shape:
        got = tuple(q.shape) if isinstance(q, torch.Tensor) else type(q).__name__
        raise UsageError(f"the Q-network returned {got} for {count} histories; expected {list(shape)} "
                         f"(num_actions={num_actions})")
    return q.detach().float().cpu()
