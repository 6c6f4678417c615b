"""The Q-network of Mnih et al. 2015 ("Nature DQN"), for any frame size.

Input: uint8 frame stacks ``[B, history, H, W]`` (gray) or ``[B, history, C, H, W]`` (RGB), scaled
to [0, 1] inside the net (divide by 255). Layers: conv 32 8x8 stride 4, conv 64 4x4 stride 2,
conv 64 3x3 stride 1, fully connected 512, one output per action; ReLU between. The flattened
size after the convolutions is computed from the frame size, so 84x84 (the default), 105x80 or
full 210x160 frames all work; frames smaller than 36 pixels on a side are refused (the three
convolutions would leave nothing).

Speed on CPU: the net is kept in ``channels_last`` memory format (oneDNN's fast layout for small
convolutions) and ``forward`` can run under bf16 autocast (AMX), see :meth:`QNetwork.autocast`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from ..errors import UsageError

MIN_FRAME_SIDE = 36
"""Smallest frame side the three convolutions accept (8/4 -> 4/2 -> 3/1 leaves one pixel)."""


def conv_output_side(side: int) -> int:
    """Pixels along one side after the three Nature convolutions."""
    side = (side - 8) // 4 + 1
    side = (side - 4) // 2 + 1
    return side - 3 + 1


@dataclass(frozen=True)
class QNetConfig:
    """Shape of a Nature DQN: what it sees and how many actions it scores."""

    num_actions: int
    """A: outputs, one Q-value per action."""
    frame_height: int = 84
    """Frame height in pixels."""
    frame_width: int = 84
    """Frame width in pixels."""
    history: int = 4
    """Frames stacked as the net's input (the newest last)."""
    channels: int = 1
    """Channels per frame: 1 for gray, 3 for RGB."""
    hidden: int = 512
    """Width of the fully connected layer."""

    def __post_init__(self):
        if not 1 <= self.num_actions <= 255:
            raise UsageError(f"num_actions must be in 1..255, got {self.num_actions}")
        if min(self.frame_height, self.frame_width) < MIN_FRAME_SIDE:
            raise UsageError(
                f"frames {self.frame_height}x{self.frame_width} are too small for the Nature DQN: "
                f"each side needs at least {MIN_FRAME_SIDE} pixels"
            )
        if self.history < 1 or self.channels not in (1, 3) or self.hidden < 1:
            raise UsageError(f"bad Q-network shape: history {self.history}, channels {self.channels}, "
                             f"hidden {self.hidden}")

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """Shape of one frame: ``(H, W)`` gray or ``(C, H, W)`` RGB (an env's ``frame_shape``)."""
        hw = (self.frame_height, self.frame_width)
        return hw if self.channels == 1 else (self.channels, *hw)

    @property
    def flat_features(self) -> int:
        return 64 * conv_output_side(self.frame_height) * conv_output_side(self.frame_width)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def for_env(cls, settings, history: int = 4) -> QNetConfig:
        """The config for an env's :class:`~gantree.envs.EnvSettings`."""
        return cls(num_actions=settings.num_actions, frame_height=settings.frame_height,
                   frame_width=settings.frame_width, history=history, channels=1 if settings.grayscale else 3)


class QNetwork(nn.Module):
    """Nature DQN: uint8 stacks -> float32 Q-values [B, A] (see the module docstring)."""

    def __init__(self, cfg: QNetConfig, bf16: bool = False):
        super().__init__()
        self.cfg = cfg
        self.bf16 = bf16  # forward under bf16 autocast (weights stay fp32, the output is fp32)
        self.features = nn.Sequential(
            nn.Conv2d(cfg.history * cfg.channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
        )
        self.head = nn.Sequential(nn.Linear(cfg.flat_features, cfg.hidden), nn.ReLU(),
                                  nn.Linear(cfg.hidden, cfg.num_actions))
        self.to(memory_format=torch.channels_last)

    def autocast(self):
        device = next(self.parameters()).device.type
        return torch.autocast(device, dtype=torch.bfloat16, enabled=self.bf16)

    def check_input(self, frames: torch.Tensor) -> None:
        expected = (self.cfg.history, *self.cfg.frame_shape)
        if frames.dtype != torch.uint8 or tuple(frames.shape[1:]) != expected:
            raise UsageError(f"the Q-network takes uint8 stacks [B, {', '.join(map(str, expected))}], "
                             f"got {frames.dtype} {tuple(frames.shape)}")

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames uint8 [B, history, (C,) H, W] -> float32 Q-values [B, A]."""
        x = frames.reshape(frames.shape[0], -1, *frames.shape[-2:])
        x = x.to(next(self.parameters()).device, non_blocking=True).float().div_(255.0)
        x = x.contiguous(memory_format=torch.channels_last)
        with self.autocast():
            q = self.head(self.features(x).flatten(1))
        return q.float()

    @torch.inference_mode()
    def q_values(self, frames) -> torch.Tensor:
        """Q-values of uint8 stacks (numpy or torch), float32 [B, A] on the CPU, no autograd.

        This is the ``q_values`` callable the tree planner takes."""
        if not isinstance(frames, torch.Tensor):
            frames = torch.from_numpy(frames)
        self.check_input(frames)
        return self(frames).cpu()


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
