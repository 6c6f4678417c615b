"""Planning over world models: planners by name (:mod:`.registry`), the batched breadth-first tree of the
seed paper (:mod:`.tree`), MCTS (:mod:`.mcts`), the DQN alone (:mod:`.greedy`) and their shared decision
rule (:mod:`.rule`).

Names are imported lazily, so ``gantree.planning.registry`` stays cheap (no torch) for the CLI.
"""

_API = {
    "MCTSConfig": "mcts", "MCTSPlanner": "mcts",
    "Plan": "planner", "Planner": "planner", "PlannerRequest": "planner", "QValues": "planner",
    "PLANNERS": "registry", "PlannerEntry": "registry", "PlannerName": "registry", "build_planner": "registry",
    "planner_entry": "registry",
    "DynamicsTreeModel": "tree", "Expansion": "tree", "Nodes": "tree", "TreeModel": "tree", "TreePlanner": "tree",
    "TreeSearchConfig": "tree", "as_tree_model": "tree", "history_keys": "tree",
}

__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_API[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
