"""The on-disk dataset: ``meta.json`` plus one compressed ``.npz`` per episode, plain numpy.

    DATASET/meta.json             game, protocol, frameskip, sticky prob, frame size, channels,
                                  action meanings, policy, seed, gantree version
    DATASET/episodes/NNNNNN.npz   frames uint8 [T+1,H,W] or [T+1,C,H,W] (frames[0] after reset),
                                  actions int64 [T], rewards float32 [T] (raw), terminated, truncated
                                  and, in a counterfactual dataset (``collect --counterfactual``),
                                  sibling_frames uint8 [T,A,H,W] or [T,A,C,H,W], sibling_rewards
                                  float32 [T,A], sibling_dones bool [T,A]; with
                                  ``--counterfactual-pairs K`` also pair_actions int64 [T,K,2],
                                  pair_frames uint8 [T,K,H,W] or [T,K,C,H,W], pair_dones bool [T,K]

``actions[t]`` is taken on seeing ``frames[t]`` and produces ``frames[t+1]`` and ``rewards[t]``.
``sibling_frames[t, a]`` is the frame action ``a`` would have produced from the same emulator state
(so ``sibling_frames[t, actions[t]] == frames[t+1]``), with its reward and game over.
``pair_frames[t, k]`` is the frame two steps on from the same state along the action pair
``pair_actions[t, k] = (a1, a2)``, a1 not ``actions[t]``: the target of a depth-2 leaf off the path taken.
``pair_dones[t, k]`` says the game ended within the two steps; where a1 ended it (``sibling_dones[t, a1]``),
a2 was not played and ``pair_frames[t, k]`` is a1's frame.
Every file is written under a temporary name and renamed, so a killed writer never leaves a
half-written file behind.
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError, UsageError
from ..files import ARCHIVE_READ_ERRORS, atomic_write_bytes

META_FILE = "meta.json"
EPISODES_DIR = "episodes"
FORMAT_VERSION = 1
EPISODE_KEYS = ("frames", "actions", "rewards", "terminated", "truncated")
SIBLING_KEYS = ("sibling_frames", "sibling_rewards", "sibling_dones")
PAIR_KEYS = ("pair_actions", "pair_frames", "pair_dones")


def episode_path(root: Path, index: int) -> Path:
    return Path(root) / EPISODES_DIR / f"{index:06d}.npz"


@dataclass(frozen=True)
class Episode:
    """One episode's arrays (see the module docstring for their meaning)."""

    frames: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool
    sibling_frames: np.ndarray | None = None
    sibling_rewards: np.ndarray | None = None
    sibling_dones: np.ndarray | None = None
    pair_actions: np.ndarray | None = None
    pair_frames: np.ndarray | None = None
    pair_dones: np.ndarray | None = None

    @property
    def counterfactual(self) -> bool:
        """Whether the episode holds every action's next frame at every step (``sibling_*``)."""
        return self.sibling_frames is not None

    @property
    def steps(self) -> int:
        """Number of agent steps T (there are T+1 frames)."""
        return len(self.actions)

    @property
    def episode_return(self) -> float:
        return float(self.rewards.sum(dtype=np.float64))


def encode_episode(episode: Episode) -> bytes:
    """One episode as the bytes of a compressed ``.npz`` (validated first: ``ValueError`` naming the problem);
    the sibling arrays all or none, the pair arrays all or none and only beside the siblings."""
    frames = np.asarray(episode.frames)
    actions = np.asarray(episode.actions)
    rewards = np.asarray(episode.rewards)
    if frames.dtype != np.uint8 or frames.ndim not in (3, 4):
        raise ValueError(f"frames must be uint8 [T+1,H,W] or [T+1,C,H,W], got {frames.dtype} {frames.shape}")
    steps = len(actions)
    if actions.shape != (steps,) or rewards.shape != (steps,) or len(frames) != steps + 1:
        raise ValueError(
            f"inconsistent episode: frames {frames.shape}, actions {actions.shape}, rewards {rewards.shape}"
        )
    siblings = {}
    sibling_frames, sibling_rewards, sibling_dones = (getattr(episode, key) for key in SIBLING_KEYS)
    if any(a is not None for a in (sibling_frames, sibling_rewards, sibling_dones)):
        if any(a is None for a in (sibling_frames, sibling_rewards, sibling_dones)):
            raise ValueError("inconsistent episode: sibling_frames, sibling_rewards and sibling_dones come together")
        siblings = dict(sibling_frames=np.asarray(sibling_frames), sibling_rewards=np.asarray(sibling_rewards, np.float32),
                        sibling_dones=np.asarray(sibling_dones, bool))
        problem = _sibling_problem(frames, actions, **siblings)
        if problem:
            raise ValueError(f"inconsistent episode: {problem}")
    pair_actions, pair_frames, pair_dones = (getattr(episode, key) for key in PAIR_KEYS)
    if any(a is not None for a in (pair_actions, pair_frames, pair_dones)):
        siblings.update(pair_actions=None if pair_actions is None else np.asarray(pair_actions, np.int64),
                        pair_frames=None if pair_frames is None else np.asarray(pair_frames),
                        pair_dones=None if pair_dones is None else np.asarray(pair_dones, bool))
        problem = _pair_problem(frames, actions, siblings.get("sibling_frames"), siblings["pair_actions"],
                                siblings["pair_frames"], siblings["pair_dones"])
        if problem:
            raise ValueError(f"inconsistent episode: {problem}")
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        frames=frames,
        actions=actions.astype(np.int64),
        rewards=rewards.astype(np.float32),
        terminated=np.bool_(episode.terminated),
        truncated=np.bool_(episode.truncated),
        **siblings,
    )
    return buffer.getvalue()


