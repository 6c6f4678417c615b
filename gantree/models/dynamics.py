"""The one protocol the planner needs from a world, and the null model.

Time convention (the dataset's too): ``actions[t]`` is taken on seeing ``frames[t]`` and produces
``frames[t+1]``. So ``step(frames[t-i+1..t], actions[t-j+1..t])`` predicts ``frames[t+1]``: the
last action in the batch is the one applied to the last frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from ..errors import UsageError


def check_fits_dataset(model, dataset, name: str) -> None:
    """A UsageError unless ``model`` predicts ``dataset``'s frame shape for its number of actions and, where both
    say, its game (a model is never scored or drawn on another game's frames)."""
    shape = getattr(model, "frame_shape", None)
    if shape is not None and tuple(shape) != tuple(dataset.frame_shape):
        raise UsageError(f"model {name} predicts frames {tuple(shape)}, the dataset has {tuple(dataset.frame_shape)}")
    if getattr(model, "num_actions", dataset.num_actions) != dataset.num_actions:
        raise UsageError(f"model {name} has {model.num_actions} actions, the dataset {dataset.num_actions}")
    game = getattr(model, "game", None)
    if game is not None and dataset.game is not None and game != dataset.game:
        raise UsageError(f"model {name} was trained on {game}, the dataset is {dataset.game}")


@dataclass
class Step:
    """What a dynamics model predicts for a batch of B histories."""

    next_frame: torch.Tensor
    """uint8 [B, H, W] (or [B, C, H, W]): the predicted x_{t+1}."""
    reward: torch.Tensor | None = None
    """float32 [B]: predicted r_t, when the model predicts rewards (a reward head predicts its sign)."""
    done: torch.Tensor | None = None
    """bool [B]: predicted game over after the step, when the model predicts termination."""


@runtime_checkable
class Dynamics(Protocol):
    history: int
    """i: frames of context ``step`` needs."""
    action_history: int
    """j: actions of context ``step`` needs (the last one acts on the last frame)."""

    def step(self, frames: torch.Tensor, actions: torch.Tensor) -> Step:
        """frames uint8 [B, i, H, W] (or [B, i, C, H, W]), actions int64 [B, j] -> :class:`Step`."""
        ...


def as_uint8_tensor(frames, name: str = "frames") -> torch.Tensor:
    """numpy or torch uint8 -> torch uint8 (no copy); anything else is a UsageError naming ``name``."""
    if isinstance(frames, np.ndarray):
        frames = torch.from_numpy(frames)
    if not isinstance(frames, torch.Tensor):
        raise UsageError(f"{name} must be a uint8 tensor or numpy array, got {type(frames).__name__}")
    if frames.dtype != torch.uint8:
        raise UsageError(f"{name} must be uint8 (pixel values 0..255), got {frames.dtype}")
    return frames


def to_unit(frames: torch.Tensor) -> torch.Tensor:
    """uint8 [0, 255] -> float [-1, 1] (the paper's normalisation)."""
    return frames.float().div_(127.5).sub_(1.0)


def to_uint8(frames: torch.Tensor) -> torch.Tensor:
    """float [-1, 1] -> uint8 [0, 255], rounded and clamped."""
    return frames.float().add(1.0).mul_(127.5).round_().clamp_(0, 255).to(torch.uint8)


class CopyLastDynamics:
    """The null model: the next frame is the last frame. No reward or termination."""

    history = 1
    action_history = 0
    name = "copy"

    def step(self, frames: torch.Tensor, actions: torch.Tensor) -> Step:
        frames = as_uint8_tensor(frames)
        return Step(next_frame=frames[:, -1].clone())


def copy_dynamics() -> CopyLastDynamics:
    """The null model (copy-last-frame)."""
    return CopyLastDynamics()


@torch.no_grad()
def open_loop_rollout(dynamics: Dynamics, frames, actions, steps: int, batch_size: int | None = None) -> torch.Tensor:
    """Open-loop rollouts of B histories: ``dynamics`` is fed its own predictions for ``steps`` steps
    under the given true actions (``batch_size``: that many histories at a time, to bound memory).

    ``frames``: uint8 ``[B, n, H, W]`` or ``[B, n, C, H, W]`` ending at ``x_t`` (the last ``i`` are used);
    ``actions``: ``[B, m]`` ending at ``a_{t+steps-1}``, i.e. ``a_{t-j+1..t}`` followed by the ``steps - 1``
    true actions after ``a_t`` (the last ``j + steps - 1`` are used). Returns uint8 ``[B, steps, *frame]``:
    the predictions of ``x_{t+1..t+steps}``. Bad shapes or types are a one-line UsageError (a ValueError).
    """
    if not isinstance(steps, int) or steps < 1:
        raise UsageError(f"steps must be an integer >= 1, got {steps!r}")
    if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1):
        raise UsageError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    frames = as_uint8_tensor(frames)
    if frames.ndim not in (4, 5):
        raise UsageError(f"frames must be [B, n, H, W] or [B, n, C, H, W], got shape {tuple(frames.shape)}")
    i, j = dynamics.history, dynamics.action_history
    if frames.shape[1] < i:
        raise UsageError(f"frames holds histories of {frames.shape[1]} frames, the model needs {i}")
    actions = actions if isinstance(actions, torch.Tensor) else torch.as_tensor(np.asarray(actions))
    if actions.numel() == 0:  # an empty list arrives as float64; there is no value to misread
        actions = actions.to(torch.int64)
    if actions.dtype.is_floating_point or actions.dtype.is_complex or actions.dtype == torch.bool:
        raise UsageError(f"actions must be integers, got {actions.dtype}")
    needed = j + steps - 1
    if actions.ndim != 2 or actions.shape[0] != frames.shape[0] or actions.shape[1] < needed:
        raise UsageError(f"actions must be [B={frames.shape[0]}, >= j + steps - 1 = {needed}] (the model's {j} past "
                         f"actions, then {steps - 1} future ones), got shape {tuple(actions.shape)}")
    actions = actions[:, actions.shape[1] - needed:].to(torch.int64)
    history = frames[:, frames.shape[1] - i:]
    if batch_size is not None and len(history) > batch_size:
        return torch.cat([_rollout(dynamics, history[start : start + batch_size], actions[start : start + batch_size],
                                   steps) for start in range(0, len(history), batch_size)])
    return _rollout(dynamics, history, actions, steps)


def _rollout(dynamics: Dynamics, history: torch.Tensor, actions: torch.Tensor, steps: int) -> torch.Tensor:
    """:func:`open_loop_rollout` of checked inputs: ``history`` [B, i, ...] uint8, ``actions`` [B, j + steps - 1]."""
    j = dynamics.action_history
    predictions = []
    for step in range(steps):
        next_frame = dynamics.step(history, actions[:, step:step + j]).next_frame.to(history.device)
        predictions.append(next_frame)
        history = torch.cat([history[:, 1:], next_frame[:, None]], dim=1)
    return torch.stack(predictions, dim=1)
