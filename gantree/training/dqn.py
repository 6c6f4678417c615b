"""Training the DQN agent (Mnih et al. 2015, with Double DQN by default), optionally planning.

Reads top to bottom: the config, then :class:`DQNTrainer` (one agent step, one gradient step,
target updates, evaluation, state for checkpoints), then :func:`train_agent` (run folder,
metrics.jsonl, progress bar, TensorBoard, checkpoints, exact ``--resume``, the exported model.pt).

Units, as in every name here: an *agent step* is one env step (``frameskip`` = 4 emulator
*frames*, so frames = 4 x agent steps); a *gradient step* is one Adam update on one batch.

What the learner sees differs from what is reported, on purpose and only for training targets:
rewards are clipped to their sign and (by default) a lost life counts as terminal. Episodes,
returns and evaluation scores are always raw full games (all lives, unclipped rewards).

With ``--planner tree`` (or ``mcts``) the planner over ``--dynamics`` picks the greedy action of every
training step (epsilon exploration stays), as in the paper's "DQN + tree search" runs; evaluation
uses the same planner.

Resume is exact: checkpoints hold the weights, the target net, Adam, all RNG states, the counters,
the agent's frame history and the training emulator's full state (serialized ALE snapshot), so a
resumed run plays the same game on from the same frame. Only with ``--save-replay`` is the replay
buffer saved too (1M agent steps are 7 GB); without it a resumed run refills the buffer for
``--learning-starts-agent-steps`` steps before learning again, so it is not exact. A run killed
after its last checkpoint but before model.pt / summary.json were written finishes them on resume.

Speed (the project's 2-core machine, ONE thread, Pong, 3,000 agent steps with learning from step
500 and a gradient step every 4): ~200 agent steps/s with bf16, ~120 with fp32 (SB3's DQN: ~75 with
two threads). Before learning starts an agent step (emulator + fp32 acting forward) costs ~1.2 ms;
once it has, each gradient step (~17 ms bf16) dominates, which caps train-every-4 at ~235 agent
steps/s on one core whatever the rest costs.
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
from ..agents import Agent, AgentBatch, build_planner, resolve_dynamics
from ..configs import RESUME_DEFAULTS, RESUME_MUST_MATCH, TrainAgentConfig
from ..cpu_memory import keep_large_allocations
from ..devices import resolve_device
from ..envs import AtariEnv, EnvSettings, env_settings, parse_frame_size
from ..errors import GantreeError, UsageError, require
from ..models.kinds import BUILT_IN_DYNAMICS
from ..models.qnet import QNetConfig, QNetwork
from ..planning.registry import PLANNERS, planner_entry
from ..planning.rule import MAX_DEPTH
from ..playing import evaluate_agent
from ..precision import resolve_bf16
from ..shipped import model_file
from .checkpoint import (
    CheckpointError,
    check_device,
    checkpoint_game,
    flush_denormals,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
    with_run_precision,
)
from .replay import ReplayBuffers, replay_bytes_per_step
from .run import RunLog, RunSpec, StepReport, run_folder, run_training


def resolve_config(cfg: TrainAgentConfig) -> TrainAgentConfig:
    """Check the options; raises ``UsageError`` naming the problem."""
    checks = [
        (cfg.agent_steps >= 1, f"--agent-steps must be positive, got {cfg.agent_steps}"),
        (cfg.buffer_agent_steps >= 16, f"--buffer-agent-steps must be >= 16, got {cfg.buffer_agent_steps}"),
        (cfg.learning_starts_agent_steps >= 1,
         f"--learning-starts-agent-steps must be >= 1, got {cfg.learning_starts_agent_steps}"),
        (cfg.train_every_agent_steps >= 1, f"--train-every-agent-steps must be >= 1, got {cfg.train_every_agent_steps}"),
        (cfg.target_update_every_agent_steps >= 1,
         f"--target-update-every-agent-steps must be >= 1, got {cfg.target_update_every_agent_steps}"),
        (1 <= cfg.batch_size <= 4096, f"--batch-size must be in 1..4096, got {cfg.batch_size}"),
        (cfg.lr > 0 and math.isfinite(cfg.lr), f"--lr must be positive, got {cfg.lr}"),
        (0.0 <= cfg.gamma <= 1.0, f"--gamma must be in [0, 1], got {cfg.gamma}"),
        (0.0 <= cfg.epsilon_end <= 1.0 and 0.0 <= cfg.epsilon_start <= 1.0,
         f"epsilons must be in [0, 1], got start {cfg.epsilon_start}, end {cfg.epsilon_end}"),
        (0.0 <= cfg.epsilon_fraction <= 1.0, f"--epsilon-fraction must be in [0, 1], got {cfg.epsilon_fraction}"),
        (0.0 <= cfg.eval_epsilon <= 1.0, f"--eval-epsilon must be in [0, 1], got {cfg.eval_epsilon}"),
        (isinstance(cfg.n_step, int) and 1 <= cfg.n_step <= 100, f"--n-step must be in 1..100, got {cfg.n_step!r}"),
        (cfg.tie_tolerance >= 0, f"--tie-tolerance must be >= 0, got {cfg.tie_tolerance}"),
        (cfg.max_grad_norm >= 0, f"--max-grad-norm must be >= 0, got {cfg.max_grad_norm}"),
        (cfg.loss in ("huber", "mse"), f"--loss must be huber or mse, got {cfg.loss!r}"),
        (cfg.eval_every_agent_steps >= 0 and cfg.eval_episodes >= 0,
         "--eval-every-agent-steps and --eval-episodes must be >= 0"),
        (cfg.planner in PLANNERS, f"--planner must be one of {', '.join(PLANNERS)}, got {cfg.planner!r}"),
        (not planner_entry(cfg.planner).model_options if cfg.planner in PLANNERS else True,
         f"--planner {cfg.planner} plans over several models, which train-agent has no option for"),
        (cfg.simulations is None or cfg.planner == "mcts", f"--simulations is MCTS's option, not --planner {cfg.planner}'s"),
        (cfg.dynamics in ("copy", None) or cfg.resume or cfg.planner not in PLANNERS or planner_entry(cfg.planner).needs_model,
         f"--dynamics {cfg.dynamics} given without a planner that uses it: pass --planner tree or mcts"),
        (isinstance(cfg.depth, int) and not isinstance(cfg.depth, bool) and 1 <= cfg.depth <= MAX_DEPTH,
         f"--depth must be an integer in 1..{MAX_DEPTH}, got {str(cfg.depth)[:20]} (no planning is --planner none)"),
        (cfg.checkpoint_minutes > 0 and cfg.keep_checkpoints >= 1, "checkpoint options must be positive"),
        (cfg.log_every_agent_steps >= 1, f"--log-every-agent-steps must be >= 1, got {cfg.log_every_agent_steps}"),
        (isinstance(cfg.envs, int) and 1 <= cfg.envs <= 256, f"--envs must be an integer in 1..256, got {cfg.envs!r}"),
        (cfg.buffer_agent_steps // max(cfg.envs, 1) >= 16,
         f"--buffer-agent-steps {cfg.buffer_agent_steps} split over --envs {cfg.envs} leaves under 16 per env"),
    ]
    require(checks)
    check_device(cfg.device)
    if planner_entry(cfg.planner).needs_model and cfg.dynamics not in BUILT_IN_DYNAMICS and not Path(cfg.dynamics).exists():
        raise UsageError(f"--dynamics {cfg.dynamics!r}: not copy, oracle or an existing dynamics checkpoint")
    parse_frame_size(cfg.frame_size)
    return replace(cfg, out=Path(cfg.out), bf16=resolve_bf16(cfg.bf16, cfg.device))


# --------------------------------------------------------------------------------------------
# Env snapshots in a form the safe checkpoint loader accepts
# --------------------------------------------------------------------------------------------


def env_state(env: AtariEnv) -> dict[str, Any]:
    """``env.clone_state()`` as tensors, numbers and strings (the ALE snapshot serialized)."""
    ale_state, steps, observation, raw, generator, last_action = env.clone_state()
    return {
        "ale": torch.frombuffer(bytearray(ale_state.serialize()), dtype=torch.uint8),
        "steps": int(steps),
        "observation": torch.from_numpy(observation.copy()),
        "raw": [torch.from_numpy(buffer.copy()) for buffer in raw],
        "rng": json.dumps(generator),
        "last_action": int(last_action.value),
    }


def restore_env_state(env: AtariEnv, state: dict[str, Any]) -> None:
    import ale_py

    env.restore_state((
        ale_py.ALEState(state["ale"].numpy().tobytes()),
        int(state["steps"]),
        state["observation"].numpy().copy(),
        [buffer.numpy().copy() for buffer in state["raw"]],
        json.loads(state["rng"]),
        ale_py.Action(int(state["last_action"])),
    ))


# --------------------------------------------------------------------------------------------
# The trainer
# --------------------------------------------------------------------------------------------


def check_replay_memory(agent_steps: int, frame_shape: tuple[int, ...]) -> None:
    """Refuse a replay buffer larger than the machine's memory (it would fail hours into a run,
    when the lazily allocated pages fill up)."""
    import os

    needed = agent_steps * replay_bytes_per_step(frame_shape)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return
    if needed > 0.9 * total:
        raise UsageError(
            f"a replay buffer of {agent_steps:,} agent steps of frames {tuple(frame_shape)} needs "
            f"{needed / 1e9:.1f} GB ({replay_bytes_per_step(frame_shape):,} bytes per step) and this machine has "
            f"{total / 1e9:.1f} GB: lower --buffer-agent-steps")


def _adam(params, lr: float) -> torch.optim.Adam:
    # The fused kernel is ~8 ms faster per step than the per-tensor loop on a 1-thread CPU.
    try:
        return torch.optim.Adam(params, lr, fused=True)
    except (RuntimeError, TypeError):  # pragma: no cover - builds without the fused kernel
        return torch.optim.Adam(params, lr)


def clip_grad_norm(parameters, max_norm: float) -> float:
    """``torch.nn.utils.clip_grad_norm_`` with the same result, but no multiply when the norm is
    under ``max_norm`` (torch always scales, by 1.0 then: a full pass over 1.7M gradients)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    norm = float(torch.nn.utils.get_total_norm(grads, foreach=True))
    coefficient = max_norm / (norm + 1e-6)
    if coefficient < 1.0:
        torch._foreach_mul_(grads, coefficient)
    return norm