def _sibling_problem(frames: np.ndarray, actions: np.ndarray, sibling_frames: np.ndarray | None,
                     sibling_rewards: np.ndarray | None, sibling_dones: np.ndarray | None) -> str | None:
    """What is wrong with an episode's sibling arrays (None when they fit its frames and actions)."""
    if sibling_frames is None or sibling_rewards is None or sibling_dones is None:
        return "sibling_frames, sibling_rewards and sibling_dones come together"
    steps = len(actions)
    if (sibling_frames.dtype != np.uint8 or sibling_frames.ndim != frames.ndim + 1 or len(sibling_frames) != steps
            or sibling_frames.shape[2:] != frames.shape[1:]):
        return (f"sibling_frames must be uint8 [T, A, *frame] for {steps} steps of frames {frames.shape[1:]}, "
                f"got {sibling_frames.dtype} {sibling_frames.shape}")
    if sibling_rewards.shape != sibling_frames.shape[:2] or sibling_dones.shape != sibling_frames.shape[:2]:
        return (f"sibling_rewards {sibling_rewards.shape} and sibling_dones {sibling_dones.shape} must be "
                f"{sibling_frames.shape[:2]} like sibling_frames")
    if steps and actions.max() >= sibling_frames.shape[1]:
        return f"action {actions.max()} has no sibling frame ({sibling_frames.shape[1]} actions)"
    return None


def _pair_problem(frames: np.ndarray, actions: np.ndarray, sibling_frames: np.ndarray | None,
                  pair_actions: np.ndarray | None, pair_frames: np.ndarray | None,
                  pair_dones: np.ndarray | None) -> str | None:
    """What is wrong with an episode's pair arrays (None when they fit its frames, actions and siblings)."""
    if pair_actions is None or pair_frames is None or pair_dones is None:
        return "pair_actions, pair_frames and pair_dones come together"
    if sibling_frames is None:
        return "pair arrays need the sibling arrays beside them"
    steps, num_actions = len(actions), sibling_frames.shape[1]
    if (not np.issubdtype(pair_actions.dtype, np.integer) or pair_actions.ndim != 3 or pair_actions.shape[0] != steps
            or pair_actions.shape[2] != 2):
        return f"pair_actions must be int64 [T, K, 2] for {steps} steps, got {pair_actions.dtype} {pair_actions.shape}"
    pairs = pair_actions.shape[1]
    if (pair_frames.dtype != np.uint8 or pair_frames.shape != (steps, pairs, *frames.shape[1:])
            or pair_dones.dtype != np.bool_ or pair_dones.shape != (steps, pairs)):
        return (f"pair_frames must be uint8 {(steps, pairs, *frames.shape[1:])} and pair_dones bool {(steps, pairs)}, "
                f"got {pair_frames.dtype} {pair_frames.shape} and {pair_dones.dtype} {pair_dones.shape}")
    if pair_actions.size and (pair_actions.min() < 0 or pair_actions.max() >= num_actions):
        return f"pair_actions must be in [0, {num_actions}), got {pair_actions.min()}..{pair_actions.max()}"
    if num_actions > 1 and (pair_actions[:, :, 0] == actions[:, None]).any():
        return "a pair's first action must not be the action taken at that step"
    return None


