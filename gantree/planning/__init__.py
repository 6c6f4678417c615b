"""Planning over world models: the batched breadth-first tree search of the seed paper."""

from .tree import (
    DynamicsTreeModel,
    Expansion,
    Nodes,
    Plan,
    QValues,
    TreeModel,
    TreePlanner,
    TreeSearchConfig,
    as_tree_model,
    history_keys,
)

__all__ = [
    "DynamicsTreeModel",
    "Expansion",
    "Nodes",
    "Plan",
    "QValues",
    "TreeModel",
    "TreePlanner",
    "TreeSearchConfig",
    "as_tree_model",
    "history_keys",
]
