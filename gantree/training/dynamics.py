"""Training the dynamics models: the action-conditional GAN, the Mathieu net, and L2-only.

Reads top to bottom: config and presets, the losses (eq. 2 and 3 of the paper, L2, the gradient
difference loss of Mathieu et al.), then the loop: sample windows, one D step, one G step,
validation metrics every ``eval_every`` iterations, atomic checkpoints, exact ``--resume``.

Units: an *iteration* is one D step plus one G step on one batch of windows.
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .. import __version__
from ..configs import MODEL_RESUME_DEFAULTS, MODEL_RESUME_MUST_MATCH, TrainModelConfig
from ..cpu_memory import keep_large_allocations
from ..data.episodes import open_dataset
from ..errors import GantreeError, UsageError, require
from ..files import read_json_lines
from ..models.dynamics import to_uint8, to_unit
from ..models.kinds import MODEL_KINDS, model_kind
from ..models.multiscale import (
    GENERATOR_PRESETS,
    DiscriminatorConfig,
    GeneratorConfig,
    MultiScaleDiscriminator,
    MultiScaleGenerator,
    frame_pyramid,
    targets_at_scales,
)
from ..precision import resolve_bf16
from ..shipped import model_file
from .checkpoint import (
    check_dataset_episodes,
    check_device,
    checkpoint_game,
    flush_denormals,
    latest_checkpoint,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
    with_run_precision,
)
from .run import RunLog, RunSpec, StepReport, run_folder, run_training

CHANNELS_LAST = torch.channels_last


@dataclass
class Preset:
    """A ``--preset``: the multi-scale generator's and discriminator's sizes and the training defaults
    (other model kinds size themselves by the preset's name: :meth:`ModelKind.config_for`)."""

    generator: GeneratorConfig
    discriminator: DiscriminatorConfig
    iterations: int
    batch_size: int
    crop: int | None
    movement_threshold: float
    lr_generator: float
    lr_discriminator: float
    bf16: bool
    gdl_start: int = 0


PRESETS: dict[str, Preset] = {
    # Measured on the 2-core AMX machine: ~0.35 s per iteration at batch 32, 84x84, bf16.
    "cpu": Preset(
        generator=GENERATOR_PRESETS["cpu"],
        discriminator=DiscriminatorConfig(),
        iterations=10_000,
        batch_size=32,
        crop=None,
        movement_threshold=10.0,  # random Pong full frames: 5% of windows below 7, median 26
        lr_generator=3e-4,
        lr_discriminator=1e-4,
        bf16=True,
        gdl_start=3_000,
    ),
    # A few thousand parameters: for tests and for seeing the pipeline run in seconds.
    "tiny": Preset(
        generator=GENERATOR_PRESETS["tiny"],
        discriminator=DiscriminatorConfig(feature_maps=((8,), (8,)), kernel_sizes=((3,), (3,)),
                                          fully_connected=((16,), (16,)), pooled_size=2),
        iterations=200,
        batch_size=8,
        crop=None,
        movement_threshold=10.0,
        lr_generator=1e-3,
        lr_discriminator=1e-3,
        bf16=False,
        gdl_start=100,
    ),
    # Mathieu, Couprie & LeCun 2016's sizes ("Deep multi-scale video prediction beyond mean square error",
    # https://arxiv.org/abs/1511.05440; their code: github.com/dyelax/Adversarial_Video_Generation):
    # 32x32 crops for training, full frames for testing.
    "paper": Preset(
        generator=GENERATOR_PRESETS["paper"],
        discriminator=DiscriminatorConfig(
            feature_maps=((64,), (128, 256, 256), (128, 256, 512, 128), (128, 256, 512, 128)),
            kernel_sizes=((3,), (3, 3, 3), (5, 5, 5, 5), (7, 7, 5, 5)),
            fully_connected=((512, 256), (1024, 512), (1024, 512), (1024, 512)),
        ),
        iterations=300_000,
        batch_size=8,
        crop=32,
        movement_threshold=100.0,
        lr_generator=4e-5,
        lr_discriminator=2e-5,  # Adam (betas 0.5, 0.999) as the other presets; Mathieu et al. used SGD at 0.02
        bf16=True,
    ),
}
# cpu with the fast generator (GENERATOR_PRESETS: the finer scales narrowed for the tree's latency).
PRESETS["fast"] = replace(PRESETS["cpu"], generator=GENERATOR_PRESETS["fast"])


def resolve_config(cfg: TrainModelConfig) -> TrainModelConfig:
    """Fill the preset's defaults in and check the options; raises ``UsageError``."""
    preset, kind = PRESETS[cfg.preset], model_kind(cfg.model)
    cfg = replace(
        cfg,
        iterations=cfg.iterations if cfg.iterations is not None else preset.iterations,
        batch_size=cfg.batch_size if cfg.batch_size is not None else preset.batch_size,
        crop=cfg.crop if cfg.crop is not None else preset.crop,
        movement_threshold=cfg.movement_threshold if cfg.movement_threshold is not None else preset.movement_threshold,
        lr_generator=cfg.lr_generator if cfg.lr_generator is not None else preset.lr_generator,
        lr_discriminator=cfg.lr_discriminator if cfg.lr_discriminator is not None else preset.lr_discriminator,
        bf16=cfg.bf16 if cfg.bf16 is not None else preset.bf16 and resolve_bf16(None, cfg.device),
        gdl_start=cfg.gdl_start if cfg.gdl_start is not None else preset.gdl_start,
        action_history=cfg.action_history if kind.takes_actions else 0,
    )
    checks = [
        (cfg.iterations >= 1, f"--iterations must be positive, got {cfg.iterations}"),
        (1 <= cfg.batch_size <= 4096, f"--batch-size must be in 1..4096, got {cfg.batch_size}"),
        (1 <= cfg.history <= 32, f"--history must be in 1..32, got {cfg.history}"),
        (0 <= cfg.action_history <= 32, f"--action-history must be in 0..32, got {cfg.action_history}"),
        (not kind.takes_actions or cfg.action_history >= 1, "--action-history 0 is a model without actions: use "
         f"--model {' or '.join(n for n, k in MODEL_KINDS.items() if not k.takes_actions)}"),
        (1 <= cfg.horizon <= 50, f"--horizon must be in 1..50, got {cfg.horizon}"),
        (cfg.lr_generator > 0 and cfg.lr_discriminator > 0, "learning rates must be positive"),
        (min(cfg.adversarial_weight, cfg.l2_weight, cfg.gdl_weight, cfg.value_weight, cfg.sibling_pixel_weight) >= 0,
         "loss weights must be >= 0"),
        (cfg.sibling_pixel_weight == 0 or kind.takes_actions,
         f"--sibling-pixel-weight needs a model with action input, not --model {cfg.model}"),
        (cfg.sibling_horizon in (1, 2), f"--sibling-horizon must be 1 or 2, got {cfg.sibling_horizon}"),
        (cfg.sibling_horizon == 1 or cfg.sibling_pixel_weight > 0, "--sibling-horizon 2 needs --sibling-pixel-weight > 0"),
        ((cfg.value_weight > 0) == (cfg.value_agent is not None),
         "--value-weight > 0 and --value-agent go together (the loss needs the agent's Q-network)"),
        (cfg.value_weight == 0 or cfg.crop is None, "--value-weight needs full frames (no --crop): the Q-network reads them"),
        (cfg.gdl_start >= 0, f"--gdl-start must be >= 0, got {cfg.gdl_start}"),
        (cfg.eval_every >= 1 and cfg.eval_windows >= 1, "--eval-every and --eval-windows must be positive"),
        (cfg.checkpoint_minutes > 0 and cfg.keep_checkpoints >= 1, "checkpoint options must be positive"),
    ]
    require(checks)
    check_device(cfg.device)
    return cfg


def model_configs(cfg: TrainModelConfig, meta: dict[str, Any]) -> tuple[Any, DiscriminatorConfig | None]:
    """The generator's config (the kind's config class) and the discriminator's (or None) for this dataset."""
    kind = model_kind(cfg.model)
    frame_shape = meta["frame_shape"]
    shape = dict(frame_height=frame_shape[-2], frame_width=frame_shape[-1],
                 channels=1 if len(frame_shape) == 2 else frame_shape[0], history=cfg.history,
                 action_history=cfg.action_history, num_actions=len(meta["action_meanings"]))
    try:
        generator = kind.config_for(cfg.preset, **shape)
    except ValueError as error:
        raise UsageError(f"preset {cfg.preset} does not fit frames {frame_shape}: {error}") from None
    if cfg.crop is not None and not kind.crops:
        raise UsageError(f"--crop does not work with --model {cfg.model} (its fully connected layers fix the frame size)")
    if cfg.crop is not None and cfg.crop > min(frame_shape[-2:]):
        raise UsageError(f"--crop {cfg.crop} is larger than the frames {frame_shape}")
    coarsest = max(getattr(generator, "scales", (1,)))
    if cfg.crop is not None and cfg.crop < 4 * coarsest:  # as validate_scales asks of whole frames
        raise UsageError(f"--crop {cfg.crop} leaves the coarsest scale (1/{coarsest}) under 4 pixels a side: "
                         f"use --crop {4 * coarsest} or more")
    discriminator = copy.deepcopy(PRESETS[cfg.preset].discriminator) if kind.adversarial else None
    if cfg.refine_maps:
        generator, discriminator = with_refine_scale(generator, discriminator, cfg)
    return generator, discriminator


def with_refine_scale(generator: Any, discriminator: DiscriminatorConfig | None, cfg: TrainModelConfig):
    """The preset's configs with ``--refine-maps``' full-resolution scale appended (the discriminator's new
    scale a copy of its finest); ``UsageError`` for a kind or generator it does not fit."""
    if not isinstance(generator, GeneratorConfig):
        raise UsageError(f"--refine-maps needs a multi-scale generator (gan, mathieu or l2), not --model {cfg.model}")
    if not generator.predict_change:
        raise UsageError(f"--refine-maps needs a generator that predicts the change (not --preset {cfg.preset}): "
                         "only then does the added scale start as the identity")
    if min(cfg.refine_maps) < 1:
        raise UsageError(f"--refine-maps takes positive channel counts, got {' '.join(map(str, cfg.refine_maps))}")
    generator = replace(generator, scales=(*generator.scales, 1),
                        feature_maps=(*generator.feature_maps, tuple(cfg.refine_maps)),
                        kernel_sizes=(*generator.kernel_sizes, (3,) * (len(cfg.refine_maps) + 1)))
    if discriminator is not None:
        discriminator = replace(discriminator, feature_maps=(*discriminator.feature_maps, discriminator.feature_maps[-1]),
                                kernel_sizes=(*discriminator.kernel_sizes, discriminator.kernel_sizes[-1]),
                                fully_connected=(*discriminator.fully_connected, discriminator.fully_connected[-1]))
    return generator, discriminator


def without_refine_scale(config: dict[str, Any], fields: tuple[str, ...]) -> dict[str, Any]:
    """A config dict (JSON-plain) with the last scale's entry of each of ``fields`` dropped."""
    return {**config, **{name: config[name][:-1] for name in fields}}


def load_scales(net: nn.Module, weights: dict[str, torch.Tensor], added_scale: int | None, *prefixes: str) -> None:
    """Load ``weights`` into ``net``; with an ``added_scale`` index, the weights of a net without that scale: its
    parameters (under each of ``prefixes``, e.g. ``nets.3.``) keep their initial values."""
    if added_scale is None:
        net.load_state_dict(weights)
        return
    result = net.load_state_dict(weights, strict=False)
    added = [name for name in result.missing_keys
             if not name.startswith(tuple(f"{p}{added_scale}." for p in prefixes))]
    if added or result.unexpected_keys:
        raise UsageError(f"--init-from: weights do not fit the scales below --refine-maps' "
                         f"({', '.join(added + list(result.unexpected_keys))})")


def build_generator(kind: str, cfg: Any):
    """The network that predicts x_{t+1}: ``forward(frames, actions) -> [Y_1..Y_N]``, ``sizes_for(h, w)``."""
    return model_kind(kind).build(cfg)


# --------------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------------


def per_sample_sum(values: torch.Tensor) -> torch.Tensor:
    """Sum over a sample's pixels, mean over the batch: Mathieu et al. sum their image losses, which
    keeps L2 and GDL large against the adversarial term (a per-pixel mean would let alpha = 0.05
    dominate them on Atari, where under 1% of pixels change)."""
    return values.flatten(1).sum(1).mean()


def gradient_difference_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mathieu et al.'s GDL with alpha = 1: sum | |dY| - |dŶ| | over rows and columns."""
    def grads(y):
        return (y[..., 1:, :] - y[..., :-1, :]).abs(), (y[..., :, 1:] - y[..., :, :-1]).abs()

    (py, px), (ty, tx) = grads(prediction), grads(target)
    return per_sample_sum((py - ty).abs()) + per_sample_sum((px - tx).abs())


def bce(logits: list[torch.Tensor], label: float) -> torch.Tensor:
    """sum_k L_bce(D_k(...), label), the terms of eq. (2) and (3) (mean over the batch)."""
    return sum(F.binary_cross_entropy_with_logits(l.float(), torch.full_like(l.float(), label)) for l in logits)


def real_and_fake_logits(discriminator, frames: torch.Tensor, actions: torch.Tensor, targets: list[torch.Tensor],
                         predictions: list[torch.Tensor], pyramid: list[torch.Tensor] | None = None,
                         ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """D's logits per scale on the real next frames and on the (detached) predictions, in ONE
    batched call: the same logits as two calls (D keeps no batch statistics), with half as many and
    twice as large convolutions, which the CPU runs faster (measured in ``benchmarks/model.py``)."""
    count = frames.shape[0]
    pyramid = None if pyramid is None else [torch.cat([level, level]) for level in pyramid]
    logits = discriminator(torch.cat([frames, frames]), torch.cat([actions, actions]),
                           [torch.cat([t, p.detach().to(t.dtype)]) for t, p in zip(targets, predictions)], pyramid)
    return [l[:count] for l in logits], [l[count:] for l in logits]


def adversarial_logits(discriminator, frames: torch.Tensor, actions: torch.Tensor,
                       predictions: list[torch.Tensor], pyramid: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
    """D's logits on the generated frames for G's adversarial loss (eq. 3), with D's parameters
    frozen while the graph is built: G's backward then computes the gradient through D to its input
    only, not D's weight gradients, which the G step never uses (measured ~4% of an iteration).
    Pass the plain module, not a DDP wrapper: no D gradients are made, so none need reducing."""
    flags = [p.requires_grad for p in discriminator.parameters()]
    discriminator.requires_grad_(False)
    try:
        return discriminator(frames, actions, predictions, pyramid)
    finally:
        for p, flag in zip(discriminator.parameters(), flags):
            p.requires_grad_(flag)


def reconstruction_losses(predictions: list[torch.Tensor], targets: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """L2 (sum of squared errors per sample) and GDL, summed over scales, on [-1, 1] frames."""
    l2 = sum(per_sample_sum((p.float() - t) ** 2) for p, t in zip(predictions, targets))
    gdl = sum(gradient_difference_loss(p.float(), t) for p, t in zip(predictions, targets))
    return l2, gdl


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def value_consistency_loss(qnet, history: torch.Tensor, predicted: torch.Tensor, true_next: torch.Tensor,
                           channels: int) -> torch.Tensor:
    """Per-sample sum over actions of (Q(h + predicted) - Q(h + true))^2, averaged over the batch.

    ``history`` [B, i*C, H, W], ``predicted`` and ``true_next`` [B, C, H, W] are frames in [-1, 1]; the
    stacks are the last ``q_history - 1`` history frames followed by the predicted or the true next frame,
    as the planner's leaves are. Gradients reach ``predicted`` only (the Q-network's weights are frozen
    by the caller; the true stack's Q is a constant)."""
    kept = (qnet.cfg.history - 1) * channels

    def q_of(last: torch.Tensor) -> torch.Tensor:
        stack = torch.cat([history[:, history.shape[1] - kept:], last], dim=1) if kept else last
        return qnet((stack.float() + 1.0) * 127.5)  # the Q-network reads 0..255

    with torch.no_grad():
        target = q_of(true_next)
    return (q_of(predicted) - target).pow(2).sum(dim=1).mean()


def other_actions(taken: np.ndarray, num_actions: int, rng: np.random.Generator) -> np.ndarray:
    """For each taken action, one of the other ``num_actions - 1`` actions, uniformly."""
    return (taken + rng.integers(1, num_actions, size=len(taken))) % num_actions


def load_value_qnet(cfg: TrainModelConfig, meta: dict[str, Any], device):
    """The frozen Q-network of ``cfg.value_agent``, checked against the dataset (or None without one)."""
    if cfg.value_agent is None:
        return None
    from ..agents import qnet_from_state

    path = model_file(cfg.value_agent, "agent")
    state = load_checkpoint(path, kind="agent")
    qnet = qnet_from_state(state, path).to(device)
    frame_shape = tuple(meta["frame_shape"])
    if tuple(qnet.cfg.frame_shape) != frame_shape or qnet.cfg.history > cfg.history + 1:
        raise UsageError(f"--value-agent {cfg.value_agent}: its Q-network reads {qnet.cfg.history} frames "
                         f"{tuple(qnet.cfg.frame_shape)}, the model predicts frames {frame_shape} from {cfg.history}")
    game = checkpoint_game(state)
    if game is not None and game != meta.get("game"):
        raise UsageError(f"--value-agent {cfg.value_agent} plays {game}, the dataset is {meta.get('game')}")
    for parameter in qnet.parameters():
        parameter.requires_grad_(False)
    return qnet


def prepare(batch: dict[str, torch.Tensor], device) -> tuple[torch.Tensor, torch.Tensor]:
    """Window frames uint8 [B, i, (C), H, W] -> float [B, i*C, H, W] in [-1, 1]; actions to device."""
    frames = batch["frames"].to(device)
    frames = to_unit(frames.reshape(frames.shape[0], -1, *frames.shape[-2:]))
    return frames, batch["actions"].to(device)


def unit_frame(frame: torch.Tensor, device) -> torch.Tensor:
    """uint8 [B, (C), H, W] -> float [B, C, H, W] in [-1, 1]."""
    frame = frame.to(device)
    return to_unit(frame.reshape(frame.shape[0], -1, *frame.shape[-2:]))


ROLLOUT_AGENT_STEPS = 8
"""Open-loop steps of the rollout image train-model logs to TensorBoard at each evaluation."""


class Trainer:
    """Holds the nets, optimisers, RNG and counters of one run; ``run()`` trains to the end."""

    def __init__(self, cfg: TrainModelConfig):
        self.cfg = cfg = resolve_config(cfg)
        self.rank, self.world_size = distributed_setup(cfg.device)
        use_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
        self.device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if use_cuda else "cpu")
        self.dataset = open_dataset(cfg.data)
        self.generator_cfg, self.discriminator_cfg = model_configs(cfg, self.dataset.meta)
        flush_denormals()
        keep_large_allocations()
        torch.manual_seed(cfg.seed)  # the same initial weights on every rank
        # Each data-parallel rank draws its own windows; rank 0 draws what a single process would.
        self.rng = np.random.default_rng(cfg.seed if self.rank == 0 else [cfg.seed, self.rank])
        self.resumed_postfix: dict[str, str] | None = None  # a resumed run's last validation, shown until the next
        # channels_last: oneDNN's convolutions run ~1.4x faster per training step in it on the AMX CPU
        # (measured, cpu preset); the weights' values are unchanged.
        self.generator = build_generator(cfg.model, self.generator_cfg).to(self.device, memory_format=CHANNELS_LAST)
        self.discriminator = (MultiScaleDiscriminator(self.discriminator_cfg, self.generator_cfg)
                              .to(self.device, memory_format=CHANNELS_LAST) if self.discriminator_cfg else None)
        # The modules the training step calls: DDP wrappers under torchrun, the nets themselves otherwise.
        self.g_train, self.d_train = self.generator, self.discriminator
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.g_train = DistributedDataParallel(self.generator, device_ids=ids)
            if self.discriminator is not None:
                self.d_train = DistributedDataParallel(self.discriminator, device_ids=ids)
        self.g_optimizer = torch.optim.Adam(self.generator.parameters(), cfg.lr_generator, betas=(0.9, 0.999))
        self.d_optimizer = (torch.optim.Adam(self.discriminator.parameters(), cfg.lr_discriminator, betas=(0.5, 0.999))
                            if self.discriminator else None)
        self.iteration = 0
        self.rollbacks = 0
        self.good_state: dict[str, Any] | None = None  # the last checkpoint's state, for rollbacks
        self.rollbacks_since_checkpoint = 0  # each one halves the good state's rates once more
        self.recent_l2: list[float] = []
        if cfg.sibling_pixel_weight > 0 and not self.dataset.counterfactual:
            raise UsageError(f"--sibling-pixel-weight needs every action's next frame: {cfg.data} holds none "
                             "(collect it with --counterfactual)")
        if cfg.sibling_pixel_weight > 0 and self.dataset.num_actions < 2:
            raise UsageError(f"--sibling-pixel-weight needs a game with two or more actions, not {self.dataset.game}")
        if cfg.sibling_horizon == 2 and not self.dataset.counterfactual_pairs:
            raise UsageError(f"--sibling-horizon 2 needs two-step action pairs: {cfg.data} holds none (collect it "
                             "with --counterfactual --counterfactual-pairs K)")
        self.train_windows = self.dataset.windows("train", history=cfg.history, action_history=cfg.action_history,
                                                  horizon=cfg.horizon, siblings=cfg.sibling_pixel_weight > 0,
                                                  pairs=cfg.sibling_horizon == 2)
        if len(self.train_windows) == 0:
            raise UsageError(f"{cfg.data}: no training windows (too few or too short episodes)")
        self.value_qnet = load_value_qnet(cfg, self.dataset.meta, self.device)
        self.val_windows = self.dataset.windows("val", history=cfg.history, action_history=cfg.action_history)
        picker = np.random.default_rng(12345)  # fixed validation windows, the same in every run
        count = min(cfg.eval_windows, len(self.val_windows))
        self.val_indices = np.sort(picker.choice(len(self.val_windows), count, replace=False)) if count else None
        if self.val_indices is None and self.writes:
            print(f"{cfg.data}: its validation episodes hold no windows; training without validation metrics",
                  file=sys.stderr)

    # --- state -----------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "kind": "dynamics",
            "model": {"kind": self.cfg.model, "generator": self.generator_cfg.to_dict(),
                      "discriminator": self.discriminator_cfg.to_dict() if self.discriminator_cfg else None},
            "dataset": {**{k: self.dataset.meta.get(k) for k in ("game", "protocol", "frame_shape", "action_meanings")},
                        "episodes": len(self.dataset)},
            "train_config": json.dumps(asdict(self.cfg), default=str),
            "generator": self.generator.state_dict(),
            "discriminator": self.discriminator.state_dict() if self.discriminator else None,
            "g_optimizer": self.g_optimizer.state_dict(),
            "d_optimizer": self.d_optimizer.state_dict() if self.d_optimizer else None,
            "iteration": self.iteration,
            "rollbacks": self.rollbacks,
            "recent_l2": list(self.recent_l2),  # what an exploding loss is judged against, as if never stopped
            "rng": rng_state(self.rng),
            "gantree_version": __version__,
        }

    def init_from(self, path: Path) -> str:
        """Load the weights of another run (see ``TrainModelConfig.init_from``); returns what was loaded."""
        path = Path(path)
        if path.is_dir():
            path = latest_checkpoint(path / "checkpoints") or path / "model.pt"
        state = load_checkpoint(path, kind="dynamics")

        def plain(value):  # tuples and lists compare equal after a JSON round trip
            return json.loads(json.dumps(value, default=str))

        trained_on = checkpoint_game(state)
        if trained_on is not None and self.dataset.game is not None and trained_on != self.dataset.game:
            raise UsageError(f"--init-from {path}: a model of {trained_on}, this run's data is {self.dataset.game}")
        model = plain(state.get("model", {}))
        mine = plain({"kind": self.cfg.model, "generator": self.generator_cfg.to_dict(),
                      "discriminator": self.discriminator_cfg.to_dict() if self.discriminator_cfg else None})
        if model.get("kind") != mine["kind"]:
            raise UsageError(f"--init-from {path}: a {model.get('kind')} model, this run trains --model {self.cfg.model}")
        # A model of the preset's sizes starts a --refine-maps run: its scales load, the added one starts at zero.
        grows = bool(self.cfg.refine_maps) and model.get("generator") == without_refine_scale(
            mine["generator"], ("scales", "feature_maps", "kernel_sizes"))
        if model.get("generator") != mine["generator"] and not grows:
            theirs = model.get("generator") or {}
            differ = sorted(k for k in set(theirs) | set(mine["generator"]) if theirs.get(k) != mine["generator"].get(k))
            raise UsageError(f"--init-from {path}: its generator differs from this run's in {', '.join(differ)} "
                             "(same --preset, --history, --action-history and frame size needed; --refine-maps "
                             "starts from a model of the preset's sizes)")
        added_scale = len(self.generator_cfg.scales) - 1 if grows else None
        load_scales(self.generator, state["generator"], added_scale, "nets.")
        loaded = "generator"
        if self.discriminator is not None and state.get("discriminator") is not None:
            expected = mine["discriminator"]
            if grows:
                expected = without_refine_scale(expected, ("feature_maps", "kernel_sizes", "fully_connected"))
            if model.get("discriminator") != expected:
                raise UsageError(f"--init-from {path}: its discriminator differs from this run's")
            load_scales(self.discriminator, state["discriminator"], added_scale, "convs.", "heads.")
            loaded += " and discriminator"
        if grows:
            loaded += " (the --refine-maps scale starts at zero)"
        return f"{loaded} from {path} (iteration {state.get('iteration', '?')})"

    def check_resume(self, state: dict[str, Any]) -> None:
        check_dataset_episodes(state, len(self.dataset), self.cfg.out, self.cfg.data)

    def load_state(self, state: dict[str, Any]) -> None:
        self.generator.load_state_dict(state["generator"])
        self.g_optimizer.load_state_dict(state["g_optimizer"])
        if self.discriminator:
            self.discriminator.load_state_dict(state["discriminator"])
            self.d_optimizer.load_state_dict(state["d_optimizer"])
        self.iteration = state["iteration"]
        self.rollbacks = state["rollbacks"]
        self.recent_l2 = list(state.get("recent_l2", []))  # none in checkpoints before 2026-12-24
        set_rng_state(state["rng"], self.rng)
        if self.rank > 0:  # only rank 0's RNG is saved: the others restart from a derived stream
            self.rng = np.random.default_rng([self.cfg.seed, self.rank, self.iteration])

    # --- one iteration -----------------------------------------------------------------------
    # --- the run loop's side (gantree.training.run) ------------------------------------------
    @property
    def writes(self) -> bool:
        return self.rank == 0

    @property
    def done(self) -> int:
        return self.iteration

    def run_spec(self) -> RunSpec:
        cfg = self.cfg
        return RunSpec(
            out=Path(cfg.out), command="train-model", kind="dynamics", config=cfg, unit="iteration",
            unit_name="iteration", total=cfg.iterations, resume=cfg.resume, resume_keys=MODEL_RESUME_MUST_MATCH,
            resume_defaults=MODEL_RESUME_DEFAULTS,
            checkpoint_minutes=cfg.checkpoint_minutes, keep_checkpoints=cfg.keep_checkpoints, checkpoint_digits=8,
            progress=cfg.progress, description=f"train {cfg.model}", extra_config={"world_size": self.world_size},
            finish_hint="pass a larger --iterations to train on",
            input_files={} if cfg.value_agent is None else {"--value-agent": model_file(cfg.value_agent, "agent")})

    def start(self) -> None:
        if self.cfg.init_from is not None:
            loaded = self.init_from(self.cfg.init_from)
            if self.writes:
                print(f"initialised the {loaded}")

    def resumed(self, checkpoint: Path) -> str:
        if self.iteration >= self.cfg.iterations:  # stopped at its last checkpoint before exporting
            return f"{self.cfg.out}: at iteration {self.iteration} >= --iterations {self.cfg.iterations}; exporting the model"
        self.resumed_postfix = _last_validation(Path(self.cfg.out) / "metrics.jsonl", self.iteration)
        return f"resuming {self.cfg.out} from iteration {self.iteration} ({checkpoint.name})"

    def agree(self, *flags: bool) -> list[bool]:
        return _agree(self, *flags)

    def checkpointed(self, state: dict[str, Any]) -> None:
        self.good_state = copy.deepcopy(state)  # what a rollback returns to
        self.rollbacks_since_checkpoint = 0

    def step(self, run: RunLog) -> StepReport:
        """One iteration for the run loop (or, on a diverging loss, a rollback to the last checkpoint with
        halved learning rates); its record every 50 iterations, and an evaluation when one is due."""
        cfg = self.cfg
        if self.good_state is None:
            self.good_state = copy.deepcopy(self.state())
        logs = self.train_step()
        l2 = logs["loss/l2"]
        exploding = len(self.recent_l2) >= 50 and l2 > 50 * float(np.median(self.recent_l2))
        non_finite = not all(math.isfinite(v) for v in logs.values())
        non_finite, exploding = self.agree(non_finite, exploding)
        if non_finite or exploding:
            self.roll_back("non-finite loss" if non_finite else f"L2 loss {l2:.3g} exploded")
            run.rewind(self.iteration)  # the iterations after the checkpoint are trained (and logged) again
            return StepReport()
        self.recent_l2 = (self.recent_l2 + [l2])[-200:]
        self.iteration += 1
        record = {"iteration": self.iteration, **logs}
        report = StepReport()
        if self.iteration % cfg.eval_every == 0 or self.iteration == cfg.iterations:
            if self.writes:
                record.update(self.evaluate())
                record["seconds"] = run.seconds()
                if run.writer is not None:
                    run.image("rollout/real_above_predicted", self.rollout_image(), self.iteration)
                report.postfix = _validation_postfix(record) if "val/psnr" in record else None
            report.checkpoint = True
        if self.iteration % 50 == 0 or report.checkpoint:
            run.log(record)
        return report

    def roll_back(self, reason: str) -> None:
        """Back to the last checkpoint's state with its learning rates halved once per rollback since that
        checkpoint (so a retry never replays the diverged one; after 3 rollbacks: give up)."""
        self.rollbacks += 1
        if self.rollbacks > 3:
            raise GantreeError(f"training diverged ({reason}) at iteration {self.iteration + 1} after 3 "
                               f"rollbacks; try lower learning rates or --no-bf16")
        if self.writes:
            print(f"{reason} at iteration {self.iteration + 1}: rolling back to iteration "
                  f"{self.good_state['iteration']} and halving the learning rates")
        rollbacks = self.rollbacks
        # A copy: the optimisers keep the tensors they load, so the next steps would change the checkpoint's
        # moments in place and a second rollback to it would bring back the diverged ones.
        self.load_state(copy.deepcopy(self.good_state))  # the checkpoint's rates, too
        self.rollbacks = rollbacks
        self.rollbacks_since_checkpoint += 1
        for optimizer in (self.g_optimizer, self.d_optimizer):
            for group in (optimizer.param_groups if optimizer else []):
                group["lr"] *= 0.5 ** self.rollbacks_since_checkpoint
        self.recent_l2.clear()

    def finish(self, run: RunLog, out: Path, seconds: float) -> dict[str, Any]:
        """model.pt and the final validation metrics (the writing rank)."""
        if not self.writes:
            return {}
        export_generator(self, out / "model.pt")
        final = self.evaluate()
        return {"iterations": self.iteration, "seconds_this_run": seconds, **final, "model": self.cfg.model,
                "game": self.dataset.game, "rollbacks": self.rollbacks, "world_size": self.world_size,
                **({"sibling_emulator_steps": self.dataset.sibling_steps} if self.cfg.sibling_pixel_weight > 0 else {})}

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bool(self.cfg.bf16))

    def train_step(self) -> dict[str, float]:
        cfg, channels = self.cfg, self.generator_cfg.channels
        batch = self.train_windows.sample(cfg.batch_size, self.rng, crop=cfg.crop, movement=cfg.movement,
                                          movement_threshold=cfg.movement_threshold)
        frames, actions = prepare(batch, self.device)
        sizes = self.generator.sizes_for(*frames.shape[-2:])
        target = targets_at_scales(unit_frame(batch["next_frame"], self.device), sizes)
        logs: dict[str, float] = {}
        multiscale = isinstance(self.generator, MultiScaleGenerator)
        with self.autocast():
            pyramid = frame_pyramid(frames, sizes) if multiscale else None  # X_k made once for G and D
            predictions = self.g_train(frames, actions, pyramid) if multiscale else self.g_train(frames, actions)
        if self.discriminator is not None:  # eq. (2): one D step on real vs generated frames
            with self.autocast():
                real, fake = real_and_fake_logits(self.d_train, frames, actions, target, predictions, pyramid)
            d_loss = bce(real, 1.0) + bce(fake, 0.0)
            self.d_optimizer.zero_grad(set_to_none=True)
            d_loss.backward()
            self.d_optimizer.step()
            logs["loss/discriminator"] = d_loss.item()
        gdl_weight = cfg.gdl_weight if self.iteration >= cfg.gdl_start else 0.0
        l2, gdl = reconstruction_losses(predictions, target)
        g_loss = cfg.l2_weight * l2 + gdl_weight * gdl
        if self.discriminator is not None and cfg.adversarial_weight > 0:  # eq. (3)
            with self.autocast():
                adversarial = bce(adversarial_logits(self.discriminator, frames, actions, predictions, pyramid), 1.0)
            g_loss = g_loss + cfg.adversarial_weight * adversarial
            logs["loss/adversarial"] = adversarial.item()
        if self.value_qnet is not None:
            with self.autocast():
                value = value_consistency_loss(self.value_qnet, frames, predictions[-1], target[-1], channels)
            g_loss = g_loss + cfg.value_weight * value
            logs["loss/value"] = value.item()
        if cfg.sibling_pixel_weight > 0:  # counterfactual data: the same windows under another action
            sibling_l2, sibling_gdl, second_l2 = self.sibling_losses(batch, frames, actions, pyramid, sizes)
            g_loss = g_loss + cfg.sibling_pixel_weight * (cfg.l2_weight * sibling_l2 + gdl_weight * sibling_gdl)
            logs["loss/sibling_l2"] = sibling_l2.item()
            if second_l2 is not None:
                logs["loss/sibling_second_l2"] = second_l2.item()
        # Multi-step: the model's own full-scale prediction becomes the newest input frame.
        for step in range(1, cfg.horizon):
            frames = torch.cat([frames[:, channels:], predictions[-1].float().clamp(-1, 1)], dim=1)
            actions = torch.cat([actions[:, 1:], batch["future_actions"][:, step - 1 : step].to(self.device)], dim=1)
            target = targets_at_scales(unit_frame(batch["next_frames"][:, step], self.device), sizes)
            with self.autocast():
                predictions = self.g_train(frames, actions)
            step_l2, step_gdl = reconstruction_losses(predictions, target)
            g_loss = g_loss + (cfg.l2_weight * step_l2 + gdl_weight * step_gdl)
        self.g_optimizer.zero_grad(set_to_none=True)
        g_loss.backward()
        self.g_optimizer.step()
        logs.update({"loss/generator": g_loss.item(), "loss/l2": l2.item(), "loss/gdl": gdl.item()})
        return logs

    def sibling_losses(self, batch: dict[str, torch.Tensor], frames: torch.Tensor, actions: torch.Tensor,
                       pyramid, sizes) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """L2 and GDL of the windows predicted under one other action each (uniform over the actions
        that were not taken) against the emulator's next frame for that action; with ``sibling_horizon``
        2, plus those of the prediction fed back one more step along the pair's second action. Third:
        that second step's L2 alone (None at horizon 1)."""
        count = len(frames)
        if self.cfg.sibling_horizon == 2:  # the pair's first action: uniform over the others, as below
            pick = torch.from_numpy(self.rng.integers(0, batch["pair_actions"].shape[1], size=count))
            pair = batch["pair_actions"][torch.arange(count), pick]
            other = pair[:, 0]
        else:
            other = torch.from_numpy(other_actions(batch["actions"][:, -1].numpy(), batch["sibling_frames"].shape[1],
                                                   self.rng))
        sibling_actions = torch.cat([actions[:, :-1], other[:, None].to(self.device)], dim=1)
        target = targets_at_scales(unit_frame(batch["sibling_frames"][torch.arange(count), other], self.device),
                                   sizes)
        with self.autocast():
            predictions = (self.g_train(frames, sibling_actions, pyramid) if pyramid is not None
                           else self.g_train(frames, sibling_actions))
        l2, gdl = reconstruction_losses(predictions, target)
        if self.cfg.sibling_horizon == 1:
            return l2, gdl, None
        channels = self.generator_cfg.channels
        next_frames = torch.cat([frames[:, channels:], predictions[-1].float().clamp(-1, 1)], dim=1)
        next_actions = torch.cat([sibling_actions[:, 1:], pair[:, 1:].to(self.device)], dim=1)
        second = targets_at_scales(unit_frame(batch["pair_frames"][torch.arange(count), pick], self.device), sizes)
        with self.autocast():
            step_predictions = self.g_train(next_frames, next_actions)
        # Where a1 ended the game there is no second frame: the target is the prediction itself (no loss),
        # so every window keeps its place in the batch (and every rank the same passes).
        ended = batch["sibling_dones"][torch.arange(count), other].to(self.device).view(-1, 1, 1, 1)
        second = [torch.where(ended, p.detach().float(), t) for p, t in zip(step_predictions, second)]
        step_l2, step_gdl = reconstruction_losses(step_predictions, second)
        return l2 + step_l2, gdl + step_gdl, step_l2

    # --- validation --------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        """1-step metrics of the model and of copy-last on the fixed validation windows."""
        from ..metrics import frame_metrics, summarise

        if self.val_indices is None:
            return {}
        self.generator.eval()
        predicted, truth, last = [], [], []
        for start in range(0, len(self.val_indices), 128):
            batch = self.val_windows.batch(self.val_indices[start : start + 128])
            frames, actions = prepare(batch, self.device)
            with self.autocast():
                prediction = self.generator(frames, actions)[-1]
            predicted.append(to_uint8_like(prediction, batch["next_frame"]))
            truth.append(batch["next_frame"])
            last.append(batch["frames"][:, -1])
        self.generator.train()
        predicted, truth, last = torch.cat(predicted), torch.cat(truth), torch.cat(last)
        rgb = self.generator_cfg.channels > 1
        model = summarise(frame_metrics(predicted, truth, last, channels=rgb))
        copy_last = summarise(frame_metrics(last, truth, last, channels=rgb))
        out = {}
        for name in ("psnr", "psnr_changed", "sharp_diff", "ssim"):
            out[f"val/{name}"] = model[name]
            out[f"val/{name}_copy_last"] = copy_last[name]
        return out


    @torch.no_grad()
    def rollout_image(self, agent_steps: int = ROLLOUT_AGENT_STEPS) -> np.ndarray | None:
        """The first val episode's real frames above the model's open-loop predictions of them, for
        ``agent_steps`` steps under the recorded actions from its first full history: uint8 [2H, n*W] gray
        or [C, 2H, n*W] (TensorBoard's rollout image); ``None`` without a val episode long enough."""
        indices = self.dataset.episode_indices("val")
        if not indices:
            return None
        episode = self.dataset.episode(indices[0])
        i, j, channels = self.cfg.history, self.cfg.action_history, self.generator_cfg.channels
        first = max(i, j, 1) - 1
        agent_steps = min(agent_steps, episode.steps - first)
        if agent_steps < 1:
            return None
        shape = episode.frames.shape[1:]
        frames = unit_frame(torch.from_numpy(episode.frames[first - i + 1:first + 1]), self.device)
        frames = frames.reshape(1, -1, *shape[-2:])
        predicted = []
        self.generator.eval()
        for t in range(first, first + agent_steps):
            actions = torch.from_numpy(episode.actions[t - j + 1:t + 1][None]).to(self.device)
            with self.autocast():
                prediction = self.generator(frames, actions)[-1].float().clamp(-1, 1)
            predicted.append(to_uint8(prediction.cpu()).reshape(shape).numpy())
            frames = torch.cat([frames[:, channels:], prediction], dim=1)
        self.generator.train()
        real = episode.frames[first + 1:first + 1 + agent_steps]
        return np.concatenate([np.concatenate(list(real), axis=-1), np.concatenate(predicted, axis=-1)], axis=-2)


def to_uint8_like(prediction: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Float [B, C, H, W] in [-1, 1] -> uint8 with the shape of ``like`` ([B, H, W] or [B, C, H, W])."""
    from ..models.dynamics import to_uint8

    return to_uint8(prediction.cpu()).reshape(like.shape)


def distributed_setup(device: str) -> tuple[int, int]:
    """(rank, world size): joins the process group when launched by ``torchrun`` (gloo on CPU, NCCL on GPU)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
        if use_cuda:
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _agree(trainer: Trainer, *flags: bool) -> list[bool]:
    """Under DDP every rank must roll back or checkpoint together: a flag is set if any rank sets it."""
    if trainer.world_size == 1:
        return list(flags)
    import torch.distributed as dist

    tensor = torch.tensor([float(f) for f in flags], device=trainer.device)
    dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return [bool(v) for v in tensor.tolist()]


def train_model(cfg: TrainModelConfig) -> dict[str, Any]:
    """Train to ``cfg.iterations``; returns the final summary (also written to summary.json).

    Under ``torchrun --nproc_per_node N`` it trains data-parallel (each rank a batch of
    ``batch_size`` windows, so N times the windows per iteration); rank 0 writes everything.
    """
    import torch.distributed as dist

    joins_here = int(os.environ.get("WORLD_SIZE", "1")) > 1 and not (dist.is_available() and dist.is_initialized())
    try:
        # Every rank checks the folder before any rank writes; only rank 0 locks it.
        with run_folder(cfg.out, "train-model", cfg.resume) as checkpoint:
            trainer = Trainer(with_run_precision(cfg, checkpoint))
            if trainer.world_size > 1:
                dist.barrier()
            return run_training(trainer, trainer.run_spec(), checkpoint)
    finally:
        # A gloo process group left for interpreter shutdown can abort the process (SIGABRT) while its
        # worker threads still hold tensors: leave the group we joined before returning.
        if joins_here and dist.is_initialized():
            dist.destroy_process_group()


def export_generator(trainer: Trainer, path: Path) -> Path:
    """A small inference checkpoint: the generator's weights and config, loadable by ``load_dynamics``."""
    return save_checkpoint(generator_only(trainer.state()), path)


def generator_only(state: dict[str, Any]) -> dict[str, Any]:
    """A train-model checkpoint's state without the discriminator, the optimisers and the RNG: what
    model.pt holds (scripts/export_model.py writes it for any ``ckpt-*.pt``)."""
    small = {key: value for key, value in state.items()
             if key in ("kind", "model", "dataset", "train_config", "generator", "iteration", "gantree_version")}
    small["model"] = {**small["model"], "discriminator": None}
    return small


def _validation_postfix(record: dict[str, Any]) -> dict[str, str]:
    """What the progress bar and status lines show of a validation: full-frame and changed-pixel PSNR."""
    return {"psnr": f"{record['val/psnr']:.2f}", "changed": f"{record['val/psnr_changed']:.2f}"}


def _last_validation(metrics: Path, iteration: int) -> dict[str, str] | None:
    """The figures of the last validation at or before ``iteration`` in a run's metrics.jsonl (None: none)."""
    last = None
    for record in read_json_lines(metrics):
        if "val/psnr" in record and record.get("iteration", 0) <= iteration:
            last = record
    return _validation_postfix(last) if last is not None else None
