"""The action-conditional multi-scale generator (eq. 1) and discriminator (eq. 2) of the paper.

Scales k = 1..N go from coarse to fine; scale k works at the frame size divided by
``scales[k-1]`` (rounded), so any frame size works whose coarsest scale is at least 4 pixels a
side (84x84 with scales (4, 2, 1) gives 21, 42, 84; 32x32 crops with (8, 4, 2, 1) give 4..32).
Inputs at every scale: the last ``history`` frames X_k (downscaled by area averaging), the
upscaled guess u_k(Y_{k-1}) from the scale below (not at k = 1), and the one-hot planes of the
last ``action_history`` actions tiled to the scale's size (none for the non-action-conditional
Mathieu net). Frames are in [-1, 1] (the paper's normalisation).

Eq. (1):  Y_k = u_k(Y_{k-1}) + G'_k(X_k, u_k(Y_{k-1}), a).

With ``predict_change`` (the default of the ``cpu`` preset) eq. (1) is applied to the change
from the last input frame, R = Y - x_t: R_k = u_k(R_{k-1}) + G'_k(X_k, u_k(Y_{k-1}), a) and
Y_k = x_{t,k} + R_k. The last layer of each G'_k starts at zero, so an untrained generator is
exactly copy-last-frame and training only has to learn what moves. Without it (the ``paper``
preset) Y_1 = G'_1(...) and each output passes through tanh, as in Mathieu et al.

Each convolution followed by a ReLU runs as one call (:mod:`gantree.models.fused_conv`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from .fused_conv import ConvSequential, input_dtype


@dataclass
class GeneratorConfig:
    """Shape and size of the multi-scale generator."""

    frame_height: int = 84
    frame_width: int = 84
    channels: int = 1
    """Channels per frame: 1 gray, 3 RGB."""
    history: int = 4
    """i: input frames x_{t-i+1..t}."""
    action_history: int = 2
    """j: input actions a_{t-j+1..t} (0 = the non-action-conditional Mathieu net)."""
    num_actions: int = 6
    scales: tuple[int, ...] = (4, 2, 1)
    """Downscale factor of each scale, coarse to fine; the last must be 1."""
    feature_maps: tuple[tuple[int, ...], ...] = ((32, 64, 32), (32, 64, 32), (32, 64, 32))
    """Hidden channels of the convolutions of G'_k, per scale."""
    kernel_sizes: tuple[tuple[int, ...], ...] = ((3, 3, 3, 3), (5, 3, 3, 5), (5, 3, 3, 5))
    """Kernel of each convolution of G'_k (one more than its hidden layers), per scale."""
    predict_change: bool = True
    """Apply eq. (1) to the change from the last frame (see the module docstring)."""

    def __post_init__(self):
        self.scales = tuple(self.scales)
        self.feature_maps = tuple(tuple(f) for f in self.feature_maps)
        self.kernel_sizes = tuple(tuple(k) for k in self.kernel_sizes)
        validate_scales(self.scales, self.feature_maps, self.kernel_sizes, self.frame_height, self.frame_width)
        if self.history < 1 or self.action_history < 0 or self.num_actions < 1:
            raise ValueError(f"need history >= 1, action_history >= 0, num_actions >= 1: {self}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class DiscriminatorConfig:
    """Shape and size of the multi-scale discriminator (its frame/action fields follow G's)."""

    feature_maps: tuple[tuple[int, ...], ...] = ((32,), (32, 64), (32, 64, 64))
    """Channels of the convolutions of D_k, per scale (each followed by ReLU; a 2x2 max-pool before
    every convolution but the first)."""
    kernel_sizes: tuple[tuple[int, ...], ...] = ((3,), (3, 3), (5, 5, 5))
    fully_connected: tuple[tuple[int, ...], ...] = ((128,), (128,), (128,))
    """Hidden sizes of the fully connected layers of D_k before its single logit, per scale."""
    pooled_size: int = 4
    """Conv features are adaptively max-pooled to this square before the FC layers, so D works
    at any frame or crop size."""

    def __post_init__(self):
        self.feature_maps = tuple(tuple(f) for f in self.feature_maps)
        self.kernel_sizes = tuple(tuple(k) for k in self.kernel_sizes)
        self.fully_connected = tuple(tuple(f) for f in self.fully_connected)
        if not len(self.feature_maps) == len(self.kernel_sizes) == len(self.fully_connected):
            raise ValueError("discriminator feature_maps, kernel_sizes and fully_connected need one entry per scale")
        for maps, kernels in zip(self.feature_maps, self.kernel_sizes):
            if len(maps) != len(kernels) or not maps:
                raise ValueError(f"discriminator scale needs one kernel per conv: {maps} vs {kernels}")

    def to_dict(self) -> dict:
        return asdict(self)


def validate_scales(scales, feature_maps, kernel_sizes, height, width) -> None:
    if not scales or scales[-1] != 1 or list(scales) != sorted(scales, reverse=True):
        raise ValueError(f"scales must decrease to 1 (coarse to fine), got {scales}")
    if len(feature_maps) != len(scales) or len(kernel_sizes) != len(scales):
        raise ValueError(f"need feature maps and kernels for each of {len(scales)} scales")
    for maps, kernels in zip(feature_maps, kernel_sizes):
        if len(kernels) != len(maps) + 1:
            raise ValueError(f"each scale needs len(kernels) == len(feature maps) + 1: {maps} vs {kernels}")
        if any(k % 2 == 0 for k in kernels):
            raise ValueError(f"kernel sizes must be odd (same padding): {kernels}")
    if min(height, width) / scales[0] < 4:
        raise ValueError(f"frames of {height}x{width} are too small for scale 1/{scales[0]} (needs >= 4 pixels)")


def scale_size(height: int, width: int, factor: int) -> tuple[int, int]:
    return max(1, round(height / factor)), max(1, round(width / factor))


def downscale(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, C, H, W] -> [B, C, *size] by area averaging (X_k of the paper)."""
    if frames.shape[-2:] == size:
        return frames
    height, width = frames.shape[-2:]
    if height % size[0] == 0 and width % size[1] == 0 and height // size[0] == width // size[1]:
        return F.avg_pool2d(frames, height // size[0])  # the same values, ~1.4x faster on the CPU
    return F.interpolate(frames, size=size, mode="area")


def upscale(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """u_k of eq. (1): bilinear upscaling to the next scale's size."""
    if frames.shape[-2:] == size:
        return frames
    return F.interpolate(frames, size=size, mode="bilinear", align_corners=False)


def action_planes(actions: torch.Tensor, num_actions: int, size: tuple[int, int],
                  dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """int64 [B, j] -> one-hot planes [B, j * A, *size], each constant over the image (an expanded
    view: made in the dtype the convolution computes in, so no full-size copy is cast)."""
    one_hot = F.one_hot(actions, num_actions).flatten(1).to(dtype)
    return one_hot[:, :, None, None].expand(-1, -1, *size)


def frame_pyramid(frames: torch.Tensor, sizes: list[tuple[int, int]]) -> list[torch.Tensor]:
    """X_k of every scale: ``frames`` downscaled to each size, in the dtype the convolutions compute
    in (the same values G and D compute from ``frames`` themselves). A training iteration feeds the
    same history to G and twice to D: made once, they are passed as ``pyramid``."""
    return [downscale(frames, size).to(input_dtype(frames)) for size in sizes]


def conv_stack(in_channels: int, hidden: tuple[int, ...], kernels: tuple[int, ...], out_channels: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    channels = [in_channels, *hidden, out_channels]
    for index, kernel in enumerate(kernels):
        layers.append(nn.Conv2d(channels[index], channels[index + 1], kernel, padding=kernel // 2))
        if index < len(kernels) - 1:
            layers.append(nn.ReLU(inplace=True))
    return ConvSequential(*layers)


class MultiScaleGenerator(nn.Module):
    """G of the paper: ``forward`` returns the prediction at every scale, coarse to fine."""

    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.cfg = cfg
        c, action_channels = cfg.channels, cfg.action_history * cfg.num_actions
        self.sizes = [scale_size(cfg.frame_height, cfg.frame_width, f) for f in cfg.scales]
        self.nets = nn.ModuleList()
        for k, (maps, kernels) in enumerate(zip(cfg.feature_maps, cfg.kernel_sizes)):
            guess_channels = c if k > 0 else 0
            net = conv_stack(cfg.history * c + guess_channels + action_channels, maps, kernels, c)
            if cfg.predict_change:  # start as copy-last: the change is zero
                nn.init.zeros_(net[-1].weight)
                nn.init.zeros_(net[-1].bias)
            self.nets.append(net)

    def sizes_for(self, height: int, width: int) -> list[tuple[int, int]]:
        return [scale_size(height, width, f) for f in self.cfg.scales]

    def forward(self, frames: torch.Tensor, actions: torch.Tensor | None,
                pyramid: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """frames float [B, i*C, H, W] in [-1, 1], actions int64 [B, j] -> [Y_1, ..., Y_N];
        ``pyramid``: :func:`frame_pyramid` of ``frames``, if already made."""
        cfg = self.cfg
        sizes = self.sizes_for(*frames.shape[-2:])  # fully convolutional: crops or full frames
        last = frames[:, -cfg.channels:]
        dtype = input_dtype(frames)
        predictions: list[torch.Tensor] = []
        change = guess = None
        for k, (net, size) in enumerate(zip(self.nets, sizes)):
            inputs = [downscale(frames, size) if pyramid is None else pyramid[k]]
            if k > 0:
                guess = upscale(predictions[-1], size)
                inputs.append(guess)
            if cfg.action_history:
                inputs.append(action_planes(actions[:, -cfg.action_history:], cfg.num_actions, size, dtype))
            delta = net(inputs)
            if cfg.predict_change:
                change = delta if k == 0 else upscale(change, size) + delta
                predictions.append(downscale(last, size) + change)
            else:
                predictions.append(torch.tanh(delta if k == 0 else guess + delta))
        return predictions


class MultiScaleDiscriminator(nn.Module):
    """D of the paper: one logit per scale that Y_k is the real next frame given X_k and a."""

    def __init__(self, cfg: DiscriminatorConfig, gen: GeneratorConfig):
        super().__init__()
        if len(cfg.feature_maps) != len(gen.scales):
            raise ValueError(f"discriminator has {len(cfg.feature_maps)} scales, generator {len(gen.scales)}")
        self.cfg, self.gen = cfg, gen
        in_channels = gen.history * gen.channels + gen.channels + gen.action_history * gen.num_actions
        self.convs = nn.ModuleList()
        self.heads = nn.ModuleList()
        for maps, kernels, hidden in zip(cfg.feature_maps, cfg.kernel_sizes, cfg.fully_connected):
            layers: list[nn.Module] = []
            channels = in_channels
            for index, (out, kernel) in enumerate(zip(maps, kernels)):
                if index > 0:
                    layers.append(nn.MaxPool2d(2, ceil_mode=True))
                layers += [nn.Conv2d(channels, out, kernel, padding=kernel // 2), nn.ReLU(inplace=True)]
                channels = out
            layers.append(nn.AdaptiveMaxPool2d(cfg.pooled_size))
            self.convs.append(ConvSequential(*layers))
            fc: list[nn.Module] = [nn.Flatten()]
            width = channels * cfg.pooled_size**2
            for size in hidden:
                fc += [nn.Linear(width, size), nn.ReLU(inplace=True)]
                width = size
            fc.append(nn.Linear(width, 1))
            self.heads.append(nn.Sequential(*fc))

    def forward(self, frames: torch.Tensor, actions: torch.Tensor | None, next_frames: list[torch.Tensor],
                pyramid: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """frames [B, i*C, H, W], actions [B, j], next_frames [Y_1..Y_N] -> logits [B] per scale;
        ``pyramid``: :func:`frame_pyramid` of ``frames``, if already made."""
        gen = self.gen
        dtype = input_dtype(frames)
        logits = []
        for k, (conv, head, target) in enumerate(zip(self.convs, self.heads, next_frames)):
            size = tuple(target.shape[-2:])
            inputs = [downscale(frames, size) if pyramid is None else pyramid[k], target]
            if gen.action_history:
                inputs.append(action_planes(actions[:, -gen.action_history:], gen.num_actions, size, dtype))
            logits.append(head(conv(inputs)).squeeze(1))
        return logits


def targets_at_scales(next_frame: torch.Tensor, sizes: list[tuple[int, int]]) -> list[torch.Tensor]:
    """The true next frame Y at every scale's size (Y_k of eq. 2)."""
    return [downscale(next_frame, size) for size in sizes]


# --- the registry's interface (gantree.models.kinds: gan, mathieu, l2) --------------------------------

GENERATOR_PRESETS: dict[str, GeneratorConfig] = {
    # Measured on the 2-core AMX machine: ~0.35 s per GAN iteration at batch 32, 84x84, bf16.
    "cpu": GeneratorConfig(scales=(4, 2, 1), feature_maps=((64, 128, 64), (64, 128, 64), (32, 64, 32)),
                           kernel_sizes=((3, 3, 3, 3), (5, 3, 3, 5), (5, 3, 3, 5)), predict_change=True),
    # cpu with the two finer scales narrowed (the fine scale refines the upscaled guess with one 16-map
    # 3x3 layer): what the tree search can afford per node on 2 cores (benchmarks/planner.py).
    "fast": GeneratorConfig(scales=(4, 2, 1), feature_maps=((64, 128, 64), (32, 64, 32), (16,)),
                            kernel_sizes=((3, 3, 3, 3), (5, 3, 3, 5), (3, 3)), predict_change=True),
    # Mathieu, Couprie & LeCun 2016's sizes (https://arxiv.org/abs/1511.05440).
    "paper": GeneratorConfig(
        scales=(8, 4, 2, 1),
        feature_maps=((128, 256, 128), (128, 256, 128), (128, 256, 512, 256, 128), (128, 256, 512, 256, 128)),
        kernel_sizes=((3, 3, 3, 3), (5, 3, 3, 5), (5, 3, 3, 3, 3, 5), (7, 5, 5, 5, 5, 7)), predict_change=False),
    # A few thousand parameters: for tests and for seeing the pipeline run in seconds.
    "tiny": GeneratorConfig(scales=(2, 1), feature_maps=((16, 16), (16, 16)), kernel_sizes=((3, 3, 3), (3, 3, 3)),
                            predict_change=True),
}
"""The generator's sizes per ``train-model --preset`` (their frame and action fields are replaced by the data's)."""


def config_for(preset: str, **shape: int) -> GeneratorConfig:
    """The generator config of ``preset`` for frames and histories ``shape``; ``ValueError`` if they do not fit."""
    return replace(GENERATOR_PRESETS[preset], **shape)


def build(cfg: GeneratorConfig) -> MultiScaleGenerator:
    """The untrained generator of ``cfg``."""
    return MultiScaleGenerator(cfg)
