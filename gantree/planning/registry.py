"""The planners by name: what agents, the CLI, training, experiments and the report reach them through.

Adding a planner is one module with a ``build(request: PlannerRequest) -> Planner`` (the protocol in
:mod:`gantree.planning.planner`) and one line in :data:`PLANNERS`.
"""

from __future__ import annotations

from typing import Literal

from ..errors import UsageError
from . import greedy, mcts, tree
from .planner import Planner, PlannerEntry, PlannerRequest

PLANNERS: dict[str, PlannerEntry] = {
    "none": PlannerEntry(greedy.build, "the DQN alone: argmax_a Q(s, a)", needs_model=False),
    "tree": PlannerEntry(tree.build, "breadth-first tree to depth d, best leaf's max Q (Algorithm 1)", needs_model=True),
    "mcts": PlannerEntry(mcts.build, "pUCT Monte Carlo tree search, DQN softmax prior and max-Q leaves", needs_model=True),
}
"""Name -> :class:`PlannerEntry` (builder, description, whether it plans over a model)."""

PlannerName = Literal[tuple(PLANNERS)]  # type: ignore[valid-type]
"""The names of :data:`PLANNERS`, as the type of every ``--planner`` option."""


def planner_entry(name: str | None) -> PlannerEntry:
    """The entry of planner ``name`` (``None`` is ``none``, the DQN alone), or a one-line UsageError."""
    entry = PLANNERS.get("none" if name is None else name)
    if entry is None:
        choices = ", ".join(repr(n) for n in PLANNERS)
        raise UsageError(f"unknown planner {name!r}; choose one of None, {choices}")
    return entry


def build_planner(name: str | None, request: PlannerRequest) -> Planner:
    """Planner ``name`` built from ``request``."""
    return planner_entry(name).build(request)
