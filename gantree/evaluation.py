"""Evaluating dynamics models: open-loop rollouts with the true actions, metrics per horizon.

Every model is scored on the same held-out windows, and copy-last-frame always beside it. The
metrics at horizon h compare the prediction of x_{t+h} with the truth; "changed pixels" are those
where x_{t+h} differs from x_t, the last frame the model saw (the mask comes from the truth
alone). See :mod:`gantree.metrics` for the definitions and the two PSNR conventions.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .configs import EvalModelConfig
from .data.episodes import open_dataset
from .errors import UsageError
from .files import atomic_write_json, atomic_write_text
from .locks import output_lock
from .metrics import MAX_DB, cap_db, frame_metrics, psnr, sharpness_difference, summarise
from .models.dynamics import CopyLastDynamics, check_fits_dataset, open_loop_rollout
from .models.kinds import SHUFFLED
from .progress import progress_bar
from .provenance import command_line, git_revision


@dataclass
class PredictionReport:
    """Metrics per model and horizon: ``metrics[model][h][metric]`` (h from 1)."""

    models: list[str]
    metrics: dict[str, dict[int, dict[str, float]]]
    windows: int
    split: str
    game: str
    info: dict[str, Any] = field(default_factory=dict)


def evaluate_models(models: dict[str, Any], data: Path, split: str = "test", horizon: int = 10, windows: int = 1000,
                    batch_size: int = 100, seed: int = 0, progress: bool = False) -> PredictionReport:
    """Score ``models`` (name -> Dynamics) and copy-last on the same windows of ``split``."""
    dataset = open_dataset(data)
    if horizon < 1 or horizon > 100:
        raise UsageError(f"--horizon must be in 1..100, got {horizon}")
    models = {**models, "copy_last": CopyLastDynamics()}
    history = max(m.history for m in models.values())
    action_history = max(max(m.action_history for m in models.values()), 1)
    _check_models_fit(models, dataset)
    view = dataset.windows(split, history=history, action_history=action_history, horizon=horizon)
    if len(view) == 0:
        raise UsageError(f"{data}: no {split} windows of horizon {horizon}")
    rng = np.random.default_rng(seed)
    indices = np.arange(len(view)) if not windows or windows >= len(view) else np.sort(
        rng.choice(len(view), windows, replace=False))
    rgb = len(dataset.frame_shape) == 3
    collected: dict[str, list[dict[int, dict[str, np.ndarray]]]] = {name: [] for name in models}
    bar = progress_bar(len(indices), f"eval {split}", "window", enabled=progress)
    starts = list(range(0, len(indices), batch_size))
    if len(starts) > 1 and len(indices) % batch_size == 1:
        starts.pop()  # no batch of one window: ShuffledActions could give it no other window's actions
    ends = [*starts[1:], len(indices)]
    if any(isinstance(m, ShuffledActions) for m in models.values()) and min(e - s for s, e in zip(starts, ends)) < 2:
        raise UsageError(f"--action-shuffle gives each window another window's actions: it needs --batch-size >= 2 "
                         f"and at least 2 windows, got {len(indices)} {split} window(s) with --batch-size {batch_size}")
    for start, end in zip(starts, ends, strict=True):
        batch = view.batch(indices[start:end])
        for name, per_horizon in _score_batch(models, batch, horizon, rgb).items():
            collected[name].append(per_horizon)
        bar.update(end - start)
    bar.close()
    metrics = {name: {h: summarise({key: np.concatenate([part[h][key] for part in parts]) for key in parts[0][h]})
                      for h in range(1, horizon + 1)}
               for name, parts in collected.items()}
    return PredictionReport(models=list(models), metrics=metrics, windows=len(indices), split=split,
                            game=dataset.game)


def _check_models_fit(models: dict[str, Any], dataset) -> None:
    """Every model fits the dataset (:func:`check_fits_dataset`), else a UsageError."""
    for name, model in models.items():
        check_fits_dataset(model, dataset, name)


def _score_batch(models: dict[str, Any], batch: dict[str, torch.Tensor], horizon: int,
                 rgb: bool) -> dict[str, dict[int, dict[str, np.ndarray]]]:
    """Each model's open-loop rollout of one batch of windows, scored per window at horizons 1..horizon."""
    future = batch["future_actions"] if horizon > 1 else batch["actions"][:, :0]
    actions = torch.cat([batch["actions"], future], dim=1)
    truth = batch["next_frames"] if horizon > 1 else batch["next_frame"][:, None]
    last = batch["frames"][:, -1]
    scores = {}
    for name, model in models.items():
        predicted = open_loop_rollout(model, batch["frames"], actions, horizon)
        per_horizon = {}
        for h in range(horizon):
            values = frame_metrics(predicted[:, h], truth[:, h], last, channels=rgb)
            values["psnr_paper"] = psnr(predicted[:, h], truth[:, h], convention="paper", channels=rgb)
            values["sharp_diff_paper"] = sharpness_difference(predicted[:, h], truth[:, h], convention="paper",
                                                              channels=rgb)
            per_horizon[h + 1] = values
        scores[name] = per_horizon
    return scores


