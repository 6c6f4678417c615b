"""Training a value reader: the agent's Q-network distilled to read a dynamics model's predicted frames.

``gantree train-value-reader --agent DQN --dynamics MODEL.pt --data DIR --out RUN`` writes ``RUN/model.pt``:
the dynamics checkpoint with a Q-network (``value_reader``) that planners use at the nodes the model
made, while the agent's own Q-network still scores the real root (:class:`~gantree.planning.tree.SearchInputs`).
The seed paper names the reason: "our value function being unable to interpret the noisy output of our
action-conditional prediction"; a reader trained on the model's output is the joint-training cure it
proposes, with the model frozen.

Each iteration takes a batch of real windows (history x_{t-3..t}, the true actions, the next frames),
predicts h = 1 + iteration % horizon frames open loop, and fits the reader (started as a copy of the
agent's net) so that

    loss = MSE(Q_reader(stack ending in the h predicted frames), Q_agent(real stack at t + h))
         + real_weight * MSE(Q_reader(real stack at t + h), Q_agent(real stack at t + h)),

all actions' values, the agent frozen. The second term keeps the reader the agent on real frames. On a
counterfactual dataset (``collect --counterfactual``: every action's true next frame at every step),
``sibling_weight`` adds the loss on what a depth-1 tree compares, the differences between actions: with
V(s) = max_b Q(s, b), x̂_a the model's next frame for action a and x_a the true one,

    + sibling_weight * mean_a ((V_reader(x̂_a) - mean_a' V_reader(x̂_a')) - (V_agent(x_a) - mean_a' V_agent(x_a')))^2,

a sibling that ends the game worth 0. Validation then also reports how often the reader and the agent pick,
from the predicted siblings, the action whose true sibling the agent values most. The
source's planning defaults (a ``planning.pt``'s fitted w and tau) are dropped: they were fitted without
the reader; fit them again with ``gantree eval-planner --export``. Units:
an *iteration* is one Adam step on one batch; validation reports the mean |Q error| on predicted stacks
of the reader and of the agent itself (what the reader gained), and the reader's drift on real stacks.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .. import __version__
from ..agents import qnet_from_state
from ..configs import TrainValueReaderConfig
from ..cpu_memory import keep_large_allocations
from ..data.episodes import open_dataset
from ..devices import resolve_device
from ..errors import GantreeError, UsageError, require
from ..files import file_digest
from ..models.dynamics import open_loop_rollout
from ..models.learned import load_dynamics
from ..shipped import model_file, resolve_model_path
from .checkpoint import (
    OneNetworkState,
    checkpoint_game,
    flush_denormals,
    load_checkpoint,
    save_checkpoint,
)
from .run import RunLog, RunSpec, StepReport, run_folder, run_training

RESUME_MUST_MATCH = ("agent", "dynamics", "data", "batch_size", "horizon", "real_weight", "sibling_weight", "lr", "seed")
"""train-value-reader's options that change what a run computes: a resumed run must have the same ones."""


def train_value_reader(cfg: TrainValueReaderConfig) -> dict[str, Any]:
    """Train the reader to ``cfg.iterations``; writes ``cfg.out/model.pt`` (the dynamics checkpoint plus
    the reader) and returns the summary (also summary.json)."""
    with run_folder(cfg.out, "train-value-reader", cfg.resume) as checkpoint:
        trainer = ReaderTrainer(cfg)
        return run_training(trainer, trainer.run_spec(), checkpoint)


