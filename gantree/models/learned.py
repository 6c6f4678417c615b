"""Learned dynamics models behind the ``Dynamics`` protocol, loaded from checkpoints."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..checkpoints import CheckpointError, checkpoint_game, load_checkpoint
from ..cpu_memory import flush_denormals, keep_large_allocations
from ..devices import resolve_device
from ..errors import UsageError, first_line
from ..precision import native_bf16
from ..shipped import resolve_model_path
from .dynamics import Step, as_uint8_tensor, to_uint8, to_unit
from .kinds import MODEL_KINDS, model_kind
from .qnet import QNetConfig, QNetwork


@dataclass
class CarriedParts:
    """What a dynamics checkpoint may carry beside its generator (each ``None`` where it carries none)."""

    reward_head: torch.nn.Module | None = None
    """A :class:`~gantree.models.reward.RewardHead` (``gantree train-reward``)."""
    value_reader: torch.nn.Module | None = None
    """A :class:`~gantree.models.qnet.QNetwork` distilled to read the model's frames (``gantree train-value-reader``)."""
    value_reader_info: dict | None = None
    """How the reader was made (its agent and training options)."""
    planning_defaults: dict | None = None
    """The decision rule fitted for the model (a ``planning.pt`` of ``gantree eval-planner --export``)."""


class GeneratorDynamics:
    """A trained generator (the GAN, Mathieu net or L2 multi-scale G, or the Oh et al. model) as a ``Dynamics``.

    ``step(frames uint8 [B, i, H, W] or [B, i, C, H, W], actions int64 [B, j]) -> Step``.
    """

    def __init__(self, generator: torch.nn.Module, name: str, game: str | None = None,
                 bf16: bool = True, device: str | torch.device = "cpu", carried: CarriedParts | None = None):
        carried = carried or CarriedParts()
        reward_head, value_reader = carried.reward_head, carried.value_reader
        planning_defaults, value_reader_info = carried.planning_defaults, carried.value_reader_info
        keep_large_allocations()  # batched tree searches reuse the same large activations
        flush_denormals()  # a trained net's near-zero predicted changes would hit slow denormal arithmetic
        # channels_last: the same outputs, ~2x faster batched inference on the AMX CPU (measured, batch 36).
        self.generator = generator.eval().to(device, memory_format=torch.channels_last)
        self.reward_head = None if reward_head is None else reward_head.eval().to(device)
        """A :class:`~gantree.models.reward.RewardHead`: then ``step`` also predicts the reward sign and
        game over (``gantree train-reward`` adds one to a checkpoint)."""
        self.cfg = generator.cfg
        self.history = self.cfg.history
        self.action_history = self.cfg.action_history
        self.num_actions = self.cfg.num_actions
        self.name = name
        self.game = game
        self.planning_defaults = planning_defaults
        """depth, blend and tie_tolerance a planner over this model uses unless told otherwise, and in
        ``by_depth`` the blend and tie_tolerance fitted for each depth (a ``planning.pt`` written by
        ``gantree eval-planner --export``), or ``None``."""
        self.value_reader = None if value_reader is None else value_reader.eval().to(device)
        """A :class:`~gantree.models.qnet.QNetwork` distilled to read this model's predicted frames
        (``gantree train-value-reader``): planners score the model's nodes with it instead of the agent's
        Q-network, which still scores the real root. ``None``: the agent's Q-network everywhere."""
        self.value_reader_info = value_reader_info
        """How the reader was made: the agent it was distilled from (``agent``, ``agent_sha1``) and its
        training options; planning with another agent is refused (its values are that agent's)."""
        self.bf16 = bf16
        self.device = torch.device(device)

    @property
    def frame_shape(self) -> tuple[int, ...]:
        hw = (self.cfg.frame_height, self.cfg.frame_width)
        return hw if self.cfg.channels == 1 else (self.cfg.channels, *hw)

    def _inputs(self, frames, actions) -> tuple[torch.Tensor, torch.Tensor]:
        """Checked model inputs on the device: frames in [-1, 1] [B, i*C, H, W], actions int64 [B, j']."""
        frames = as_uint8_tensor(frames)
        expected = (self.history, *self.frame_shape)
        if frames.ndim != len(expected) + 1 or tuple(frames.shape[1:]) != expected:
            raise UsageError(f"frames must be uint8 [B, {', '.join(map(str, expected))}], got {tuple(frames.shape)}")
        if frames.shape[0] == 0:
            raise UsageError("empty batch: frames must hold at least one history (B >= 1)")
        if actions is None:
            if self.action_history:
                raise UsageError(f"actions must be int64 [B, >={self.action_history}], got None")
            actions = torch.zeros((frames.shape[0], 0), dtype=torch.int64)  # a model that takes none
        actions = torch.as_tensor(actions)
        if actions.numel() and (actions.dtype.is_floating_point or actions.dtype.is_complex or actions.dtype == torch.bool):
            raise UsageError(f"actions must be integers (int64), got {actions.dtype}")
        actions = actions.to(torch.int64)
        if self.action_history and (actions.ndim != 2 or actions.shape[1] < self.action_history
                                    or actions.shape[0] != frames.shape[0]):
            raise UsageError(f"actions must be int64 [B, >={self.action_history}], got {tuple(actions.shape)}")
        if self.action_history and (actions.min() < 0 or actions.max() >= self.num_actions):
            raise UsageError(f"actions must be in 0..{self.num_actions - 1}")
        x = to_unit(frames.to(self.device).reshape(frames.shape[0], -1, *frames.shape[-2:]))
        return x, actions.to(self.device)

    @torch.no_grad()
    def predict_scales(self, frames: torch.Tensor, actions: torch.Tensor) -> list[torch.Tensor]:
        """The prediction at every scale (floats in [-1, 1], [B, C, h_k, w_k]), for Figure 3."""
        x, actions = self._inputs(frames, actions)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            return [p.float() for p in self.generator(x, actions)]

    @torch.no_grad()
    def step(self, frames: torch.Tensor, actions: torch.Tensor) -> Step:
        frames = as_uint8_tensor(frames)
        x, actions = self._inputs(frames, actions)  # once for the generator and the reward head
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            prediction = self.generator(x, actions)[-1].float()
            head = self.reward_head.predict(x, actions) if self.reward_head is not None else None
        step = Step(next_frame=to_uint8(prediction.cpu()).reshape(frames.shape[0], *frames.shape[2:]))
        if head is not None:
            step.reward, step.done = head[0].float().cpu(), head[1].cpu()
        return step


