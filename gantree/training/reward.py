"""Training the reward and termination head (:mod:`gantree.models.reward`) for a dynamics checkpoint.

``gantree train-reward --data DIR --dynamics MODEL.pt --out RUN`` trains a head on the dataset's
rewards and game overs and writes ``RUN/model.pt``: the dynamics checkpoint with the head added, which
``load_dynamics`` returns as a model whose ``step`` also predicts the reward sign and game over, so the
tree planner adds path rewards (``value_mode="return"``).

The head sees what the generator sees (its i frames and j actions), so it is trained on windows of
the same shape. Reward and game-over steps are rare, so a quarter of every batch is drawn from them;
the head's ``prior_shift`` undoes that over-sampling at prediction time (module docstring of
:mod:`gantree.models.reward`). Units: an *iteration* is one Adam step on one batch of windows. A run
takes ~15 minutes on one CPU core (no resume: rerun it into a new folder).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .. import __version__
from ..configs import TrainRewardConfig
from ..cpu_memory import keep_large_allocations
from ..data.episodes import open_dataset
from ..errors import UsageError, require
from ..files import LineLog, atomic_write_json
from ..locks import writer_lock
from ..models.dynamics import to_unit
from ..models.reward import REWARD_CLASSES, RewardHead, RewardHeadConfig, reward_class
from .checkpoint import flush_denormals, load_checkpoint, save_checkpoint

EVENT_FRACTION = 0.25
"""Share of each batch drawn from steps with a reward or a game over."""


def _sign_counts(rewards: np.ndarray) -> np.ndarray:
    return np.array([(np.sign(rewards) == value).sum() for value in REWARD_CLASSES], dtype=np.float64)


def prior_shift(rewards: np.ndarray, dones: np.ndarray, events: np.ndarray) -> torch.Tensor:
    """log(true class frequency / sampled class frequency) for the 3 reward classes and (not done, done),
    for batches with ``EVENT_FRACTION`` drawn from ``events`` and the rest uniformly."""
    def shift(true_counts: np.ndarray, event_counts: np.ndarray) -> np.ndarray:
        true = (true_counts + 0.5) / (true_counts + 0.5).sum()
        event = event_counts / max(event_counts.sum(), 1.0)
        return np.log(true) - np.log((1 - EVENT_FRACTION) * true + EVENT_FRACTION * event)

    done_counts = np.array([(~dones).sum(), dones.sum()], dtype=np.float64)
    done_events = np.array([(~dones[events]).sum(), dones[events].sum()], dtype=np.float64)
    values = np.concatenate([shift(_sign_counts(rewards), _sign_counts(rewards[events])), shift(done_counts, done_events)])
    return torch.tensor(values, dtype=torch.float32)


def head_metrics(head: RewardHead, windows, indices: np.ndarray, device, bf16: bool) -> dict[str, float]:
    """Reward-sign and game-over prediction quality on ``windows[indices]`` (with the prior shift)."""
    predicted_rewards, predicted_dones, rewards, dones = [], [], [], []
    head.eval()
    for start in range(0, len(indices), 256):
        batch = windows.batch(indices[start : start + 256])
        frames = to_unit(batch["frames"].reshape(len(batch["frames"]), -1, *batch["frames"].shape[-2:]).to(device))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            reward, done = head.predict(frames, batch["actions"].to(device))
        predicted_rewards.append(reward.cpu())
        predicted_dones.append(done.cpu())
        rewards.append(torch.sign(batch["reward"]))
        dones.append(batch["done"])
    head.train()
    predicted, truth = torch.cat(predicted_rewards), torch.cat(rewards)
    predicted_done, done = torch.cat(predicted_dones), torch.cat(dones)
    nonzero, said = truth != 0, predicted != 0

    def ratio(hits, total) -> float:
        return float(hits) / float(total) if int(total) else float("nan")

    return {
        "reward_accuracy": ratio((predicted == truth).sum(), len(truth)),
        "reward_recall": ratio(((predicted == truth) & nonzero).sum(), nonzero.sum()),
        "reward_precision": ratio(((predicted == truth) & said).sum(), said.sum()),
        "reward_steps": int(nonzero.sum()),
        "done_recall": ratio((predicted_done & done).sum(), done.sum()),
        "done_precision": ratio((predicted_done & done).sum(), predicted_done.sum()),
        "done_steps": int(done.sum()),
        "windows": len(truth),
    }


def train_reward(cfg: TrainRewardConfig) -> dict[str, Any]:
    """Train the head; writes ``cfg.out/model.pt`` and returns the summary (also summary.json)."""
    _check_out(Path(cfg.out))  # a refusal touches nothing, not even a lock file
    with writer_lock(cfg.out, "train-reward"):
        return _train_reward(cfg)


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder")
    if (out / "model.pt").exists():
        raise UsageError(f"{out} already holds a model.pt; choose another --out")


def _train_reward(cfg: TrainRewardConfig) -> dict[str, Any]:
    require([
        (cfg.iterations >= 1, f"--iterations must be >= 1, got {cfg.iterations}"),
        (cfg.batch_size >= 4, f"--batch-size must be >= 4, got {cfg.batch_size}"),
        (cfg.lr > 0 and math.isfinite(cfg.lr), f"--lr must be positive, got {cfg.lr}"),
        (cfg.eval_every >= 1, f"--eval-every must be >= 1, got {cfg.eval_every}"),
    ])
    out = Path(cfg.out)
    _check_out(out)  # again, under the lock
    source = Path(cfg.dynamics) / "model.pt" if Path(cfg.dynamics).is_dir() else Path(cfg.dynamics)
    state = load_checkpoint(source, kind="dynamics")
    generator = state["model"]["generator"]
    dataset = open_dataset(cfg.data)
    frame_shape = tuple(dataset.frame_shape)
    model_shape = (generator["frame_height"], generator["frame_width"])
    if frame_shape[-2:] != model_shape or (len(frame_shape) == 3) != (generator.get("channels", 1) > 1):
        raise UsageError(f"{cfg.data} holds frames {frame_shape}, the model {source} takes {model_shape} "
                         f"with {generator.get('channels', 1)} channel(s)")
    if dataset.num_actions != generator["num_actions"]:
        raise UsageError(f"{cfg.data} has {dataset.num_actions} actions, the model {source} {generator['num_actions']}")
    flush_denormals()
    keep_large_allocations()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = torch.device("cpu")
    head_cfg = RewardHeadConfig(num_actions=generator["num_actions"], frame_height=model_shape[0],
                                frame_width=model_shape[1], channels=generator.get("channels", 1),
                                history=generator["history"], action_history=generator["action_history"])
    head = RewardHead(head_cfg).to(device)
    options = dict(history=head_cfg.history, action_history=max(head_cfg.action_history, 1))
    train, val = dataset.windows("train", **options), dataset.windows("val", **options)
    if len(train) == 0:
        raise UsageError(f"{cfg.data} has no training windows")
    rewards = train.rewards[train.positions]
    dones = train.dones[train.positions]
    events = np.flatnonzero((rewards != 0) | dones)
    if len(events) == 0:
        raise UsageError(f"{cfg.data}: the training episodes hold no reward and no game over to learn from")
    head.prior_shift.copy_(prior_shift(rewards, dones, events))
    optimizer = torch.optim.Adam(head.parameters(), cfg.lr)
    val_indices = np.arange(len(val))
    metrics_file = LineLog(out / "metrics.jsonl", mode="w")
    events_per_batch = max(1, round(EVENT_FRACTION * cfg.batch_size))
    started = time.perf_counter()
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.iterations, unit="it", desc="train reward head", dynamic_ncols=True)
    last: dict[str, Any] = {}
    try:
        for iteration in range(1, cfg.iterations + 1):
            indices = np.concatenate([rng.choice(events, events_per_batch),
                                      rng.integers(0, len(train), cfg.batch_size - events_per_batch)])
            batch = train.batch(indices)
            frames = to_unit(batch["frames"].reshape(len(indices), -1, *batch["frames"].shape[-2:]))
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                reward_logits, done_logit = head(frames, batch["actions"])
            shift = head.prior_shift  # the loss is on the sampled distribution: undo the shift
            loss = (F.cross_entropy(reward_logits - shift[:3], reward_class(batch["reward"]))
                    + F.binary_cross_entropy_with_logits(done_logit - (shift[4] - shift[3]), batch["done"].float()))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if not math.isfinite(loss.item()):
                raise UsageError(f"reward head training diverged at iteration {iteration}; try a lower --lr")
            record: dict[str, Any] = {"iteration": iteration, "loss": loss.item()}
            if iteration % cfg.eval_every == 0 or iteration == cfg.iterations:
                if len(val_indices):
                    record.update({f"val/{k}": v for k, v in head_metrics(head, val, val_indices, device, cfg.bf16).items()})
                last = record
            if iteration % 50 == 0 or "val/windows" in record:
                metrics_file.write(record)
            if bar is not None:
                bar.update(1)
    finally:
        metrics_file.close()
        if bar is not None:
            bar.close()
    state = dict(state)
    state["reward_head"] = {"config": head_cfg.to_dict(),
                            "weights": {k: v.detach().cpu() for k, v in head.state_dict().items()},
                            "train_config": json.dumps(asdict(cfg), default=str), "source": str(source)}
    save_checkpoint(state, out / "model.pt")
    summary = {"iterations": cfg.iterations, "seconds": round(time.perf_counter() - started, 1),
               "train_windows": len(train), "train_reward_steps": int((rewards != 0).sum()),
               "train_game_overs": int(dones.sum()), "source": str(source), "gantree_version": __version__,
               **{k: v for k, v in last.items() if k.startswith("val/")}}
    atomic_write_json(out / "summary.json", summary)
    return summary