def stacks(windows_batch: dict[str, torch.Tensor], predicted: torch.Tensor, q_history: int
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """(real, predicted) stacks of ``q_history`` frames ending h steps after the history, for the
    h = predicted.shape[1] predicted frames uint8 [B, h, ...]."""
    h = predicted.shape[1]
    frames = windows_batch["frames"]
    future = windows_batch["next_frames"] if "next_frames" in windows_batch else windows_batch["next_frame"][:, None]
    real = torch.cat([frames, future[:, :h]], dim=1)[:, -q_history:]
    model = torch.cat([frames, predicted], dim=1)[:, -q_history:]
    return real, model


def rollout_actions(windows_batch: dict[str, torch.Tensor], steps: int) -> torch.Tensor:
    """The actions of an open-loop rollout of ``steps`` steps: a_{t-j+1..t}, then the true ones after a_t."""
    actions = windows_batch["actions"]
    if steps > 1:
        actions = torch.cat([actions, windows_batch["future_actions"][:, : steps - 1]], dim=1)
    return actions


def sibling_stacks(windows_batch: dict[str, torch.Tensor], predicted: torch.Tensor, q_history: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(real, predicted) stacks [B, A, q_history, *frame] ending in each action's next frame, from the true
    ``sibling_frames`` and the model's ``predicted`` [B, A, *frame]."""
    history = windows_batch["frames"][:, None, 1 - q_history:] if q_history > 1 else windows_batch["frames"][:, None, :0]
    history = history.expand(-1, predicted.shape[1], *history.shape[2:])
    real = torch.cat([history, windows_batch["sibling_frames"][:, :, None]], dim=2)
    model = torch.cat([history, predicted[:, :, None]], dim=2)
    return real, model


def sibling_predictions(model, windows_batch: dict[str, torch.Tensor], num_actions: int) -> torch.Tensor:
    """The model's next frame [B, A, *frame] for every action from each window's real history."""
    frames, actions = windows_batch["frames"], windows_batch["actions"]
    batch = frames.shape[0]
    frames = frames.repeat_interleave(num_actions, dim=0)
    actions = actions.repeat_interleave(num_actions, dim=0).clone()
    if actions.shape[1]:
        actions[:, -1] = torch.arange(num_actions).repeat(batch)
    predicted = open_loop_rollout(model, frames, actions, 1)
    return predicted.reshape(batch, num_actions, *predicted.shape[2:])


def centred_values(qnet, stacks_: torch.Tensor, dones: torch.Tensor) -> torch.Tensor:
    """max_b Q of stacks [B, A, n, *frame] as [B, A], 0 where the sibling ended the game, centred over A."""
    batch, count = stacks_.shape[:2]
    values = qnet(stacks_.flatten(0, 1)).float().amax(1).reshape(batch, count) * (~dones).float()
    return values - values.mean(1, keepdim=True)


class ReaderTrainer(OneNetworkState):
    """The reader, the frozen agent and model, the windows and the RNG of one run (driven by the run loop)."""

    state_kind = "value-reader-training"
    network_key = "reader"

    writes = True

    def __init__(self, cfg: TrainValueReaderConfig):
        require([
            (cfg.iterations >= 1, f"--iterations must be >= 1, got {cfg.iterations}"),
            (cfg.batch_size >= 2, f"--batch-size must be >= 2, got {cfg.batch_size}"),
            (cfg.horizon >= 1, f"--horizon must be >= 1, got {cfg.horizon}"),
            (cfg.real_weight >= 0 and math.isfinite(cfg.real_weight), f"--real-weight must be >= 0, got {cfg.real_weight}"),
            (cfg.sibling_weight >= 0 and math.isfinite(cfg.sibling_weight),
             f"--sibling-weight must be >= 0, got {cfg.sibling_weight}"),
            (cfg.lr > 0 and math.isfinite(cfg.lr), f"--lr must be positive, got {cfg.lr}"),
            (cfg.eval_every >= 1 and cfg.eval_windows >= 1, "--eval-every and --eval-windows must be >= 1"),
        ])
        self.cfg = cfg = replace(cfg, out=Path(cfg.out))
        self.device = resolve_device(cfg.device)
        self.agent_file = model_file(cfg.agent, "agent")  # a path or a shipped name
        agent_state = load_checkpoint(self.agent_file, kind="agent")
        self.agent = qnet_from_state(agent_state, self.agent_file).to(self.device)
        self.agent.requires_grad_(False)
        source = resolve_model_path(cfg.dynamics, "dynamics")
        self.source = source / "model.pt" if source.is_dir() else source
        self.model = load_dynamics(self.source, device=self.device)
        if self.model.value_reader is not None:
            raise UsageError(f"{self.source} already carries a value reader: train from the model without one")
        qcfg = self.agent.cfg
        if tuple(self.model.frame_shape) != tuple(qcfg.frame_shape) or self.model.num_actions != qcfg.num_actions:
            raise UsageError(f"the model {self.source} works on frames {tuple(self.model.frame_shape)} with "
                             f"{self.model.num_actions} actions, the agent {self.agent_file} on "
                             f"{tuple(qcfg.frame_shape)} with {qcfg.num_actions}")
        dataset = open_dataset(cfg.data)
        self.dataset_episodes = len(dataset)
        games = {"agent": checkpoint_game(agent_state), "model": self.model.game, "data": dataset.game}
        if len({game for game in games.values() if game is not None}) > 1:
            raise UsageError("the agent, the model and the data must be of one game, got "
                             + ", ".join(f"{what} {game}" for what, game in games.items()))
        if tuple(dataset.frame_shape) != tuple(qcfg.frame_shape) or dataset.num_actions != qcfg.num_actions:
            raise UsageError(f"{cfg.data} holds frames {tuple(dataset.frame_shape)} with {dataset.num_actions} "
                             f"actions, the agent takes {tuple(qcfg.frame_shape)} with {qcfg.num_actions}")
        if cfg.sibling_weight > 0 and not dataset.counterfactual:
            raise UsageError(f"--sibling-weight needs every action's next frame: {cfg.data} was not collected "
                             f"with --counterfactual")
        self.siblings = dataset.counterfactual
        self.sibling_steps = dataset.sibling_steps
        flush_denormals()
        keep_large_allocations()
        self.rng = np.random.default_rng(cfg.seed)
        options = dict(history=max(self.model.history, qcfg.history), action_history=self.model.action_history,
                       horizon=cfg.horizon, siblings=self.siblings)
        self.train, self.val = dataset.windows("train", **options), dataset.windows("val", **options)
        if len(self.train) == 0:
            raise UsageError(f"{cfg.data} has no training windows of {cfg.horizon} steps")
        self.val_index = (np.linspace(0, len(self.val) - 1, min(cfg.eval_windows, len(self.val))).astype(np.int64)
                          if len(self.val) else np.zeros(0, np.int64))
        self.reader = copy.deepcopy(self.agent).train()
        self.reader.requires_grad_(True)
        self.optimizer = torch.optim.Adam(self.reader.parameters(), cfg.lr)
        self.iteration = 0
        self.last: dict[str, Any] = {}

    @property
    def done(self) -> int:
        return self.iteration

    def run_spec(self) -> RunSpec:
        cfg = self.cfg
        return RunSpec(out=cfg.out, command="train-value-reader", kind="value-reader-training", config=cfg,
                       unit="iteration", unit_name="iteration", total=cfg.iterations, resume=cfg.resume,
                       resume_keys=RESUME_MUST_MATCH, resume_defaults={"sibling_weight": 0.0}, checkpoint_minutes=cfg.checkpoint_minutes, keep_checkpoints=2,
                       checkpoint_digits=8, progress=cfg.progress, tensorboard=cfg.tensorboard,
                       description="train value reader",
                       extra_config={"qnet": self.agent.cfg.to_dict(), "source": str(self.source),
                                     "agent_sha1": file_digest(self.agent_file), "gantree_version": __version__},
                       finish_hint="pass a larger --iterations to train on",
                       input_files={"--agent": self.agent_file, "--dynamics": self.source})

    def start(self) -> None:
        pass

    def resumed(self, checkpoint: Path) -> str:
        return f"resuming {self.cfg.out} from iteration {self.iteration} ({checkpoint.name})"

    def targets(self, batch: dict[str, torch.Tensor], steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(real stacks, predicted stacks, the agent's Q on the real ones) of a batch, ``steps`` model steps."""
        with torch.no_grad():
            predicted = open_loop_rollout(self.model, batch["frames"], rollout_actions(batch, steps), steps)
            real, model = stacks(batch, predicted, self.agent.cfg.history)
            target = self.agent(real.to(self.device)).float()
        return real.to(self.device), model.to(self.device), target

    def step(self, run: RunLog) -> StepReport:
        """One Adam step on a batch of stacks ending in 1 + iteration % horizon predicted frames."""
        cfg = self.cfg
        steps = 1 + self.iteration % cfg.horizon
        batch = self.train.batch(self.rng.integers(0, len(self.train), cfg.batch_size))
        real, model, target = self.targets(batch, steps)
        model_loss = F.mse_loss(self.reader(model).float(), target)
        real_loss = F.mse_loss(self.reader(real).float(), target)
        loss = model_loss + cfg.real_weight * real_loss
        sibling_loss = None
        if cfg.sibling_weight > 0:
            sibling_loss = self.sibling_loss(batch)
            loss = loss + cfg.sibling_weight * sibling_loss
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if not math.isfinite(loss.item()):
            raise GantreeError(f"training diverged: non-finite loss at iteration {self.iteration + 1}; try a lower --lr")
        self.iteration += 1
        record: dict[str, Any] = {"iteration": self.iteration, "loss": loss.item(), "loss/predicted": model_loss.item(),
                                  "loss/real": real_loss.item()}
        if sibling_loss is not None:
            record["loss/sibling"] = sibling_loss.item()
        report = StepReport()
        if self.iteration % cfg.eval_every == 0 or self.iteration == cfg.iterations:
            record.update({f"val/{k}": v for k, v in self.validate().items()})
            self.last = record
            report.checkpoint = True
            if "val/reader_error_h1" in record:
                report.postfix = {"reader": f"{record['val/reader_error_h1']:.4f}",
                                  "agent": f"{record['val/agent_error_h1']:.4f}"}
        if self.iteration % 50 == 0 or report.checkpoint:
            run.log(record)
        return report

    def sibling_targets(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(the model's sibling stacks [B, A, n, *frame], the agent's centred values of the true siblings [B, A])."""
        with torch.no_grad():
            predicted = sibling_predictions(self.model, batch, self.agent.cfg.num_actions)
            real, model = sibling_stacks(batch, predicted, self.agent.cfg.history)
            dones = batch["sibling_dones"].to(self.device)
            target = centred_values(self.agent, real.to(self.device), dones)
        return model.to(self.device), target

    def sibling_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        model, target = self.sibling_targets(batch)
        return F.mse_loss(centred_values(self.reader, model, batch["sibling_dones"].to(self.device)), target)

    @torch.no_grad()
    def validate_siblings(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per window: |centred value error| over the actions of the reader and of the agent on predicted
        siblings, and whether each picks the action whose true sibling the agent values most (windows where
        the true values differ by more than 0.01 only: elsewhere every action is as good)."""
        model, target = self.sibling_targets(batch)
        dones = batch["sibling_dones"].to(self.device)
        reader, agent = centred_values(self.reader, model, dones), centred_values(self.agent, model, dones)
        decisive = (target.amax(1) - target.amin(1)) > 0.01
        best = target.argmax(1)
        return {"reader_sibling_error": (reader - target).abs().mean(1), "agent_sibling_error": (agent - target).abs().mean(1),
                "sibling_decisive": decisive.float(),
                "reader_sibling_pick": ((reader.argmax(1) == best) & decisive).float(),
                "agent_sibling_pick": ((agent.argmax(1) == best) & decisive).float()}

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """On the fixed validation windows, per model steps h: mean |Q - Q_agent(real)| over all actions of
        the reader and of the agent on predicted stacks, the reader's on real ones, and how often each
        picks the agent's real-stack action from the predicted stack."""
        if not len(self.val_index):
            return {}
        self.reader.eval()
        sums: dict[str, float] = {}
        for start in range(0, len(self.val_index), 128):
            batch = self.val.batch(self.val_index[start : start + 128])
            for steps in sorted({1, self.cfg.horizon}):
                real, model, target = self.targets(batch, steps)
                reader_q, agent_q = self.reader(model).float(), self.agent(model).float()
                best = target.argmax(1)
                figures = {f"reader_error_h{steps}": (reader_q - target).abs().mean(1),
                           f"agent_error_h{steps}": (agent_q - target).abs().mean(1),
                           f"reader_real_drift_h{steps}": (self.reader(real).float() - target).abs().mean(1),
                           f"reader_action_h{steps}": (reader_q.argmax(1) == best).float(),
                           f"agent_action_h{steps}": (agent_q.argmax(1) == best).float()}
                for name, values in figures.items():
                    sums[name] = sums.get(name, 0.0) + float(values.sum())
            if self.siblings:
                for name, values in self.validate_siblings(batch).items():
                    sums[name] = sums.get(name, 0.0) + float(values.sum())
        self.reader.train()
        figures = {name: total / len(self.val_index) for name, total in sums.items()}
        if self.siblings and figures["sibling_decisive"] > 0:  # picks as shares of the decisive windows
            for who in ("reader", "agent"):
                figures[f"{who}_sibling_pick"] /= figures["sibling_decisive"]
        return figures

    def network(self) -> torch.nn.Module:
        return self.reader

    def finish(self, run: RunLog, out: Path, seconds: float) -> dict[str, Any]:
        """model.pt: the dynamics checkpoint with the reader added; the summary."""
        state = dict(load_checkpoint(self.source, kind="dynamics"))
        state.pop("planning", None)  # a decision rule fitted without the reader does not hold with it
        info = {"agent": str(self.agent_file), "agent_sha1": file_digest(self.agent_file), "source": str(self.source),
                "horizon": self.cfg.horizon, "iterations": self.iteration, "sibling_weight": self.cfg.sibling_weight,
                "data_sibling_steps": self.sibling_steps,
                "train_config": json.dumps(asdict(self.cfg), default=str)}
        state["value_reader"] = {"config": self.agent.cfg.to_dict(), "info": info,
                                 "weights": {k: v.detach().cpu() for k, v in self.reader.state_dict().items()}}
        save_checkpoint(state, out / "model.pt")
        return {"iterations": self.iteration, "seconds_this_run": round(seconds, 1), "train_windows": len(self.train),
                "source": str(self.source), "agent": str(self.cfg.agent), "gantree_version": __version__,
                "data_sibling_steps": self.sibling_steps,
                **{k: v for k, v in self.last.items() if k.startswith("val/")}}
