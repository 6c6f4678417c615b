"""gantree: model-based RL on Atari with an action-conditional multi-scale GAN and tree search.

The public API is imported lazily, so ``import gantree`` stays cheap (no torch, no emulator).
"""

__version__ = "0.1.0"


def _workers_die_with_their_parent() -> None:
    # A spawn worker imports gantree to unpickle its task, whichever pool started it (collect,
    # evaluate --workers, a user's own): from then on it ends when its parent ends, even by SIGKILL.
    from .processes import die_with_parent, is_spawned_worker

    if is_spawned_worker():
        die_with_parent()


_workers_die_with_their_parent()

_API = {
    "make_env": ("gantree.envs", "make_env"),
    "PROTOCOLS": ("gantree.envs", "PROTOCOLS"),
    "all_games": ("gantree.games", "all_games"),
    "open_dataset": ("gantree.data.episodes", "open_dataset"),
    "collect": ("gantree.data.collect", "collect"),
    "CollectOptions": ("gantree.data.collect", "CollectOptions"),
    "load_dynamics": ("gantree.models.learned", "load_dynamics"),
    "copy_dynamics": ("gantree.models.dynamics", "copy_dynamics"),
    "oracle_dynamics": ("gantree.planning.oracle", "oracle_dynamics"),
    "dream_env": ("gantree.dream.env", "dream_env"),
    "DreamStart": ("gantree.dream.env", "DreamStart"),
    "load_agent": ("gantree.agents", "load_agent"),
    "evaluate_agent": ("gantree.playing", "evaluate_agent"),
    "TreePlanner": ("gantree.planning.tree", "TreePlanner"),
    "TreeSearchConfig": ("gantree.planning.tree", "TreeSearchConfig"),
    "GantreeError": ("gantree.errors", "GantreeError"),
    "UsageError": ("gantree.errors", "UsageError"),
    "DatasetError": ("gantree.errors", "DatasetError"),
}

__all__ = ["__version__", *_API]


def __getattr__(name):
    if name in _API:
        import importlib

        module, attribute = _API[name]
        return getattr(importlib.import_module(module), attribute)
    raise AttributeError(f"module 'gantree' has no attribute {name!r}")
