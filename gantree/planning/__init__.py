"""Planning over world models: planners by name (:mod:`.registry`), the batched breadth-first tree of the
seed paper (:mod:`.tree`), MCTS (:mod:`.mcts`), the DQN alone (:mod:`.greedy`) and their shared decision
rule (:mod:`.rule`)."""

from .mcts import MCTSConfig, MCTSPlanner
from .planner import Plan, Planner, PlannerEntry, PlannerRequest, QValues
from .registry import PLANNERS, PlannerName, build_planner, planner_entry
from .tree import (
    DynamicsTreeModel,
    Expansion,
    Nodes,
    TreeModel,
    TreePlanner,
    TreeSearchConfig,
    as_tree_model,
    history_keys,
)

__all__ = [
    "PLANNERS",
    "DynamicsTreeModel",
    "Expansion",
    "MCTSConfig",
    "MCTSPlanner",
    "Nodes",
    "Plan",
    "Planner",
    "PlannerEntry",
    "PlannerName",
    "PlannerRequest",
    "QValues",
    "TreeModel",
    "TreePlanner",
    "TreeSearchConfig",
    "as_tree_model",
    "build_planner",
    "history_keys",
    "planner_entry",
]