class ShuffledActions:
    """A model fed another window's actions: window b of a batch of B gets the actions of window
    ``order[b]`` of a fixed random derangement of B (by ``seed``; the same at every step of a rollout), so
    the actions keep their distribution and lose their link to the frames. The true actions' gain over
    these measures how much the model uses the action."""

    def __init__(self, model, seed: int = 0):
        self.model, self.seed = model, seed
        self.history, self.action_history = model.history, model.action_history
        self.name = getattr(model, "name", "model") + SHUFFLED
        self._orders: dict[int, torch.Tensor] = {}

    def order(self, count: int) -> torch.Tensor:
        """int64 [count]: whose actions each window gets (never its own); ``count`` must be at least 2."""
        if count < 2:
            raise ValueError(f"ShuffledActions needs a batch of at least 2 windows to give each another's actions, "
                             f"got {count}")
        if count not in self._orders:
            cycle = np.random.default_rng([self.seed, count]).permutation(count)
            order = np.empty(count, np.int64)
            order[cycle] = np.roll(cycle, -1)  # one cycle through all windows: no window keeps its own
            self._orders[count] = torch.from_numpy(order)
        return self._orders[count]

    def step(self, frames: torch.Tensor, actions: torch.Tensor):
        return self.model.step(frames, actions[self.order(len(actions))])


def shuffle_gains(report: PredictionReport) -> dict[str, dict[int, dict[str, float]]]:
    """model -> horizon -> ``psnr`` / ``psnr_changed`` gain (dB) of the true actions over shuffled ones,
    for every model the report scored both ways."""
    gains = {}
    for name in report.models:
        shuffled = report.metrics.get(name + SHUFFLED)
        if shuffled is None:
            continue
        gains[name] = {h: {key: report.metrics[name][h][key] - shuffled[h][key] for key in ("psnr", "psnr_changed")}
                       for h in report.metrics[name]}
    return gains


