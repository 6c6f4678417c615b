"""Training windows over a dataset: (x_{t-i+1..t}, a_{t-j+1..t}) -> (x_{t+1}, r_t, done_t).

A window never crosses an episode boundary: ``t`` runs from ``max(i, j) - 1`` to ``T - horizon``
in each episode of ``T`` steps. With ``horizon = k > 1`` a window also carries the next ``k``
frames and the ``k - 1`` actions taken after ``a_t`` (for multi-step training).

``Windows`` is a map-style PyTorch dataset (deterministic: index -> window) and has
``sample(batch_size, rng, crop=..., movement=...)`` for random training batches, including
Mathieu et al.'s clips "with movement": with probability ``keep_probability`` the first draw is
kept, otherwise up to ``max_tries`` draws are made until the clip's summed squared frame
differences (on frames scaled to [-1, 1]) exceed ``movement_threshold``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:  # for the annotation only: episodes.Dataset.windows builds Windows
    from .episodes import Dataset


class Windows(torch.utils.data.Dataset):
    """Windows over the episodes of one split, held in memory as single uint8 frames.

    Items are dicts of tensors: ``frames`` uint8 [i, *frame], ``actions`` int64 [j] (the last is
    applied to the last frame), ``next_frame`` uint8 [*frame], ``reward`` float32 (raw),
    ``done`` bool (the step ended the game), and with ``horizon > 1`` also ``next_frames``
    [k, *frame], ``future_actions`` [k-1], ``rewards`` [k], ``dones`` [k]. With ``siblings`` (a
    counterfactual dataset only) also every action's next frame from the window's last state,
    ``sibling_frames`` uint8 [A, *frame], with ``sibling_rewards`` float32 [A] and ``sibling_dones`` bool [A];
    with ``pairs`` (a dataset from ``collect --counterfactual-pairs``) also ``pair_actions`` int64 [K, 2],
    ``pair_frames`` uint8 [K, *frame] and ``pair_dones`` bool [K] (the game ended within the two steps)
    of the window's last state.
    """

    def __init__(
        self,
        dataset: Dataset,
        split: str | None = "train",
        history: int = 4,
        action_history: int = 2,
        horizon: int = 1,
        siblings: bool = False,
        pairs: bool = False,
    ):
        if siblings and not dataset.counterfactual:
            raise ValueError(f"{dataset.root} holds no sibling frames: collect it with --counterfactual")
        if pairs and not dataset.counterfactual_pairs:
            raise ValueError(f"{dataset.root} holds no action pairs: collect it with --counterfactual-pairs K")
        if history < 1 or action_history < 0 or horizon < 1:
            raise ValueError(
                f"need history >= 1, action_history >= 0, horizon >= 1; got {history}, {action_history}, {horizon}"
            )
        self.dataset = dataset
        self.split = split
        self.history = history
        self.action_history = action_history
        self.horizon = horizon
        self.siblings = siblings
        self.pairs = pairs
        self.frame_shape = shape = dataset.frame_shape
        loaded = dataset.load_episodes(dataset.episode_indices(split))
        episodes = [episode for _, episode in loaded]
        self.frames = np.concatenate([e.frames for e in episodes]) if episodes else np.zeros((0, *shape), np.uint8)
        # Per-step arrays are aligned with the frame they follow: one pad row ends each episode (T + 1
        # frames, T steps); the pad is never a window's t.
        self.actions = _joined([e.actions for e in episodes], 0, (), np.int64)
        self.rewards = _joined([e.rewards for e in episodes], 0.0, (), np.float32)
        self.dones = _joined([_game_over(e.steps, e.terminated) for e in episodes], False, (), bool)
        if siblings:
            count = dataset.num_actions
            self.sibling_frames = _joined([e.sibling_frames for e in episodes], 0, (count, *shape), np.uint8)
            self.sibling_rewards = _joined([e.sibling_rewards for e in episodes], 0.0, (count,), np.float32)
            self.sibling_dones = _joined([e.sibling_dones for e in episodes], False, (count,), bool)
        if pairs:
            count = dataset.counterfactual_pairs
            self.pair_actions = _joined([e.pair_actions for e in episodes], 0, (count, 2), np.int64)
            self.pair_frames = _joined([e.pair_frames for e in episodes], 0, (count, *shape), np.uint8)
            self.pair_dones = _joined([e.pair_dones for e in episodes], True, (count,), bool)
        first = max(history, action_history, 1) - 1
        self.positions = _window_starts([e.steps for e in episodes], first, horizon)
        """Global frame index of ``t`` (the last history frame) of every window."""
        self.episodes = [index for index, _ in loaded]
        """Dataset indices of the episodes these windows come from."""

    def __len__(self) -> int:
        return len(self.positions)

    def gather(self, t: np.ndarray, top: np.ndarray | None = None, left: np.ndarray | None = None,
               crop: int | None = None) -> dict[str, torch.Tensor]:
        """The windows whose last history frame is global frame ``t`` (int [B], values of :attr:`positions`),
        as a batch; with ``crop``, every frame of window b cropped to crop x crop at (``top[b]``, ``left[b]``)."""
        i, j, k = self.history, self.action_history, self.horizon
        history_index = t[:, None] + np.arange(-i + 1, 1)
        future_index = t[:, None] + np.arange(1, k + 1)
        frames = self.frames[history_index]
        next_frames = self.frames[future_index]
        if crop is not None:  # every frame of a window is cropped at the same place
            frames = _crop(frames, top, left, crop)
            next_frames = _crop(next_frames, top, left, crop)
        out = {
            "frames": torch.from_numpy(np.ascontiguousarray(frames)),
            "actions": torch.from_numpy(self.actions[t[:, None] + np.arange(-j + 1, 1)].astype(np.int64)),
            "next_frame": torch.from_numpy(np.ascontiguousarray(next_frames[:, 0])),
            "reward": torch.from_numpy(self.rewards[t]),
            "done": torch.from_numpy(self.dones[t]),
        }
        if k > 1:
            out["next_frames"] = torch.from_numpy(np.ascontiguousarray(next_frames))
            out["future_actions"] = torch.from_numpy(self.actions[t[:, None] + np.arange(1, k)].astype(np.int64))
            out["rewards"] = torch.from_numpy(self.rewards[t[:, None] + np.arange(k)])
            out["dones"] = torch.from_numpy(self.dones[t[:, None] + np.arange(k)])
        if self.siblings:
            sibling_frames = self.sibling_frames[t]
            if crop is not None:
                sibling_frames = _crop(sibling_frames, top, left, crop)
            out["sibling_frames"] = torch.from_numpy(np.ascontiguousarray(sibling_frames))
            out["sibling_rewards"] = torch.from_numpy(self.sibling_rewards[t])
            out["sibling_dones"] = torch.from_numpy(self.sibling_dones[t])
        if self.pairs:
            pair_frames = self.pair_frames[t]
            if crop is not None:
                pair_frames = _crop(pair_frames, top, left, crop)
            out["pair_actions"] = torch.from_numpy(self.pair_actions[t])
            out["pair_frames"] = torch.from_numpy(np.ascontiguousarray(pair_frames))
            out["pair_dones"] = torch.from_numpy(self.pair_dones[t])
        return out

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"window {index} out of range ({len(self)} windows)")
        batch = self.gather(self.positions[[index]])
        return {key: value[0] for key, value in batch.items()}

    def batch(self, indices) -> dict[str, torch.Tensor]:
        """The windows at ``indices`` stacked into a batch (deterministic)."""
        return self.gather(self.positions[np.asarray(indices)])

    def movement(self, t: np.ndarray, top=None, left=None, crop=None) -> np.ndarray:
        """Summed squared differences of consecutive frames of each window, on [-1, 1] frames."""
        index = t[:, None] + np.arange(-self.history + 1, self.horizon + 1)
        clip = self.frames[index]
        if crop is not None:
            clip = _crop(clip, top, left, crop)
        diff = np.diff(clip.astype(np.float32), axis=1) / 127.5
        return np.square(diff).reshape(len(t), -1).sum(axis=1)

    def sample(
        self,
        batch_size: int,
        rng: np.random.Generator,
        crop: int | None = None,
        movement: bool = False,
        movement_threshold: float = 100.0,
        keep_probability: float = 0.05,
        max_tries: int = 100,
    ) -> dict[str, torch.Tensor]:
        """A random batch of windows, optionally randomly cropped and "with movement"."""
        if len(self) == 0:
            raise ValueError(f"no windows in split {self.split!r} (episodes too short or split empty)")
        height, width = self.frame_shape[-2:]
        if crop is not None and not 1 <= crop <= min(height, width):
            raise ValueError(f"crop {crop} does not fit frames of {height}x{width}")

        def draw(n):
            t = self.positions[rng.integers(0, len(self), n)]
            if crop is None:
                return t, None, None
            return t, rng.integers(0, height - crop + 1, n), rng.integers(0, width - crop + 1, n)

        t, top, left = draw(batch_size)
        if movement:
            # Mathieu et al.: keep the first draw with p = keep_probability, else redraw until moving.
            pending = np.flatnonzero(rng.random(batch_size) >= keep_probability)
            for _ in range(max_tries):
                if len(pending) == 0:
                    break
                sub = (top[pending], left[pending]) if crop is not None else (None, None)
                moving = self.movement(t[pending], *sub, crop=crop) > movement_threshold
                pending = pending[~moving]
                if len(pending) == 0:
                    break
                nt, ntop, nleft = draw(len(pending))
                t[pending] = nt
                if crop is not None:
                    top[pending], left[pending] = ntop, nleft
        return self.gather(t, top, left, crop)


def _crop(frames: np.ndarray, top: np.ndarray, left: np.ndarray, crop: int) -> np.ndarray:
    """Crop the last two axes (H, W) of each sample of ``frames`` [B, ...] at its own corner."""
    return np.stack([f[..., y : y + crop, x : x + crop] for f, y, x in zip(frames, top, left)])


def _joined(parts: list[np.ndarray], pad_value, row_shape: tuple[int, ...], dtype) -> np.ndarray:
    """Per-episode arrays of rows of ``row_shape``, each followed by one pad row of ``pad_value``, end
    to end as ``dtype`` (``[0, *row_shape]`` when there are none)."""
    if not parts:
        return np.zeros((0, *row_shape), dtype)
    pad = np.full((1, *row_shape), pad_value, dtype)
    return np.concatenate([piece for part in parts for piece in (np.asarray(part, dtype), pad)])


def _game_over(steps: int, terminated: bool) -> np.ndarray:
    """bool [steps]: the step that ended the game (the last, when the episode terminated)."""
    done = np.zeros(steps, bool)
    if terminated and steps > 0:
        done[-1] = True
    return done


def _window_starts(episode_steps: list[int], first: int, horizon: int) -> np.ndarray:
    """Global frame index of every window's ``t``: ``first .. T - horizon`` in each episode of ``T``
    steps, whose ``T + 1`` frames lie end to end."""
    starts, offset = [], 0
    for steps in episode_steps:
        if steps - horizon >= first:
            starts.append(offset + np.arange(first, steps - horizon + 1))
        offset += steps + 1
    return np.concatenate(starts) if starts else np.zeros(0, np.int64)
