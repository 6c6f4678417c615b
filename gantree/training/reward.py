"""Training the reward and termination head (:mod:`gantree.models.reward`) for a dynamics checkpoint.

``gantree train-reward --data DIR --dynamics MODEL.pt --out RUN`` trains a head on the dataset's
rewards and game overs and writes ``RUN/model.pt``: the dynamics checkpoint with the head added, which
``load_dynamics`` returns as a model whose ``step`` also predicts the reward sign and game over, so the
tree planner adds path rewards (``value_mode="return"``).

The head sees what the generator sees (its i frames and j actions), so it is trained on windows of
the same shape. Reward and game-over steps are rare, so a quarter of every batch is drawn from them;
the head's ``prior_shift`` undoes that over-sampling at prediction time (module docstring of
:mod:`gantree.models.reward`). Units: an *iteration* is one Adam step on one batch of windows. A run
takes ~15 minutes on one CPU core; it is a run like train-model's (checkpoints, ``--resume``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .. import __version__
from ..configs import TrainRewardConfig
from ..cpu_memory import keep_large_allocations
from ..data.episodes import open_dataset
from ..devices import resolve_device
from ..errors import GantreeError, UsageError, require
from ..models.dynamics import to_unit
from ..models.reward import REWARD_CLASSES, RewardHead, RewardHeadConfig, reward_class
from ..precision import resolve_bf16
from .checkpoint import (
    OneNetworkState,
    checkpoint_game,
    flush_denormals,
    load_checkpoint,
    save_checkpoint,
    with_run_precision,
)
from .run import RunLog, RunSpec, StepReport, run_folder, run_training

EVENT_FRACTION = 0.25
"""Share of each batch drawn from steps with a reward or a game over."""


def _sign_counts(rewards: np.ndarray) -> np.ndarray:
    return np.array([(np.sign(rewards) == value).sum() for value in REWARD_CLASSES], dtype=np.float64)


def prior_shift(rewards: np.ndarray, dones: np.ndarray, events: np.ndarray,
                event_fraction: float = EVENT_FRACTION) -> torch.Tensor:
    """log(true class frequency / sampled class frequency) for the 3 reward classes and (not done, done),
    for batches with ``event_fraction`` of their windows drawn from ``events`` and the rest uniformly."""
    def shift(true_counts: np.ndarray, event_counts: np.ndarray) -> np.ndarray:
        true = (true_counts + 0.5) / (true_counts + 0.5).sum()
        event = event_counts / max(event_counts.sum(), 1.0)
        return np.log(true) - np.log((1 - event_fraction) * true + event_fraction * event)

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


RESUME_MUST_MATCH = ("data", "dynamics", "batch_size", "lr", "seed", "bf16")
"""train-reward's options that change what a run computes: a resumed run must have the same ones."""


def train_reward(cfg: TrainRewardConfig) -> dict[str, Any]:
    """Train the head to ``cfg.iterations``; writes ``cfg.out/model.pt`` (the dynamics checkpoint plus the
    head) and returns the summary (also summary.json)."""
    with run_folder(cfg.out, "train-reward", cfg.resume) as checkpoint:
        trainer = RewardTrainer(with_run_precision(cfg, checkpoint))
        return run_training(trainer, trainer.run_spec(), checkpoint)


