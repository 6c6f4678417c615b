"""The deterministic action-conditional video prediction baseline of Oh et al. 2015 (feedforward encoding).

    x_{t-i+1..t} --encoder--> h_enc --fc--> (W_enc h) * (W_a a) --W_dec--> h_dec --decoder--> x_{t+1}

Encoder: strided convolutions (Oh's 64 8x8/2, 128 6x6/2, 128 6x6/2, 128 4x4/2, ReLU) on the last
``history`` frames stacked on channels, then a fully connected layer (2048, ReLU). Transformation:
the multiplicative interaction h_dec = W_dec((W_enc h_enc) * (W_a a)) + b with 2048 factors, where
``a`` is the concatenated one-hots of the last ``action_history`` actions (Oh used the current
action only: ``action_history=1``). Decoder: a fully connected layer back to the shape of the last
conv features, then transposed convolutions mirroring the encoder, ending in ``channels`` maps.

Shapes. The fully connected layers fix the frame size: the model is built for
``frame_height x frame_width`` and raises ``ValueError`` for any other (so no random crops). Each
transposed convolution gets ``output_padding = (n + 2p - k) mod s`` for the encoder layer it
mirrors (input size n), which makes it reproduce that layer's input size exactly; the decoder
therefore returns exactly H x W with no crop or pad (84x84: 84 -> 39 -> 18 -> 8 -> 3 and back;
210x160: 210x160 -> ... -> 11x7 and back, with the default paddings (0, 1, 1, 0)).

Output, in the frame convention [-1, 1]:
- ``predict_change=True`` (default, like the project's multi-scale generator): Y = x_t + D(...),
  the last transposed convolution starts at zero, so the untrained model is exactly
  copy-last-frame and training only has to learn what moves. Y is not clamped (a clamp would
  stop the gradient of every overshooting pixel); it can leave [-1, 1] by the size of a learned
  change, and consumers clamp (the Trainer's multi-step feedback, ``to_uint8``).
- ``predict_change=False``: Y = tanh(D(...)), the whole frame decoded from the code as in Oh et al.;
  the tanh (our choice) keeps Y in [-1, 1].

``OhModel`` has the interface of ``MultiScaleGenerator`` (``cfg``, ``forward`` returning a list of
per-scale predictions, here one, and ``sizes_for``), so the dynamics Trainer trains it unchanged
with L2 (and the GDL from ``--gdl-start`` on, as every kind; Oh et al. used L2 alone: ``--gdl-weight 0``),
including the multi-step (``horizon``) objective of Oh's curriculum.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import require


def conv_out(size: int, kernel: int, stride: int, padding: int) -> int:
    """Output length (pixels) of a convolution along one axis."""
    return (size + 2 * padding - kernel) // stride + 1


@dataclass
class OhConfig:
    """Shape and size of the Oh et al. 2015 feedforward model; the defaults are Oh's."""

    frame_height: int = 84
    """Frame height H (pixels); the model only accepts this size."""
    frame_width: int = 84
    """Frame width W (pixels); the model only accepts this size."""
    channels: int = 1
    """Channels per frame C: 1 gray, 3 RGB."""
    history: int = 4
    """i: input frames x_{t-i+1..t}, stacked on channels (Oh used 4)."""
    action_history: int = 1
    """j: actions a_{t-j+1..t} whose one-hots are concatenated into a (Oh used the current one, j = 1)."""
    num_actions: int = 6
    """A: size of the discrete action set."""
    conv_channels: tuple[int, ...] = (64, 128, 128, 128)
    """Output channels of each encoder convolution (the decoder mirrors them)."""
    kernel_sizes: tuple[int, ...] = (8, 6, 6, 4)
    """Square kernel (pixels) of each encoder convolution."""
    strides: tuple[int, ...] = (2, 2, 2, 2)
    """Stride (pixels) of each encoder convolution."""
    paddings: tuple[int, ...] = (0, 1, 1, 0)
    """Zero padding (pixels per side) of each encoder convolution."""
    hidden: int = 2048
    """Width of the encoder's fully connected layer h_enc and of h_dec."""
    factors: int = 2048
    """Factors of the multiplicative action transformation (rows of W_enc and W_a)."""
    predict_change: bool = True
    """Predict Y - x_t, zero-initialised so the untrained model is copy-last (see the module docstring)."""

    def __post_init__(self):
        self.conv_channels = tuple(self.conv_channels)
        self.kernel_sizes = tuple(self.kernel_sizes)
        self.strides = tuple(self.strides)
        self.paddings = tuple(self.paddings)
        checks = [
            (self.frame_height >= 1 and self.frame_width >= 1, f"frame size must be positive: {self.frame_height}x{self.frame_width}"),
            (self.channels >= 1, f"channels must be >= 1, got {self.channels}"),
            (self.history >= 1, f"history must be >= 1, got {self.history}"),
            (self.action_history >= 1, f"action_history must be >= 1 (the model is action-conditional), got {self.action_history}"),
            (self.num_actions >= 1, f"num_actions must be >= 1, got {self.num_actions}"),
            (self.hidden >= 1 and self.factors >= 1, f"hidden and factors must be >= 1, got {self.hidden}, {self.factors}"),
            (len(self.conv_channels) >= 1, "need at least one encoder convolution"),
            (len(self.conv_channels) == len(self.kernel_sizes) == len(self.strides) == len(self.paddings),
             f"conv_channels, kernel_sizes, strides and paddings need one entry per convolution: {self.conv_channels}, "
             f"{self.kernel_sizes}, {self.strides}, {self.paddings}"),
            (all(c >= 1 for c in self.conv_channels), f"conv_channels must be >= 1: {self.conv_channels}"),
            (all(k >= 1 for k in self.kernel_sizes), f"kernel_sizes must be >= 1: {self.kernel_sizes}"),
            (all(s >= 1 for s in self.strides), f"strides must be >= 1: {self.strides}"),
            # A transposed convolution needs padding < kernel to be the adjoint of its convolution.
            (all(0 <= p < k for p, k in zip(self.paddings, self.kernel_sizes)),
             f"paddings must be in 0..kernel-1: {self.paddings} for kernels {self.kernel_sizes}"),
        ]
        require(checks, ValueError)
        height, width = self.frame_height, self.frame_width
        for index, (k, s, p) in enumerate(zip(self.kernel_sizes, self.strides, self.paddings)):
            height, width = conv_out(height, k, s, p), conv_out(width, k, s, p)
            if height < 1 or width < 1:
                raise ValueError(f"frames of {self.frame_height}x{self.frame_width} are too small for the encoder: "
                                 f"convolution {index + 1} (kernel {k}, stride {s}, padding {p}) has no output")

    @classmethod
    def cpu(cls, **overrides) -> OhConfig:
        """A smaller net for a 2-core CPU: 32/64/64/64 channels, 1024 hidden units and factors."""
        return cls(**{"conv_channels": (32, 64, 64, 64), "hidden": 1024, "factors": 1024, **overrides})

    def encoder_sizes(self) -> list[tuple[int, int]]:
        """(height, width) in pixels at the input of each encoder convolution, then of the conv features."""
        sizes = [(self.frame_height, self.frame_width)]
        for k, s, p in zip(self.kernel_sizes, self.strides, self.paddings):
            h, w = sizes[-1]
            sizes.append((conv_out(h, k, s, p), conv_out(w, k, s, p)))
        return sizes

    def to_dict(self) -> dict:
        return asdict(self)


