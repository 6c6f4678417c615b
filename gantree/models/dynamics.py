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


def as_uint8_tensor(frames) -> torch.Tensor:
    if isinstance(frames, np.ndarray):
        frames = torch.from_numpy(frames)
    if not isinstance(frames, torch.Tensor):
        raise UsageError(f"frames must be a uint8 tensor or numpy array, got {type(frames).__name__}")
    if frames.dtype != torch.uint8:
        raise UsageError(f"frames must be uint8, got {frames.dtype}")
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