@contextlib.contextmanager
def _episode_file_errors(path: Path):
    """Whatever reading an episode file raises becomes a ``DatasetError`` naming the file."""
    try:
        yield
    except DatasetError:
        raise
    except FileNotFoundError as error:
        raise DatasetError(f"{path}: episode file is missing") from error
    except ARCHIVE_READ_ERRORS as error:
        raise DatasetError(f"{path}: truncated or corrupt episode file ({error})") from error


def read_episode(path: Path, frame_shape: tuple[int, ...] | None = None) -> Episode:
    """Load and validate one episode file; raises ``DatasetError`` naming the file."""
    path = Path(path)
    with _episode_file_errors(path), np.load(path, allow_pickle=False) as data:
        missing = [k for k in EPISODE_KEYS if k not in data.files]
        if missing:
            raise DatasetError(f"{path}: corrupt episode file, missing arrays {missing}")
        episode = Episode(
            frames=data["frames"],
            actions=data["actions"],
            rewards=data["rewards"],
            terminated=bool(data["terminated"]),
            truncated=bool(data["truncated"]),
            **{key: data[key] for key in (*SIBLING_KEYS, *PAIR_KEYS) if key in data.files},
        )
    _check_actions_and_rewards(path, episode.actions, episode.rewards)
    steps = len(episode.actions)
    if (
        episode.frames.dtype != np.uint8
        or len(episode.frames) != steps + 1
        or episode.actions.shape != (steps,)
        or episode.rewards.shape != (steps,)
    ):
        raise DatasetError(
            f"{path}: inconsistent episode arrays (frames {episode.frames.dtype} {episode.frames.shape}, "
            f"actions {episode.actions.shape}, rewards {episode.rewards.shape})"
        )
    if any(getattr(episode, key) is not None for key in SIBLING_KEYS):
        problem = _sibling_problem(episode.frames, episode.actions, episode.sibling_frames, episode.sibling_rewards,
                                   episode.sibling_dones)
        if problem:
            raise DatasetError(f"{path}: {problem}")
    if any(getattr(episode, key) is not None for key in PAIR_KEYS):
        problem = _pair_problem(episode.frames, episode.actions, episode.sibling_frames, episode.pair_actions,
                                episode.pair_frames, episode.pair_dones)
        if problem:
            raise DatasetError(f"{path}: {problem}")
    if frame_shape is not None and tuple(episode.frames.shape[1:]) != tuple(frame_shape):
        raise DatasetError(
            f"{path}: frames are {episode.frames.shape[1:]}, the dataset's meta says {tuple(frame_shape)}"
        )
    return episode


def read_episode_summary(path: Path) -> dict[str, Any]:
    """Steps, return, actions and flags of one episode without decompressing its frames."""
    path = Path(path)
    with _episode_file_errors(path), np.load(path, allow_pickle=False) as data:
        actions = data["actions"]
        rewards = data["rewards"]
        _check_actions_and_rewards(path, actions, rewards)
        summary = {
            "steps": int(len(actions)),
            "return": float(rewards.sum(dtype=np.float64)),
            "actions": actions,
            "terminated": bool(data["terminated"]),
            "truncated": bool(data["truncated"]),
            "counterfactual": "sibling_frames" in data.files,
            "pairs": _pair_count(path, data),
        }
        if "frames" not in data.files:  # checked without decompressing the frames
            raise KeyError("frames")
    if len(actions) and actions.min() < 0:
        raise DatasetError(f"{path}: negative actions (min {actions.min()})")
    return summary


def _pair_count(path: Path, data) -> int:
    """Action pairs per step of an open episode file (0 without pair arrays); DatasetError if malformed."""
    if "pair_dones" not in data.files:
        return 0
    shape = data["pair_dones"].shape
    if len(shape) != 2:
        raise DatasetError(f"{path}: pair_dones must be [T, K], got shape {shape}")
    return int(shape[1])


def _check_actions_and_rewards(path: Path, actions: np.ndarray, rewards: np.ndarray) -> None:
    """Actions must be integers (a float cannot index an action) and rewards real numbers, one each per step."""
    if not np.issubdtype(actions.dtype, np.integer):
        raise DatasetError(f"{path}: actions are {actions.dtype}, expected integers (int64)")
    if not (np.issubdtype(rewards.dtype, np.floating) or np.issubdtype(rewards.dtype, np.integer)):
        raise DatasetError(f"{path}: rewards are {rewards.dtype}, expected float32")
    if actions.ndim != 1 or rewards.shape != actions.shape:
        raise DatasetError(f"{path}: inconsistent episode arrays (actions {actions.shape}, rewards {rewards.shape})")