def initial_weights(path: str | Path, qnet_cfg: QNetConfig, game: str) -> dict[str, torch.Tensor]:
    """The Q-network weights of the agent at ``path``, checked against the run's network and ``game``."""
    if not Path(path).is_file():
        raise UsageError(f"--init-agent: no such file {path}")
    state = load_checkpoint(path, kind="agent")
    theirs = checkpoint_game(state)
    if theirs is not None and theirs != game:
        raise UsageError(f"--init-agent {path}: an agent of {theirs}, this run trains on {game}")
    try:
        saved = QNetConfig(**state["qnet"]["config"])
    except (KeyError, TypeError) as error:
        raise CheckpointError(f"{path}: not an agent checkpoint ({error})") from None
    if saved.to_dict() != qnet_cfg.to_dict():
        raise UsageError(f"--init-agent {path}: its Q-network ({saved.to_dict()}) does not match this run's "
                         f"({qnet_cfg.to_dict()}); use an agent of the same game, frame size and actions")
    return state["weights"]


class DQNTrainer:
    """The nets, optimiser, replay buffer, envs, agents, RNG and counters of one run."""

    def __init__(self, cfg: TrainAgentConfig):
        self.cfg = cfg = resolve_config(cfg)
        self.device = resolve_device(cfg.device)
        self.settings: EnvSettings = env_settings(cfg.game, cfg.protocol, parse_frame_size(cfg.frame_size),
                                                  noop_max=cfg.noop_max)
        flush_denormals()
        keep_large_allocations()
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.qnet_cfg = QNetConfig.for_env(self.settings)
        # channels_last: ~15% faster gradient steps with oneDNN on the AMX CPU (measured), same values.
        self.qnet = QNetwork(self.qnet_cfg).to(self.device, memory_format=torch.channels_last)
        if cfg.init_agent is not None:
            self.qnet.load_state_dict(initial_weights(cfg.init_agent, self.qnet_cfg, self.settings.game))
        self.target = copy.deepcopy(self.qnet).requires_grad_(False).eval()
        if cfg.bf16:  # the target net only ever runs in bf16: keep it there, not cast it every step
            self.target.to(torch.bfloat16)
        self.optimizer = _adam(self.qnet.parameters(), cfg.lr)
        check_replay_memory(cfg.buffer_agent_steps, self.settings.frame_shape)
        self.buffer = ReplayBuffers(cfg.envs, cfg.buffer_agent_steps, self.settings.frame_shape,
                                    self.qnet_cfg.history, self.settings.num_actions)
        self.envs = [AtariEnv(self.settings) for _ in range(cfg.envs)]
        self.env = self.envs[0]
        eval_count = min(cfg.envs, cfg.eval_episodes)
        self.eval_envs = [AtariEnv(self.settings) for _ in range(eval_count)]
        # One generator with one env, so a run plays as before --envs existed; one per env with more.
        rngs = [self.rng] if cfg.envs == 1 else [np.random.default_rng([cfg.seed, 1, i]) for i in range(cfg.envs)]
        # The planner's model: a checkpoint loaded once, for training and evaluation; the oracle, bound to
        # each env by build_planner; none without a planner.
        self.dynamics = None
        if planner_entry(cfg.planner).needs_model:
            self.dynamics = cfg.dynamics if cfg.dynamics == "oracle" else resolve_dynamics(
                cfg.dynamics, None, self.qnet_cfg, self.settings.game, cfg.planner)
            if getattr(self.dynamics, "value_reader", None) is not None:
                # The reader holds a fixed agent's values; the network trained here moves away from them.
                raise UsageError(f"{cfg.dynamics} carries a value reader of a fixed agent; train-agent plans with "
                                 "the network it trains: use the model without a reader")
        self.batch = self._agents(self.envs, rngs)
        self.eval_batch = self._agents(self.eval_envs, None, cfg.eval_epsilon) if eval_count else None
        self.eval_seed = 1_000_003 * (cfg.seed + 1)  # the same evaluation games at every evaluation
        # Counters.
        self.agent_steps = 0
        self.gradient_steps = 0
        self.episodes = 0
        self.evaluations = 0
        self.train_from = cfg.learning_starts_agent_steps
        self.episode_returns = [0.0] * cfg.envs
        self.episode_lengths = [0] * cfg.envs
        self.lives = [0] * cfg.envs
        self.observations: list[np.ndarray | None] = [None] * cfg.envs
        self.epsilon_decay_agent_steps = max(1.0, cfg.epsilon_fraction * cfg.agent_steps)
        self._loss_sum = 0.0
        self._q_sum = 0.0
        self._losses = 0
        self.last_eval: dict[str, Any] = {}

    def _agents(self, envs: list[AtariEnv], rngs, epsilon: float = 0.0) -> AgentBatch:
        """The agents acting in ``envs``: one planner for all (a learned model plans every root in one call),
        or one per env where it plans over that env's emulator (the oracle)."""
        cfg, game = self.cfg, self.settings.game

        def planner(env: AtariEnv):
            if not planner_entry(cfg.planner).needs_model:  # the DQN alone: depth and tau would be refused
                return build_planner(self.qnet, cfg.planner, game=game)
            return build_planner(self.qnet, cfg.planner, cfg.depth, self.dynamics, env, game, cfg.gamma,
                                 cfg.tie_tolerance, simulations=cfg.simulations)

        first = planner(envs[0])
        per_env = len(envs) > 1 and getattr(first.model, "max_roots", None) == 1
        agent = Agent(self.qnet, first, epsilon=epsilon, rng=self.rng, settings=self.settings)
        planners = [first] + [planner(env) for env in envs[1:]] if per_env else None
        return AgentBatch(agent, len(envs), planners, rngs=rngs or [self.rng] * len(envs))

    # --- episodes ---------------------------------------------------------------------------
    def start(self) -> None:
        """A fresh run: reset training env i with the run's seed + i."""
        for index in range(self.cfg.envs):
            self._new_episode(index, seed=self.cfg.seed + index)

    def _new_episode(self, index: int, seed: int | None = None) -> None:
        observation, info = self.envs[index].reset(seed=seed)
        self.observations[index] = observation
        self.lives[index] = info["lives"]
        self.episode_returns[index], self.episode_lengths[index] = 0.0, 0
        self.buffer[index].start_episode(observation)
        self.batch.reset(index)

    def epsilon(self) -> float:
        cfg = self.cfg
        progress = min(1.0, self.agent_steps / self.epsilon_decay_agent_steps)
        return cfg.epsilon_start + progress * (cfg.epsilon_end - cfg.epsilon_start)

    # --- one agent step in every env ---------------------------------------------------------
    def agent_step(self) -> list[dict[str, Any]]:
        """One agent step in each env (in the first ones only where fewer are left to train): the agents
        decide together, then each env steps in order, each agent step followed by the gradient step /
        target update it is due. Returns the records of the episodes that ended."""
        cfg = self.cfg
        active = list(range(max(1, min(cfg.envs, cfg.agent_steps - self.agent_steps))))
        self.batch.epsilon = self.epsilon()
        actions = self.batch.act([self.observations[i] for i in active], active)
        finished = []
        for index, action in zip(active, actions, strict=True):
            observation, reward, terminated, truncated, info = self.envs[index].step(action)
            lives = info["lives"]
            done = terminated or (cfg.end_of_life_terminal and lives < self.lives[index])
            self.lives[index] = lives
            ended = terminated or truncated
            self.buffer[index].add(action, reward, done, observation, episode_end=ended)
            self.agent_steps += 1
            self.episode_returns[index] += reward
            self.episode_lengths[index] += 1
            self.observations[index] = observation
            if ended:
                self.episodes += 1
                finished.append({"episode": self.episodes, "return": self.episode_returns[index],
                                 "length": self.episode_lengths[index], "truncated": bool(truncated),
                                 **({"env": index} if cfg.envs > 1 else {})})
                self._new_episode(index)
            if self.agent_steps >= self.train_from:
                if self.agent_steps % cfg.train_every_agent_steps == 0:
                    self.train_step()
                if self.agent_steps % cfg.target_update_every_agent_steps == 0:
                    self.update_target()
        return finished

    # --- one gradient step ------------------------------------------------------------------
    def train_step(self) -> float:
        cfg, device = self.cfg, self.device
        obs, actions, rewards, steps, next_obs, dones = self.buffer.sample_n_step(cfg.batch_size, cfg.n_step, self.rng)
        actions, rewards, steps, dones = actions.to(device), rewards.to(device), steps.to(device), dones.to(device)
        if cfg.clip_rewards:  # per step, before discounting (rewards past the path's end are 0)
            rewards = torch.sign(rewards)
        if cfg.n_step == 1:
            returns, bootstrap = rewards[:, 0], cfg.gamma
        else:
            discounts = cfg.gamma ** torch.arange(cfg.n_step, device=device, dtype=torch.float32)
            returns, bootstrap = rewards @ discounts, cfg.gamma ** steps.float()
        # One autocast region: the online net's forward with gradients first, so its bf16 weight
        # casts are cached and reused by the no-grad forward on the next states.
        with self.qnet.autocast(cfg.bf16):
            q_all = self.qnet(obs)
            with torch.no_grad():
                next_x = self.qnet.prepare(next_obs)  # once for both nets
                next_target = self.target(next_x)
                if cfg.double_dqn:
                    best = self.qnet(next_x).argmax(1, keepdim=True)
                    next_value = next_target.gather(1, best).squeeze(1)
                else:
                    next_value = next_target.amax(1)
        with torch.no_grad():
            target = returns + bootstrap * (~dones).float() * next_value
        q = q_all.gather(1, actions[:, None]).squeeze(1)
        loss = F.smooth_l1_loss(q, target) if cfg.loss == "huber" else F.mse_loss(q, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.max_grad_norm > 0:
            clip_grad_norm(self.qnet.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        self.gradient_steps += 1
        value = loss.item()
        if not math.isfinite(value):
            raise GantreeError(f"training diverged: non-finite TD loss at agent step {self.agent_steps} "
                               f"(gradient step {self.gradient_steps}); try --no-bf16 or a lower --lr")
        self._loss_sum += value
        self._q_sum += float(q.detach().mean())
        self._losses += 1
        return value

    def update_target(self) -> None:
        self.target.load_state_dict(self.qnet.state_dict())  # casts to bf16 when the target is bf16

    def training_logs(self) -> dict[str, float]:
        """Mean TD loss and Q(s, a) since the last call (empty before learning starts)."""
        if not self._losses:
            return {}
        logs = {"loss": self._loss_sum / self._losses, "q_mean": self._q_sum / self._losses}
        self._loss_sum = self._q_sum = 0.0
        self._losses = 0
        return logs

    # --- evaluation -------------------------------------------------------------------------
    def evaluate(self) -> dict[str, Any]:
        """Full games at ``eval_epsilon`` with raw scores; the same games (seeds) every time."""
        if self.eval_batch is None:
            return {}
        self.evaluations += 1
        return evaluate_agent(self.eval_batch, self.eval_envs, self.cfg.eval_episodes, seed=self.eval_seed)

    # --- state ------------------------------------------------------------------------------
    def state(self, with_replay: bool | None = None) -> dict[str, Any]:
        with_replay = self.cfg.save_replay if with_replay is None else with_replay
        return {
            "kind": "agent",
            "qnet": {"config": self.qnet_cfg.to_dict()},
            "env": self.settings.to_dict(),
            "train_config": json.dumps(asdict(self.cfg), default=str),
            "weights": self.qnet.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "counters": {"agent_steps": self.agent_steps, "gradient_steps": self.gradient_steps,
                         "episodes": self.episodes, "evaluations": self.evaluations, "train_from": self.train_from,
                         "epsilon_decay_agent_steps": self.epsilon_decay_agent_steps},
            # the TD loss and Q summed since the last train record: a resumed run logs what it would have
            "loss_sums": {"loss": self._loss_sum, "q": self._q_sum, "count": self._losses},
            "episode": [{"return": r, "length": n, "lives": lives} for r, n, lives in
                        zip(self.episode_returns, self.episode_lengths, self.lives, strict=True)],
            "rng": rng_state(self.rng),
            "env_rngs": [rng_state(rng) for rng in self.batch.rngs] if self.cfg.envs > 1 else [],
            "env_state": [env_state(env) for env in self.envs],
            "agent_state": self.batch.state(),
            "replay": self.buffer.state_dict() if with_replay else None,
            "gantree_version": __version__,
        }

    def load_state(self, state: dict[str, Any]) -> None:
        self.qnet.load_state_dict(state["weights"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        counters = state["counters"]
        self.agent_steps = counters["agent_steps"]
        self.gradient_steps = counters["gradient_steps"]
        self.episodes = counters["episodes"]
        self.evaluations = counters["evaluations"]
        self.train_from = counters["train_from"]
        # the schedule the run began with, whatever --agent-steps it is resumed to (older checkpoints: the one
        # of the --agent-steps they were saved under)
        saved_total = json.loads(state["train_config"]).get("agent_steps", self.cfg.agent_steps)
        self.epsilon_decay_agent_steps = float(counters.get(
            "epsilon_decay_agent_steps", max(1.0, self.cfg.epsilon_fraction * saved_total)))
        sums = state.get("loss_sums") or {"loss": 0.0, "q": 0.0, "count": 0}  # none in checkpoints before 2026-12-24
        self._loss_sum, self._q_sum, self._losses = float(sums["loss"]), float(sums["q"]), int(sums["count"])
        set_rng_state(state["rng"], self.rng)
        for rng, saved in zip(self.batch.rngs if self.cfg.envs > 1 else [], state.get("env_rngs", []), strict=True):
            set_rng_state(saved, rng)
        episodes, envs, agents = (_as_list(state[key]) for key in ("episode", "env_state", "agent_state"))
        if len(envs) != self.cfg.envs:
            raise UsageError(f"the checkpoint holds {len(envs)} training envs, this run has --envs {self.cfg.envs}")
        for index, (episode, saved_env) in enumerate(zip(episodes, envs, strict=True)):
            self.episode_returns[index], self.episode_lengths[index] = episode["return"], episode["length"]
            self.lives[index] = episode["lives"]
            restore_env_state(self.envs[index], saved_env)
            self.observations[index] = self.envs[index].observation
        self.batch.load_state(agents)
        if state.get("replay") is not None:
            self.buffer.load_state_dict(state["replay"])
        else:
            # No saved experience: the current frames open the buffers, and learning waits until they
            # hold learning-starts agent steps again.
            for index, observation in enumerate(self.observations):
                self.buffer[index].start_episode(observation)
            self.train_from = max(self.train_from, self.agent_steps + self.cfg.learning_starts_agent_steps)


    # --- the run loop's side (gantree.training.run) ------------------------------------------
    writes = True

    @property
    def done(self) -> int:
        return self.agent_steps

    def run_spec(self) -> RunSpec:
        cfg = self.cfg
        ignored = () if planner_entry(cfg.planner).needs_model else ("tie_tolerance",)  # no planner: no change
        return RunSpec(
            out=Path(cfg.out), command="train-agent", kind="agent", config=cfg, unit="agent_steps",
            unit_name="agent step", total=cfg.agent_steps, resume=cfg.resume,
            resume_keys=tuple(k for k in RESUME_MUST_MATCH if k not in ignored),
            resume_defaults=RESUME_DEFAULTS,
            checkpoint_minutes=cfg.checkpoint_minutes, keep_checkpoints=cfg.keep_checkpoints, checkpoint_digits=10,
            progress=cfg.progress, tensorboard=cfg.tensorboard, description=f"train dqn {cfg.game}",
            extra_config={"env_settings": self.settings.to_dict(), "qnet": self.qnet_cfg.to_dict(),
                          "gantree_version": __version__},
            finish_hint="pass a larger --agent-steps to train on",
            input_files=self.planned_model_file(),
            stop_note="" if cfg.save_replay else " (without --save-replay the replay buffer is refilled)")

    def planned_model_file(self) -> dict[str, Path]:
        """The planner's model checkpoint as a run input (none for the DQN alone, copy-last or the oracle)."""
        cfg = self.cfg
        if not planner_entry(cfg.planner).needs_model or cfg.dynamics in BUILT_IN_DYNAMICS:
            return {}
        return {"--dynamics": model_file(cfg.dynamics, "dynamics")}

    def resumed(self, checkpoint: Path) -> str:
        replay = "with its replay buffer" if self.buffer.transitions else (
            f"without a saved replay buffer: refilling it until agent step {self.train_from}")
        return f"resuming {self.cfg.out} from agent step {self.agent_steps} ({checkpoint.name}), {replay}"

    def _stamp(self, event: str, run: RunLog) -> dict[str, Any]:
        return {"event": event, "agent_steps": self.agent_steps, "frames": self.agent_steps * self.settings.frameskip,
                "gradient_steps": self.gradient_steps, "seconds": round(run.seconds(), 3)}

    def step(self, run: RunLog) -> StepReport:
        """One agent step in every env for the run loop: its records, and an evaluation when one is due
        (when the agent steps pass a multiple of the interval)."""
        cfg = self.cfg
        before = self.agent_steps
        finished = self.agent_step()
        steps = self.agent_steps
        report = StepReport()
        for episode in finished:
            run.log({**self._stamp("episode", run), **episode, "epsilon": round(self.epsilon(), 5)})
            last = f"{self.last_eval['score_mean']:.1f}" if self.last_eval else "-"
            report.postfix = {"ret": f"{episode['return']:.0f}", "eval": last}

        def due(every: int) -> bool:
            return every > 0 and steps // every > before // every

        if due(cfg.log_every_agent_steps):
            rate = (steps - run.units_at_start) / max(run.seconds(), 1e-9)
            run.log({**self._stamp("train", run), **self.training_logs(), "epsilon": round(self.epsilon(), 5),
                     "agent_steps_per_second": rate})
        if due(cfg.eval_every_agent_steps) and steps < cfg.agent_steps:
            self.evaluate_and_log(run)
            report.checkpoint = True
        return report

    def evaluate_and_log(self, run: RunLog) -> dict[str, Any]:
        result = self.evaluate()
        if result:
            run.log({**self._stamp("eval", run), "score_mean": result["score_mean"], "score_std": result["score_std"],
                     "scores": result["scores"], "lengths": result["lengths"],
                     # Near-greedy games from no-op starts can replay one another: how many differ.
                     "distinct_games": result.get("distinct_games"),
                     "latency_ms_mean": result["latency_ms"]["mean"], "latency_ms_p95": result["latency_ms"]["p95"]})
            self.last_eval = result
        return result

    def finish(self, run: RunLog, out: Path, seconds: float) -> dict[str, Any]:
        """The final evaluation, model.pt and the summary."""
        final = self.evaluate_and_log(run)
        export_agent(self, out / "model.pt", final)
        planning = planner_entry(self.cfg.planner).needs_model
        return {
            "game": self.settings.game, "protocol": self.settings.protocol, "planner": self.cfg.planner,
            "depth": self.cfg.depth if planning else 0, "dynamics": self.cfg.dynamics if planning else None,
            "agent_steps": self.agent_steps, "frames": self.agent_steps * self.settings.frameskip,
            "gradient_steps": self.gradient_steps, "episodes": self.episodes,
            "seconds_this_run": seconds,
            "agent_steps_per_second_this_run": (self.agent_steps - run.units_at_start) / max(seconds, 1e-9),
            "final_eval": {k: final[k] for k in ("score_mean", "score_std", "scores", "lengths", "episodes", "epsilon")}
            if final else None,
        }


def _as_list(saved) -> list:
    """A checkpoint's per-env entry as a list (checkpoints from before --envs hold one dict)."""
    return saved if isinstance(saved, list) else [saved]


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def train_agent(cfg: TrainAgentConfig) -> dict[str, Any]:
    """Train to ``cfg.agent_steps``; returns the final summary (also written to summary.json)."""
    with run_folder(cfg.out, "train-agent", cfg.resume) as checkpoint:
        trainer = DQNTrainer(with_run_precision(cfg, checkpoint))
        return run_training(trainer, trainer.run_spec(), checkpoint)


def export_agent(trainer: DQNTrainer, path: Path, final_eval: dict[str, Any] | None = None) -> Path:
    """A small inference checkpoint (kind ``agent``): the Q-net config and fp32 weights (6.7 MB for
    Pong at 84x84), the env settings and the training config; loadable by ``load_agent``."""
    state = {
        "kind": "agent",
        "qnet": {"config": trainer.qnet_cfg.to_dict()},
        "env": trainer.settings.to_dict(),
        "train_config": json.dumps(asdict(trainer.cfg), default=str),
        "weights": {key: value.detach().cpu() for key, value in trainer.qnet.state_dict().items()},
        "agent_steps": trainer.agent_steps,
        "frames": trainer.agent_steps * trainer.settings.frameskip,
        "gradient_steps": trainer.gradient_steps,
        "final_eval": json.dumps({k: v for k, v in (final_eval or {}).items()}),
        "gantree_version": __version__,
    }
    return save_checkpoint(state, path)