def markdown_table(report: PredictionReport, horizons: list[int] | None = None) -> str:
    """The Table-1 style table: one row per model and horizon, uint8 convention plus the paper's PSNR."""
    horizons = horizons or [h for h in (1, 3, 5, 10) if h in next(iter(report.metrics.values()))]
    lines = [
        f"{report.game}, {report.split} split, {report.windows} windows, open loop with the true actions. "
        "PSNR and Sharp.Diff. in dB on uint8 frames (peak 255); *paper*: on [-1, 1] frames with peak 1, "
        "the convention the paper's Table 1 most likely used; *changed*: PSNR on the pixels where the true "
        "frame differs from the last input frame. *exact*: frames predicted exactly (PSNR +inf) / frames with "
        "Sharp.Diff. +inf (the same gradients); the means count +inf as "
        f"{cap_db('psnr', MAX_DB):g} dB (paper: PSNR {cap_db('psnr_paper', MAX_DB):.2f} dB, "
        f"Sharp.Diff. {cap_db('sharp_diff_paper', MAX_DB):.2f} dB).",
        "",
        "| model | horizon | PSNR | PSNR changed | Sharp.Diff. | SSIM | PSNR (paper) | Sharp.Diff. (paper) | exact |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in report.models:
        for h in horizons:
            m = report.metrics[name][h]
            lines.append(f"| {name} | {h} | {m['psnr']:.2f} | {m['psnr_changed']:.2f} | {m['sharp_diff']:.2f} | "
                         f"{m['ssim']:.4f} | {m['psnr_paper']:.2f} | {m['sharp_diff_paper']:.2f} | "
                         f"{m['psnr_inf']} / {m['sharp_diff_inf']} |")
    gains = shuffle_gains(report)
    if gains:
        lines += ["", "Action-shuffle gain: PSNR with the true actions minus PSNR with another window's (dB).", "",
                  "| model | horizon | gain | gain, changed pixels |", "|---|---|---|---|"]
        for name, by_horizon in gains.items():
            lines += [f"| {name} | {h} | {by_horizon[h]['psnr']:+.2f} | {by_horizon[h]['psnr_changed']:+.2f} |"
                      for h in horizons]
    return "\n".join(lines) + "\n"


def run_eval_model(cfg: EvalModelConfig) -> PredictionReport:
    git_revision()  # the code as it starts

    out = Path(cfg.out)
    if cfg.batch_size < 1:
        raise UsageError(f"--batch-size must be >= 1, got {cfg.batch_size}")
    if cfg.windows < 0:
        raise UsageError(f"--windows must be >= 0 (0 = every window), got {cfg.windows}")
    if cfg.action_shuffle and (cfg.batch_size < 2 or cfg.windows == 1):
        raise UsageError("--action-shuffle gives each window another window's actions: it needs --batch-size >= 2 "
                         "and --windows 0 or >= 2")
    if cfg.names is not None and (len(cfg.names) != len(cfg.checkpoint) or len(set(cfg.names)) != len(cfg.names)):
        raise UsageError(f"--names needs {len(cfg.checkpoint)} distinct names, one per --checkpoint")
    # one writer per --out, which refuses earlier metrics before a model is loaded
    with output_lock(out, "eval-model", ("metrics.md", "metrics.json"), cfg.overwrite):
        models = _scored_models(cfg)
        started = time.perf_counter()
        report = evaluate_models(models, cfg.data, cfg.split, cfg.horizon, cfg.windows, cfg.batch_size, cfg.seed,
                                 cfg.progress)
        report.info = {
            "command": command_line(),
            "config": json.loads(json.dumps(asdict(cfg), default=str)),
            "checkpoints": {name: str(path) for name, path in zip(models, cfg.checkpoint)},
            "precision": {name: "bf16" if model.bf16 else "fp32" for name, model in models.items()
                          if isinstance(getattr(model, "bf16", None), bool)},
            "git_revision": git_revision(),
            "seconds": time.perf_counter() - started,
        }
        atomic_write_text(out / "metrics.md", markdown_table(report))
        atomic_write_json(out / "metrics.json", asdict(report))
    return report


def _scored_models(cfg: EvalModelConfig) -> dict[str, Any]:
    """The checkpoints' models by row name (with ``--action-shuffle``, each action model's shuffled twin)."""
    from .models.learned import load_dynamics

    models = {}
    for index, path in enumerate(cfg.checkpoint):
        model = load_dynamics(path, bf16=cfg.bf16, device=cfg.device)
        name = cfg.names[index] if cfg.names else model.name
        while name in models or name == "copy_last":
            name += "'"
        models[name] = model
    if cfg.action_shuffle:
        for name, model in list(models.items()):
            if model.action_history > 0:
                models[name + SHUFFLED] = ShuffledActions(model, cfg.seed)
    return models