def read_meta(root: Path) -> dict[str, Any]:
    path = Path(root) / META_FILE
    if not path.exists():
        raise DatasetError(f"{root}: not a gantree dataset (no {META_FILE})")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: unreadable dataset meta ({error})") from error
    for key in ("game", "protocol", "frame_shape", "action_meanings"):
        if key not in meta:
            raise DatasetError(f"{path}: dataset meta lacks {key!r}")
    return meta


def write_meta(root: Path, meta: dict[str, Any]) -> None:
    atomic_write_bytes(Path(root) / META_FILE, (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())


def list_episode_files(root: Path) -> list[Path]:
    """Episode files in index order; temporary files of a killed writer are ignored."""
    folder = Path(root) / EPISODES_DIR
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob("[0-9]*.npz") if p.stem.isdigit())


def split_of_episodes(count: int) -> list[str]:
    """The deterministic train/val/test split by episode index.

    Episode ``i`` is ``test`` if ``i % 10 == 9``, ``val`` if ``i % 10 == 8``, else ``train``: the
    split of an episode never changes when a collection is resumed. Datasets of 3..9 episodes,
    where that rule leaves val or test empty, use their last episode as test and the one before
    as val (so these small datasets change split when they grow past 10 episodes).
    """
    splits = ["test" if i % 10 == 9 else "val" if i % 10 == 8 else "train" for i in range(count)]
    if 3 <= count < 10:
        splits[-1], splits[-2] = "test", "val"
    return splits