class OhModel(nn.Module):
    """Oh et al.'s encoder / action transformation / decoder with ``MultiScaleGenerator``'s interface."""

    def __init__(self, cfg: OhConfig):
        super().__init__()
        self.cfg = cfg
        sizes = cfg.encoder_sizes()
        self.feature_shape = (cfg.conv_channels[-1], *sizes[-1])
        in_channels = [cfg.history * cfg.channels, *cfg.conv_channels[:-1]]
        layers: list[nn.Module] = []
        for c_in, c_out, k, s, p in zip(in_channels, cfg.conv_channels, cfg.kernel_sizes, cfg.strides, cfg.paddings):
            layers += [nn.Conv2d(c_in, c_out, k, s, p), nn.ReLU(inplace=True)]
        self.encoder = nn.Sequential(*layers)
        flat = self.feature_shape[0] * self.feature_shape[1] * self.feature_shape[2]
        self.fc_enc = nn.Linear(flat, cfg.hidden)
        # The transformation: bias-free factor projections, as in Oh's h_dec = W_dec(W_enc h * W_a a) + b.
        self.w_enc = nn.Linear(cfg.hidden, cfg.factors, bias=False)
        self.w_a = nn.Linear(cfg.action_history * cfg.num_actions, cfg.factors, bias=False)
        self.w_dec = nn.Linear(cfg.factors, cfg.hidden)
        self.fc_dec = nn.Linear(cfg.hidden, flat)
        deconvs: list[nn.Module] = []
        for index in reversed(range(len(cfg.conv_channels))):
            k, s, p = cfg.kernel_sizes[index], cfg.strides[index], cfg.paddings[index]
            h, w = sizes[index]
            # The pixels the strided convolution dropped at the far edge: adding them back restores h x w exactly.
            extra = ((h + 2 * p - k) % s, (w + 2 * p - k) % s)
            # Mirror encoder layer ``index``; the last transposed convolution outputs the frame's channels.
            c_out = in_channels[index] if index > 0 else cfg.channels
            deconvs.append(nn.ConvTranspose2d(cfg.conv_channels[index], c_out, k, s, p, output_padding=extra))
            if index > 0:
                deconvs.append(nn.ReLU(inplace=True))
        self.decoder = nn.Sequential(*deconvs)
        self._init_weights()

    def _init_weights(self) -> None:
        # He init keeps activations O(1) through the ReLU stack (measured: RMS 0.3-0.9 at every layer at init);
        # PyTorch's default (weight variance 1/(3 fan_in)) shrinks them at each layer, and the product of two
        # shrunken factor codes would start the decoder near zero.
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
            elif isinstance(module, nn.ConvTranspose2d):
                # Each output pixel of a stride-s transposed convolution sums in * k^2 / s^2 inputs on average.
                fan_in = module.in_channels * module.kernel_size[0] * module.kernel_size[1]
                fan_in /= module.stride[0] * module.stride[1]
                nn.init.normal_(module.weight, std=(2.0 / fan_in) ** 0.5)
            else:
                continue
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        # Unit-variance factors on each side make their product unit variance: a has one 1 per action slot.
        nn.init.normal_(self.w_a.weight, std=1.0 / self.cfg.action_history**0.5)
        nn.init.normal_(self.w_enc.weight, std=1.0 / self.cfg.hidden**0.5)
        nn.init.normal_(self.w_dec.weight, std=(2.0 / self.cfg.factors) ** 0.5)
        last = self.decoder[-1]
        if self.cfg.predict_change:  # start as copy-last: the change is zero
            nn.init.zeros_(last.weight)
        else:  # start tanh in its linear range
            last.weight.data.mul_(0.1)
        nn.init.zeros_(last.bias)

    def sizes_for(self, height: int, width: int) -> list[tuple[int, int]]:
        """The one output size, (height, width) in pixels: the full frame (raises for another size)."""
        self._check_size(height, width)
        return [(height, width)]

    def _check_size(self, height: int, width: int) -> None:
        cfg = self.cfg
        if (height, width) != (cfg.frame_height, cfg.frame_width):
            raise ValueError(f"OhModel is built for {cfg.frame_height}x{cfg.frame_width} frames (its fully connected "
                             f"layers fix the size), got {height}x{width}: crops are not supported")

    def forward(self, frames: torch.Tensor, actions: torch.Tensor) -> list[torch.Tensor]:
        """frames float [B, i*C, H, W] in [-1, 1], actions int64 [B, >= j] (last acts on the last frame)
        -> [Y] with Y [B, C, H, W] the predicted next frame."""
        cfg = self.cfg
        self._check_size(*frames.shape[-2:])
        if frames.shape[1] != cfg.history * cfg.channels:
            raise ValueError(f"expected {cfg.history} frames of {cfg.channels} channels ({cfg.history * cfg.channels} "
                             f"input channels), got {frames.shape[1]}")
        if actions.dim() != 2 or actions.shape[1] < cfg.action_history:
            raise ValueError(f"expected actions [B, >= {cfg.action_history}], got {tuple(actions.shape)}")
        a = F.one_hot(actions[:, -cfg.action_history:], cfg.num_actions).flatten(1).to(frames.dtype)
        h_enc = F.relu(self.fc_enc(self.encoder(frames).flatten(1)))
        h_dec = self.w_dec(self.w_enc(h_enc) * self.w_a(a))
        features = F.relu(self.fc_dec(F.relu(h_dec))).view(-1, *self.feature_shape)
        out = self.decoder(features)
        if cfg.predict_change:
            return [frames[:, -cfg.channels:] + out]
        return [torch.tanh(out)]


# --- the registry's interface (gantree.models.kinds: oh) ---------------------------------------------


def config_for(preset: str, **shape: int) -> OhConfig:
    """Oh et al.'s sizes for the ``paper`` preset, :meth:`OhConfig.cpu`'s (a quarter of them) for the others."""
    return OhConfig(**shape) if preset == "paper" else OhConfig.cpu(**shape)


def build(cfg: OhConfig) -> OhModel:
    """The untrained model of ``cfg``."""
    return OhModel(cfg)
