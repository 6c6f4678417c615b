"""A consensus of trees over several learned models: the DQN is overridden only where they all agree.

Each member model gets its own depth-d tree (:class:`~gantree.planning.tree.TreePlanner`) with its own
decision rule (the blend w and trust margin tau stored with it, e.g. a ``planning.pt``, unless given
explicitly), and decides for itself. The consensus takes the members' common action where every member
chose the same one, and the DQN's own action wherever they differ. Measured on Breakout's planning
benchmark (results/breakout/planner-benchmark/README.md, "An ensemble of learned models") this trades
overrides for their precision: models that err differently rarely err alike.

The first member is the planner's ``model`` (the evaluation's ``--dynamics``); the others arrive resolved
in the ``members`` option. Every member sees the same histories, so ``frames_kept`` and ``actions_kept``
are the largest any member needs. A plan's root values and scores are the members' means (comparable
only where the members share a value mode: all Q-valued leaves, or all backing up predicted rewards); its
leaf values, value mode, ``q_scale`` and model name are the first member's.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from ..errors import UsageError
from .planner import Plan, PlannerRequest
from .tree import TreePlanner
from .tree import build as build_tree


class ConsensusPlanner:
    """Trees over two or more models, each with its own rule; their common action, else the DQN's."""

    name = "consensus"

    def __init__(self, trees: list[TreePlanner]):
        if len(trees) < 2:
            raise UsageError(f"a consensus needs two or more models, got {len(trees)}")
        depths = {tree.config.depth for tree in trees}
        if len(depths) > 1:
            raise UsageError(f"the consensus members plan to different depths {sorted(depths)}: pass --depth")
        self.trees = trees
        self.model = trees[0].model
        self.frames_kept = max(tree.frames_kept for tree in trees)
        self.actions_kept = max(tree.actions_kept for tree in trees)

    def settings(self) -> dict[str, Any]:
        first = self.trees[0].settings()
        return {**first, "members": [{"model": tree.model.name, **tree.settings()} for tree in self.trees]}

    @property
    def gamma(self) -> float:
        """The discount per agent step the trees plan at (one request builds them all)."""
        return self.trees[0].config.gamma

    def describe(self) -> str:
        return f"consensus of {len(self.trees)} trees d={self.trees[0].config.depth}"

    def q_scale(self, mode: str) -> float:
        return self.trees[0].q_scale(mode)

    def plan(self, frames, actions=None) -> Plan:
        return self.plan_batch(np.asarray(frames)[None], None if actions is None else np.asarray(actions)[None])[0]

    def plan_batch(self, frames, actions=None) -> list[Plan]:
        started = time.perf_counter()
        member_plans = [tree.plan_batch(*self._inputs(tree, frames, actions)) for tree in self.trees]
        seconds = (time.perf_counter() - started) / len(member_plans[0])
        plans = []
        for b, first in enumerate(member_plans[0]):
            choices = [plans_of[b].action for plans_of in member_plans]
            agreed = all(choice == choices[0] for choice in choices)
            plans.append(Plan(
                action=choices[0] if agreed else first.greedy_action,
                root_values=torch.stack([p[b].root_values for p in member_plans]).mean(dim=0),
                scores=torch.stack([p[b].scores for p in member_plans]).mean(dim=0),
                greedy_action=first.greedy_action, root_q=first.root_q, leaf_values=first.leaf_values,
                depth=first.depth, model=first.model, value_mode=first.value_mode, seconds=seconds,
                nodes_expanded=sum(p[b].nodes_expanded for p in member_plans),
                leaves_evaluated=sum(p[b].leaves_evaluated for p in member_plans),
                model_calls=sum(p[b].model_calls for p in member_plans),
                q_calls=sum(p[b].q_calls for p in member_plans),
                extras={"member_actions": choices}))
        return plans

    def _inputs(self, tree: TreePlanner, frames, actions):
        """The roots' histories cut to what ``tree`` keeps (the consensus keeps the most any member needs)."""
        # a history shorter than a tree keeps is passed whole: the tree's own error then names its length
        frames = frames[:, max(0, frames.shape[1] - tree.frames_kept):]
        if actions is None or tree.actions_kept == 0:
            return frames, None
        return frames, actions[:, max(0, actions.shape[1] - tree.actions_kept):]


def build(request: PlannerRequest) -> ConsensusPlanner:
    """The registry's builder: a tree over ``request.model`` and over each model of the ``members`` option
    (already resolved: Dynamics objects), each with its own stored rule unless depth, tie tolerance or blend
    are given."""
    options = dict(request.options)
    members = options.pop("members", None)
    if options:
        raise UsageError(f"the consensus planner takes no option {', '.join(sorted(options))}")
    if not members:
        raise UsageError("the consensus planner needs further models: members=[...] (--members on the command line)")
    trees = []
    for model in [request.model, *members]:
        if getattr(model, "max_roots", None) is not None:  # the live emulator: never a member of a learned row
            raise UsageError("a consensus is of learned models; the oracle cannot be a member")
        member = PlannerRequest(request.q_values, request.num_actions, request.q_history, model, request.depth,
                                request.tie_tolerance, request.blend, request.gamma)
        trees.append(build_tree(member))
    return ConsensusPlanner(trees)
