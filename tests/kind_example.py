"""A model kind as a new one would be written (tests/test_kinds.py registers it with one line): a single
convolution predicting the change from the last frame, its config, ``build`` and ``config_for``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class OneConvConfig:
    frame_height: int = 84
    frame_width: int = 84
    channels: int = 1
    history: int = 4
    action_history: int = 1
    num_actions: int = 6
    kernel_size: int = 3

    def to_dict(self) -> dict:
        return asdict(self)


class OneConv(nn.Module):
    def __init__(self, cfg: OneConvConfig):
        super().__init__()
        self.cfg = cfg
        inputs = cfg.history * cfg.channels + cfg.action_history * cfg.num_actions
        self.conv = nn.Conv2d(inputs, cfg.channels, cfg.kernel_size, padding=cfg.kernel_size // 2)

    def sizes_for(self, height: int, width: int) -> list[tuple[int, int]]:
        return [(height, width)]

    def forward(self, frames: torch.Tensor, actions: torch.Tensor) -> list[torch.Tensor]:
        cfg = self.cfg
        planes = nn.functional.one_hot(actions[:, -cfg.action_history:], cfg.num_actions).flatten(1).to(frames.dtype)
        planes = planes[:, :, None, None].expand(-1, -1, *frames.shape[-2:])
        return [frames[:, -cfg.channels:] + self.conv(torch.cat([frames, planes], dim=1))]


def config_for(preset: str, **shape: int) -> OneConvConfig:
    return OneConvConfig(kernel_size=5 if preset == "paper" else 3, **shape)


def build(cfg: OneConvConfig) -> OneConv:
    return OneConv(cfg)