class RewardTrainer(OneNetworkState):
    """The head, its optimiser, the windows and the RNG of one train-reward run (driven by the run loop)."""

    state_kind = "reward-training"
    network_key = "head"

    writes = True

    def __init__(self, cfg: TrainRewardConfig):
        require([
            (cfg.iterations >= 1, f"--iterations must be >= 1, got {cfg.iterations}"),
            (cfg.batch_size >= 4, f"--batch-size must be >= 4, got {cfg.batch_size}"),
            (cfg.lr > 0 and math.isfinite(cfg.lr), f"--lr must be positive, got {cfg.lr}"),
            (cfg.eval_every >= 1, f"--eval-every must be >= 1, got {cfg.eval_every}"),
        ])
        self.cfg = cfg = replace(cfg, out=Path(cfg.out), bf16=resolve_bf16(cfg.bf16, cfg.device))
        self.device = resolve_device(cfg.device)
        self.source = Path(cfg.dynamics) / "model.pt" if Path(cfg.dynamics).is_dir() else Path(cfg.dynamics)
        self.dynamics_state = load_checkpoint(self.source, kind="dynamics")
        generator = self.dynamics_state["model"]["generator"]
        dataset = open_dataset(cfg.data)
        self.dataset_episodes = len(dataset)
        frame_shape = tuple(dataset.frame_shape)
        model_shape = (generator["frame_height"], generator["frame_width"])
        if frame_shape[-2:] != model_shape or (len(frame_shape) == 3) != (generator.get("channels", 1) > 1):
            raise UsageError(f"{cfg.data} holds frames {frame_shape}, the model {self.source} takes {model_shape} "
                             f"with {generator.get('channels', 1)} channel(s)")
        if dataset.num_actions != generator["num_actions"]:
            raise UsageError(f"{cfg.data} has {dataset.num_actions} actions, the model {self.source} "
                             f"{generator['num_actions']}")
        trained_on = checkpoint_game(self.dynamics_state)
        if trained_on is not None and dataset.game is not None and trained_on != dataset.game:
            raise UsageError(f"the model {self.source} was trained on {trained_on}, {cfg.data} is {dataset.game}")
        flush_denormals()
        keep_large_allocations()
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.head_cfg = RewardHeadConfig(num_actions=generator["num_actions"], frame_height=model_shape[0],
                                         frame_width=model_shape[1], channels=generator.get("channels", 1),
                                         history=generator["history"], action_history=generator["action_history"])
        self.head = RewardHead(self.head_cfg).to(self.device)
        options = dict(history=self.head_cfg.history, action_history=max(self.head_cfg.action_history, 1))
        self.train, self.val = dataset.windows("train", **options), dataset.windows("val", **options)
        if len(self.train) == 0:
            raise UsageError(f"{cfg.data} has no training windows")
        self.rewards = self.train.rewards[self.train.positions]
        self.dones = self.train.dones[self.train.positions]
        self.events = np.flatnonzero((self.rewards != 0) | self.dones)
        if len(self.events) == 0:
            raise UsageError(f"{cfg.data}: the training episodes hold no reward and no game over to learn from")
        self.events_per_batch = max(1, round(EVENT_FRACTION * cfg.batch_size))
        # The share a batch really has (1 of 6 is not a quarter): the correction undoes that share.
        self.head.prior_shift.copy_(prior_shift(self.rewards, self.dones, self.events,
                                                self.events_per_batch / cfg.batch_size))
        self.optimizer = torch.optim.Adam(self.head.parameters(), cfg.lr)
        self.iteration = 0
        self.last: dict[str, Any] = {}

    @property
    def done(self) -> int:
        return self.iteration

    def run_spec(self) -> RunSpec:
        cfg = self.cfg
        return RunSpec(out=cfg.out, command="train-reward", kind="reward-training", config=cfg, unit="iteration",
                       unit_name="iteration", total=cfg.iterations, resume=cfg.resume, resume_keys=RESUME_MUST_MATCH,
                       checkpoint_minutes=cfg.checkpoint_minutes, keep_checkpoints=2, checkpoint_digits=8,
                       progress=cfg.progress, tensorboard=cfg.tensorboard, description="train reward head",
                       extra_config={"head": self.head_cfg.to_dict(), "source": str(self.source),
                                     "gantree_version": __version__},
                       finish_hint="pass a larger --iterations to train on", input_files={"--dynamics": self.source})

    def start(self) -> None:
        pass

    def resumed(self, checkpoint: Path) -> str:
        return f"resuming {self.cfg.out} from iteration {self.iteration} ({checkpoint.name})"

    def step(self, run: RunLog) -> StepReport:
        """One Adam step on a batch a quarter of which has a reward or a game over."""
        cfg, device, head = self.cfg, self.device, self.head
        indices = np.concatenate([self.rng.choice(self.events, self.events_per_batch),
                                  self.rng.integers(0, len(self.train), cfg.batch_size - self.events_per_batch)])
        batch = self.train.batch(indices)
        frames = to_unit(batch["frames"].reshape(len(indices), -1, *batch["frames"].shape[-2:])).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            reward_logits, done_logit = head(frames, batch["actions"].to(device))
        shift = head.prior_shift  # the loss is on the sampled distribution: undo the shift
        loss = (F.cross_entropy(reward_logits - shift[:3], reward_class(batch["reward"]).to(device))
                + F.binary_cross_entropy_with_logits(done_logit - (shift[4] - shift[3]), batch["done"].float().to(device)))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if not math.isfinite(loss.item()):
            raise GantreeError(f"training diverged: non-finite loss at iteration {self.iteration + 1}; "
                               "try a lower --lr")
        self.iteration += 1
        record: dict[str, Any] = {"iteration": self.iteration, "loss": loss.item()}
        report = StepReport()
        if self.iteration % cfg.eval_every == 0 or self.iteration == cfg.iterations:
            record.update({f"val/{k}": v for k, v in self.validate().items()})
            self.last = record
            report.checkpoint = True
        if self.iteration % 50 == 0 or report.checkpoint:
            run.log(record)
        return report

    def validate(self) -> dict[str, float]:
        if len(self.val) == 0:
            return {}
        return head_metrics(self.head, self.val, np.arange(len(self.val)), self.device, self.cfg.bf16)

    def network(self) -> torch.nn.Module:
        return self.head

    def finish(self, run: RunLog, out: Path, seconds: float) -> dict[str, Any]:
        """model.pt: the dynamics checkpoint with the head added; the summary."""
        state = dict(self.dynamics_state)
        # a decision rule fitted on the model's Q-valued leaves does not hold once rewards enter the backup
        state.pop("planning", None)
        state["reward_head"] = {"config": self.head_cfg.to_dict(),
                                "weights": {k: v.detach().cpu() for k, v in self.head.state_dict().items()},
                                "train_config": json.dumps(asdict(self.cfg), default=str), "source": str(self.source)}
        save_checkpoint(state, out / "model.pt")
        return {"iterations": self.iteration, "seconds_this_run": round(seconds, 1), "train_windows": len(self.train),
                "train_reward_steps": int((self.rewards != 0).sum()), "train_game_overs": int(self.dones.sum()),
                "source": str(self.source), "gantree_version": __version__,
                **{k: v for k, v in self.last.items() if k.startswith("val/")}}
