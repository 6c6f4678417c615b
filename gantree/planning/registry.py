"""The planners by name: what agents, the CLI, training, experiments and the report reach them through.

Adding a planner is one module with a ``build(request: PlannerRequest) -> Planner`` (the protocol in
:mod:`gantree.planning.planner`) and one line in :data:`PLANNERS`. This module imports neither torch nor
the planners (each is imported when first built), so the CLI can list them and start fast.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from ..errors import UsageError

if TYPE_CHECKING:
    from .planner import Planner, PlannerRequest


@dataclass(frozen=True)
class PlannerEntry:
    """One registered planner."""

    module: str
    """The module (dotted path) whose ``build(request) -> Planner`` makes it, refusing options it does not take."""
    description: str
    """One line for help texts and reports."""
    needs_model: bool
    """It plans over a model (``--dynamics``); the DQN alone does not."""
    model_options: tuple[str, ...] = ()
    """Its options that name further models (lists of checkpoint paths or shipped names), resolved and
    checked against the agent as ``--dynamics`` is before the planner is built."""

    def build(self, request: PlannerRequest) -> Planner:
        return importlib.import_module(self.module).build(request)


PLANNERS: dict[str, PlannerEntry] = {
    "none": PlannerEntry("gantree.planning.greedy", "the DQN alone: argmax_a Q(s, a)", needs_model=False),
    "tree": PlannerEntry("gantree.planning.tree", "breadth-first tree to depth d, best leaf's max Q (Algorithm 1)",
                         needs_model=True),
    "mcts": PlannerEntry("gantree.planning.mcts", "pUCT Monte Carlo tree search, DQN softmax prior and max-Q leaves",
                         needs_model=True),
    "consensus": PlannerEntry("gantree.planning.consensus", "trees over several models, each with its own rule; "
                              "their common action, else the DQN's", needs_model=True, model_options=("members",)),
}
"""Name -> :class:`PlannerEntry` (builder module, description, whether it plans over a model)."""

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
