"""Datasets of Atari rollouts: the on-disk format, collection, and training windows."""

from .episodes import Dataset, DatasetError, Episode, open_dataset, read_episode

__all__ = ["Dataset", "DatasetError", "Episode", "open_dataset", "read_episode", "RandomPolicy", "collect",
           "CollectOptions", "Windows"]

# Imported when asked for: collection needs the emulator and Gymnasium, windows need torch, and
# reading a dataset (`gantree info`) needs neither.
_LAZY = {"RandomPolicy": ".collect", "collect": ".collect", "CollectOptions": ".collect", "Windows": ".windows"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module = importlib.import_module(_LAZY[name], __name__)
        # Bound here, over the submodule that importing it bound: gantree.data.collect is the function.
        globals().update({lazy: getattr(module, lazy) for lazy, where in _LAZY.items() if where == _LAZY[name]})
        return globals()[name]
    raise AttributeError(name)
