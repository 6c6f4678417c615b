"""Datasets of Atari rollouts: the on-disk format, collection, and training windows."""

from .collect import RandomPolicy, collect
from .episodes import Dataset, DatasetError, Episode, open_dataset, read_episode

__all__ = ["Dataset", "DatasetError", "Episode", "open_dataset", "read_episode", "RandomPolicy", "collect",
           "Windows"]


def __getattr__(name):
    if name == "Windows":  # imports torch: only when asked for
        from .windows import Windows

        return Windows
    raise AttributeError(name)