def load_dynamics(path: str | Path, bf16: bool | None = None, device: str | torch.device = "auto") -> GeneratorDynamics:
    """Any learned dynamics from a checkpoint (a run's ``model.pt`` or ``checkpoints/ckpt-*.pt``).

    ``device``: where the generator runs (``auto``: a CUDA GPU when present, else the CPU; frames go in
    and come out on the CPU). ``bf16``: predict under bf16 autocast; ``None`` (default): where the
    device does bf16 natively (:func:`gantree.precision.native_bf16`), else fp32."""
    device = resolve_device(device)
    if bf16 is None:
        bf16 = native_bf16(device)
    path = _checkpoint_path(path)
    state = load_checkpoint(path, kind="dynamics")
    try:
        kind = state["model"]["kind"]
        if kind not in MODEL_KINDS:
            raise CheckpointError(f"{path}: a dynamics model of unknown kind {kind!r} (known: {', '.join(MODEL_KINDS)})")
        generator = model_kind(kind).build(state["model"]["generator"])
        generator.load_state_dict(state["generator"])
        reward_head = None
        if state.get("reward_head") is not None:
            from .reward import RewardHead, RewardHeadConfig

            head_cfg = dict(state["reward_head"]["config"])
            head_cfg["feature_maps"] = tuple(head_cfg["feature_maps"])
            reward_head = RewardHead(RewardHeadConfig(**head_cfg))
            reward_head.load_state_dict(state["reward_head"]["weights"])
        value_reader, value_reader_info = None, None
        if state.get("value_reader") is not None:
            value_reader = QNetwork(QNetConfig(**state["value_reader"]["config"]))
            value_reader.load_state_dict(state["value_reader"]["weights"])
            value_reader_info = dict(state["value_reader"]["info"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: mismatched or incomplete dynamics checkpoint ({first_line(error)})") from None
    carried = CarriedParts(reward_head=reward_head, value_reader=value_reader, value_reader_info=value_reader_info,
                           planning_defaults=_planning_defaults(state.get("planning"), path))
    return GeneratorDynamics(generator, name=state["model"]["kind"], game=checkpoint_game(state),
                             bf16=bf16, device=device, carried=carried)


def stored_planning_defaults(path: str | Path) -> dict | None:
    """A dynamics checkpoint's checked planning defaults (as :attr:`GeneratorDynamics.planning_defaults`),
    read without building its networks; ``None`` where it carries none."""
    path = _checkpoint_path(path)
    return _planning_defaults(load_checkpoint(path, kind="dynamics").get("planning"), path)


def _checkpoint_path(path: str | Path) -> Path:
    """The checkpoint file of a dynamics path: a shipped name, a run folder (its model.pt) or a file."""
    path = resolve_model_path(path, "dynamics")
    return path / "model.pt" if path.is_dir() else path


def _planning_defaults(planning, path: Path) -> dict | None:
    """The checked planning defaults of a checkpoint (depth, blend, tie_tolerance), or None."""
    if planning is None:
        return None
    def rule(entry) -> dict:
        rule = {"blend": float(entry["blend"]), "tie_tolerance": float(entry["tie_tolerance"])}
        if not 0 <= rule["blend"] <= 1 or not rule["tie_tolerance"] >= 0:
            raise ValueError(f"out of range: {rule}")
        return rule

    try:
        defaults = {"depth": int(planning["depth"]), **rule(planning)}
        if defaults["depth"] < 1:
            raise ValueError(f"out of range: depth {defaults['depth']}")
        by_depth = {int(depth): rule(entry) for depth, entry in (planning.get("by_depth") or {}).items()}
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise CheckpointError(f"{path}: malformed planning defaults ({str(error)[:100]})") from None
    if by_depth:
        defaults["by_depth"] = by_depth
    return defaults
