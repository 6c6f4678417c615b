"""The Q-network of Mnih et al. 2015 ("Nature DQN"), for any frame size.

Input: uint8 frame stacks ``[B, history, H, W]`` (gray) or ``[B, history, C, H, W]`` (RGB), scaled
to [0, 1] inside the net (divide by 255). Layers: conv 32 8x8 stride 4, conv 64 4x4 stride 2,
conv 64 3x3 stride 1, fully connected 512, one output per action; ReLU between. The flattened
size after the convolutions is computed from the frame size, so 84x84 (the default), 105x80 or
full 210x160 frames all work; frames smaller than 36 pixels on a side are refused (the three
convolutions would leave nothing).

Speed on CPU: the convolution weights are ``channels_last`` (oneDNN's fast layout for small
convolutions), the fc weight is stored [in, out] (:class:`Dense`), the 1/255 scaling is folded into
the first convolution, and ``forward`` runs in bf16 under autocast (AMX), see
:meth:`QNetwork.autocast`. Measured on the project's 2-core machine with ONE thread, a batch-32
Double-DQN gradient step (online forward + backward, online and target forwards on the next
states, grad-norm clip, fused Adam; ``training/dqn.py``) takes ~17 ms in bf16 and ~32 ms in fp32,
against ~29 / ~43 ms for the textbook module (``nn.Linear``, ``x / 255`` input, per-tensor Adam).
Acting (batch 1, ~0.7 ms) stays fp32: at batch 1 the bf16 casts of the weights cost more than
they save.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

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


class Dense(nn.Module):
    """``y = x @ weight + bias`` with ``weight`` stored [in, out] (initialised as ``nn.Linear``).

    ``nn.Linear`` stores [out, in]; under bf16 autocast on CPU the backward then casts a transposed
    gradient back to fp32, a strided copy that made the fc layer's step 3.4x slower (7.3 ms against
    2.1 ms for the 3136x512 layer at batch 32, measured on the 2-core machine)."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        linear = nn.Linear(in_features, out_features)
        self.weight = nn.Parameter(linear.weight.detach().t().contiguous())
        self.bias = nn.Parameter(linear.bias.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.bias, x, self.weight)


class QNetwork(nn.Module):
    """Nature DQN: uint8 stacks -> float32 Q-values [B, A] (see the module docstring).

    ``forward`` runs in fp32, or in bf16 inside ``with net.autocast():`` (any bf16 autocast region).
    The 1/255 input scaling is folded into the first convolution's weights (``conv(x / 255, W) =
    conv(x, W / 255)``), so the uint8 frames become floats in one cheap copy (0..255 are exact in
    bf16) and are never rescaled; :meth:`prepare` makes that tensor once when two nets read the
    same frames (the online and target nets on the next states).
    """

    def __init__(self, cfg: QNetConfig, channels_last: bool = True):
        super().__init__()
        self.cfg = cfg
        self.conv1 = nn.Conv2d(cfg.history * cfg.channels, 32, 8, stride=4)
        self.conv2 = nn.Conv2d(32, 64, 4, stride=2)
        self.conv3 = nn.Conv2d(64, 64, 3, stride=1)
        self.fc = Dense(cfg.flat_features, cfg.hidden)
        self.out = Dense(cfg.hidden, cfg.num_actions)
        if channels_last:
            self.to(memory_format=torch.channels_last)

    @property
    def device(self) -> torch.device:
        return self.out.weight.device

    def autocast(self, enabled: bool = True):
        """A bf16 autocast region on the net's device (AMX on CPU, tensor cores on GPU).

        Weights stay fp32; autocast caches their bf16 casts for the whole region, so run the
        forward that needs gradients FIRST in a region and no-grad forwards of the same net after
        it (a no-grad forward first would cache casts without autograd history)."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=enabled)

    def check_input(self, frames: torch.Tensor) -> None:
        expected = (self.cfg.history, *self.cfg.frame_shape)
        if frames.dtype != torch.uint8 or tuple(frames.shape[1:]) != expected:
            raise UsageError(f"the Q-network takes uint8 stacks [B, {', '.join(map(str, expected))}], "
                             f"got {frames.dtype} {tuple(frames.shape)}")

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 [B, history, (C,) H, W] -> float [B, history*C, H, W] holding 0..255 on the net's device:
        bf16 under bf16 autocast or when the weights are bf16, else fp32."""
        device = self.device
        low = (torch.is_autocast_enabled(device.type) and torch.get_autocast_dtype(device.type) == torch.bfloat16)
        dtype = torch.bfloat16 if low or self.out.weight.dtype == torch.bfloat16 else torch.float32
        x = frames.reshape(frames.shape[0], -1, *frames.shape[-2:]).to(device, non_blocking=True)
        # In the first convolution's memory format: oneDNN would otherwise reorder the input on every
        # call (the same values and gradients, bit for bit; the first layer measured 1.2x faster on the CPU, batch 42).
        layout = (torch.channels_last if self.conv1.weight.is_contiguous(memory_format=torch.channels_last)
                  else torch.contiguous_format)
        return x.to(dtype, memory_format=layout)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames uint8 [B, history, (C,) H, W] (or :meth:`prepare`'s output) -> float32 Q-values [B, A]."""
        x = frames if frames.is_floating_point() else self.prepare(frames)
        x = F.relu(F.conv2d(x, self.conv1.weight * (1.0 / 255.0), self.conv1.bias, stride=4))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        x = F.relu(self.fc(x.flatten(1)))
        return self.out(x).float()

    @torch.inference_mode()
    def q_values(self, frames) -> torch.Tensor:
        """Q-values of uint8 stacks (numpy or torch), float32 [B, A] on the CPU, in fp32, no autograd.

        This is the ``q_values`` callable the tree planner takes."""
        if not isinstance(frames, torch.Tensor):
            frames = torch.from_numpy(np.ascontiguousarray(frames))
        self.check_input(frames)
        return self(frames).cpu()