class Dataset:
    """A dataset folder opened for reading (see :func:`open_dataset`)."""

    def __init__(self, root: Path, skip_corrupt: bool = False):
        self.root = Path(root)
        self.meta = read_meta(self.root)
        self.frame_shape = tuple(self.meta["frame_shape"])
        self.skip_corrupt = skip_corrupt
        files = list_episode_files(self.root)
        self.files: list[Path] = []
        self.summaries: list[dict[str, Any]] = []
        kept: list[int] = []
        for position, path in enumerate(files):
            try:
                summary = read_episode_summary(path)
            except DatasetError as error:
                if not skip_corrupt:
                    raise DatasetError(f"{error} (open with skip_corrupt=True / --skip-corrupt to skip it)") from None
                warnings.warn(f"skipping {error}", stacklevel=2)
                continue
            error = None
            if len(summary["actions"]) and summary["actions"].max() >= len(self.meta["action_meanings"]):
                error = DatasetError(f"{path}: action {summary['actions'].max()} is out of range for the dataset's "
                                     f"{len(self.meta['action_meanings'])} actions")
            elif summary["counterfactual"] != self.counterfactual:
                error = DatasetError(f"{path}: {'has' if summary['counterfactual'] else 'lacks'} sibling frames but the "
                                     f"dataset's meta says counterfactual={self.counterfactual}")
            elif summary["pairs"] != self.counterfactual_pairs:
                error = DatasetError(f"{path}: holds {summary['pairs']} action pairs per step but the dataset's meta "
                                     f"says counterfactual_pairs={self.counterfactual_pairs}")
            if error is not None:
                if not skip_corrupt:
                    raise error
                warnings.warn(f"skipping {error}", stacklevel=2)
                continue
            self.files.append(path)
            self.summaries.append(summary)
            kept.append(position)
        # By each episode's index (its file name): from 10 files on, a skipped corrupt episode or a file removed
        # by hand moves no other episode's split (a test episode never becomes a training one). Fewer files
        # follow split_of_episodes' small-dataset rule over the files there (its last two as test and val).
        if len(files) >= 10:
            every_split = split_of_episodes(int(files[-1].stem) + 1)
            self.splits = [every_split[int(files[position].stem)] for position in kept]
        else:
            every_split = split_of_episodes(len(files))
            self.splits = [every_split[position] for position in kept]
        self._cache: dict[int, Episode] = {}

    # --- what is in it ----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.files)

    @property
    def steps(self) -> int:
        """Agent steps in all episodes."""
        return sum(s["steps"] for s in self.summaries)

    @property
    def game(self) -> str:
        return self.meta["game"]

    @property
    def num_actions(self) -> int:
        return len(self.meta["action_meanings"])

    @property
    def counterfactual(self) -> bool:
        """Whether every episode holds each action's next frame at every step (``collect --counterfactual``)."""
        return bool(self.meta.get("counterfactual", False))

    @property
    def counterfactual_pairs(self) -> int:
        """Two-step action pairs off the taken path per agent step (``collect --counterfactual-pairs``; 0: none)."""
        return int(self.meta.get("counterfactual_pairs", 0))

    @property
    def sibling_steps(self) -> int:
        """Extra emulator agent steps the sibling frames cost: one per action per agent step, and two per
        action pair (0 without them; a pair cut short by a game over is counted as two)."""
        if not self.counterfactual:
            return 0
        return self.steps * (self.num_actions + 2 * self.counterfactual_pairs)

    @property
    def episode_lengths(self) -> list[int]:
        return [s["steps"] for s in self.summaries]

    def episode_indices(self, split: str | None = None) -> list[int]:
        """Indices (positions in this dataset) of the episodes of ``split`` (all when ``None``)."""
        if split is None:
            return list(range(len(self)))
        if split not in ("train", "val", "test"):
            raise UsageError(f"unknown split {split!r}; use train, val or test")
        return [i for i, s in enumerate(self.splits) if s == split]

    def episode(self, index: int, cache: bool = False) -> Episode:
        """Load episode ``index`` (position in this dataset), validated against the meta."""
        if index in self._cache:
            return self._cache[index]
        episode = read_episode(self.files[index], self.frame_shape)
        if episode.steps != self.summaries[index]["steps"]:
            raise DatasetError(f"{self.files[index]}: changed on disk while open")
        if cache:
            self._cache[index] = episode
        return episode

    def load_episodes(self, indices) -> list[tuple[int, Episode]]:
        """Load several episodes; with ``skip_corrupt`` a file that fails to load is skipped with a warning."""
        loaded = []
        for index in indices:
            try:
                loaded.append((index, self.episode(index)))
            except DatasetError as error:
                if not self.skip_corrupt:
                    raise
                warnings.warn(f"skipping {error}", stacklevel=2)
        return loaded

    def __iter__(self):
        for _, episode in self.load_episodes(range(len(self))):
            yield episode

    def summary(self) -> dict[str, Any]:
        """Counts for ``gantree info``: episodes, steps, bytes, action histogram, mean return."""
        histogram = np.zeros(self.num_actions, np.int64)
        for s in self.summaries:
            histogram += np.bincount(s["actions"], minlength=self.num_actions)[: self.num_actions]
        returns = [s["return"] for s in self.summaries]
        split_steps = {name: sum(self.summaries[i]["steps"] for i in self.episode_indices(name))
                       for name in ("train", "val", "test")}
        return {
            "path": str(self.root),
            "game": self.game,
            "protocol": self.meta["protocol"],
            "frame_shape": list(self.frame_shape),
            "episodes": len(self),
            "steps": self.steps,
            "frames": self.steps + len(self),
            "bytes": sum(p.stat().st_size for p in self.files),
            "mean_return": float(np.mean(returns)) if returns else None,  # JSON has no NaN
            "terminated_episodes": sum(s["terminated"] for s in self.summaries),
            "truncated_episodes": sum(s["truncated"] for s in self.summaries),
            "action_histogram": {m: int(c) for m, c in zip(self.meta["action_meanings"], histogram)},
            "split_episodes": {n: len(self.episode_indices(n)) for n in ("train", "val", "test")},
            "split_steps": split_steps,
            "policy": self.meta.get("policy"),
            "seed": self.meta.get("seed"),
            "counterfactual": self.counterfactual,
            "sibling_steps": self.sibling_steps,
            "counterfactual_pairs": self.counterfactual_pairs,
        }

    def windows(self, split: str | None = "train", **options):
        """Training windows over the episodes of ``split``; see :class:`gantree.data.Windows`."""
        from .windows import Windows  # here: windows need torch, and reading a dataset does not

        return Windows(self, split=split, **options)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, game={self.game}, episodes={len(self)}, steps={self.steps})"


def open_dataset(path: str | Path, skip_corrupt: bool = False) -> Dataset:
    """Open a dataset folder written by ``gantree collect``.

    Raises ``DatasetError`` naming the file for a missing meta or a truncated/corrupt episode,
    unless ``skip_corrupt`` is set, in which case bad episodes are skipped with a warning.
    """
    path = Path(path).expanduser()  # "~/gantree-runs/..." as a shell would read it
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset folder")
    return Dataset(path, skip_corrupt=skip_corrupt)
