"""The DQN alone as a planner (registry name ``none``): ``argmax_a Q(s, a)``, no model, no search."""

from __future__ import annotations

import time
from typing import Any

import torch

from ..errors import UsageError
from .planner import Plan, PlannerRequest, QValues, checked_q
from .tree import _as_frames


class GreedyPlanner:
    """The DQN's greedy action, as a :class:`~gantree.planning.planner.Plan` whose root values are its Q."""

    name = "none"
    model = None
    actions_kept = 0

    def __init__(self, q_values: QValues, num_actions: int, q_history: int):
        self.q_values = q_values
        self.num_actions = int(num_actions)
        self.frames_kept = int(q_history)

    def settings(self) -> dict[str, Any]:
        return {"depth": 0, "tie_tolerance": None, "blend": None}

    def describe(self) -> str:
        return "DQN"

    def q_scale(self, mode: str) -> float:
        """1: its root values are Q itself."""
        return 1.0

    def plan(self, frames, actions=None) -> Plan:
        """The greedy action from a history frames uint8 [T, ...] (T >= q_history); ``actions`` are ignored."""
        return self.plan_batch(_as_frames(frames)[None])[0]

    @torch.no_grad()
    def plan_batch(self, frames, actions=None) -> list[Plan]:
        """The greedy actions of B histories frames uint8 [B, T, ...], in one Q-network call."""
        started = time.perf_counter()
        frames = _as_frames(frames)
        if frames.ndim < 4 or frames.shape[1] < self.frames_kept:
            raise UsageError(f"the DQN needs histories [B, T >= {self.frames_kept}, ...], got shape {tuple(frames.shape)}")
        q = checked_q(self.q_values(frames[:, frames.shape[1] - self.frames_kept:]), frames.shape[0], self.num_actions)
        seconds = (time.perf_counter() - started) / len(frames)
        plans = []
        for row in q:
            action, values = int(row.argmax()), row.double()
            plans.append(Plan(action=action, root_values=values, greedy_action=action, root_q=row, leaf_values=values,
                              depth=0, model="none", value_mode="q", nodes_expanded=0, leaves_evaluated=1,
                              seconds=seconds, q_calls=1))
        return plans


def build(request: PlannerRequest) -> GreedyPlanner:
    """The registry's builder: the DQN alone; a model or planning options are refused."""
    if request.model is not None:
        raise UsageError(f"dynamics {getattr(request.model, 'name', request.model)!r} given without a planner: "
                         "pass planner='tree' or 'mcts'")
    given = sorted(request.options) + [name for name in ("depth", "tie_tolerance", "blend")
                                       if getattr(request, name) is not None]
    if given:  # a setting that would be ignored is refused: the user meant a planner
        raise UsageError(f"the DQN alone (planner none) takes no option {', '.join(given)}: choose a planner "
                         "(tree or mcts) for it")
    return GreedyPlanner(request.q_values, request.num_actions, request.q_history)
