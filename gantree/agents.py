"""Agents: a trained Q-network, alone or with a planner over a dynamics model.

``load_agent(path, planner=None | "tree" | "mcts", depth=1, dynamics=...)`` gives an :class:`Agent` any
Gymnasium loop can drive::

    env = gantree.make_env("pong")
    agent = gantree.load_agent("runs/pong-dqn/model.pt", planner="tree", dynamics="copy")
    observation, info = env.reset(seed=0)
    agent.reset()
    while True:
        observation, reward, terminated, truncated, info = env.step(agent.act(observation))
        if terminated or truncated:
            break

The agent keeps its own frame and action history: ``act(observation)`` / ``plan(observation)``
take the env's newest observation (one frame, as the env returns it), append it, decide, and
remember the action they return as the one taken. ``reset()`` starts a new episode: the first
observation after it fills the whole frame history (the Q-network's stack repeats it, as the replay
buffer's stacks do at an episode start) and the past actions are NOOP (action 0).

Without a planner, ``plan`` returns the DQN's greedy action with ``root_values`` = the Q-values.
Planners come by name from :data:`gantree.planning.registry.PLANNERS`: with ``planner="tree"``, the
:class:`~gantree.planning.tree.TreePlanner` expands every action to ``depth`` with the dynamics model and
scores leaves with the Q-network (Algorithm 1 of the paper); with ``planner="mcts"``, the
:class:`~gantree.planning.mcts.MCTSPlanner` runs ``simulations=N`` pUCT simulations to at most ``depth``
steps (``load_agent(..., planner="mcts", dynamics="oracle", env=env, simulations=64)``). Options of a
planner's own (``simulations``, ``c_puct``, ``temperature``, ...) are keyword arguments of
:func:`load_agent` and :func:`build_planner`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
import time
from collections.abc import Callable
from concurrent import futures
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoints import CheckpointError, load_checkpoint
from .configs import EvaluateConfig
from .devices import resolve_device
from .envs import AtariEnv, EnvSettings, resolve_protocol
from .errors import UsageError
from .files import atomic_write_json, atomic_write_text
from .models.dynamics import Dynamics
from .models.qnet import QNetConfig, QNetwork
from .planning.greedy import GreedyPlanner
from .planning.planner import Plan, Planner, PlannerRequest
from .planning.registry import PLANNERS, planner_entry
from .planning.rule import DEFAULT_TIE_TOLERANCE, PLANNING_DEFAULTS, check_depth, planning_settings
from .processes import die_with_parent
from .progress import GameProgress
from .shipped import resolve_model_path, shipped_path
from .video import VideoWriter

__all__ = ["PLANNERS", "PLANNING_DEFAULTS", "Agent", "build_planner", "evaluate_agent", "load_agent",
           "planning_settings", "resolve_dynamics"]


class Agent:
    """A Q-network agent, optionally planning (see the module docstring).

    Args:
        qnet: the Q-network.
        planner: a :class:`~gantree.planning.planner.Planner` whose ``q_values`` is this net's, or ``None``
            for the greedy DQN (then ``planner`` is the registry's ``none``, the DQN alone).
        epsilon: probability that ``act`` takes a uniformly random action instead (0 by default, so
            ``act(obs) == plan(obs).action``; evaluation protocols use ~0.001).
        rng: the generator of those random actions.
        settings: the env settings the net was trained on (for checks and records), if known.
    """

    def __init__(self, qnet: QNetwork, planner: Planner | None = None, epsilon: float = 0.0,
                 rng: np.random.Generator | None = None, settings: EnvSettings | None = None):
        if not 0.0 <= epsilon <= 1.0:
            raise UsageError(f"epsilon must be in [0, 1], got {epsilon}")
        self.qnet = qnet
        self.planner = planner or GreedyPlanner(qnet.q_values, qnet.cfg.num_actions, qnet.cfg.history)
        self.epsilon = float(epsilon)
        self.rng = rng if rng is not None else np.random.default_rng()
        self.settings = settings
        self.num_actions = qnet.cfg.num_actions
        self.frame_shape = qnet.cfg.frame_shape
        self.history = qnet.cfg.history
        self.frames_kept = max(self.planner.frames_kept, self.history)
        self.actions_kept = self.planner.actions_kept
        self._frames = np.zeros((self.frames_kept, *self.frame_shape), np.uint8)
        self._actions = np.zeros(self.actions_kept, np.int64)
        self._started = False
        self.last_plan: Plan | None = None
        """The plan behind the last action ``act`` or ``plan`` returned (``None`` after a random one)."""

    def __repr__(self) -> str:
        if self.planner.model is not None:
            settings = self.planner.settings()
            what = (f"{self.planner.describe()} over {self.planner.model.name}, blend {settings['blend']:g}, "
                    f"ties within {settings['tie_tolerance']:g}")
        else:
            what = "greedy"
        game = f" {self.settings.game}" if self.settings else ""
        return f"<gantree Agent{game} {what}, epsilon {self.epsilon}>"

    @property
    def model_name(self) -> str:
        """``none`` without a planner, else the planner model's name (``copy``, ``oracle``, ``gan``...)."""
        return self.planner.model.name if self.planner.model is not None else "none"

    # --- history ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Start a new episode: the next observation fills the whole frame history."""
        self._started = False
        self._actions[:] = 0

    def _observe(self, observation) -> None:
        observation = np.asarray(observation)
        if observation.shape != self.frame_shape or observation.dtype != np.uint8:
            raise UsageError(f"the agent takes the env's uint8 observations {self.frame_shape}, got "
                             f"{observation.dtype} {observation.shape}")
        if not self._started:
            self._frames[:] = observation
            self._started = True
        else:
            self._frames[:-1] = self._frames[1:]
            self._frames[-1] = observation

    def _taken(self, action: int) -> None:
        if self.actions_kept:
            self._actions[:-1] = self._actions[1:]
            self._actions[-1] = action

    # --- deciding -----------------------------------------------------------------------------
    def plan(self, observation) -> Plan:
        """Append ``observation``, search (or take the greedy action), record the plan's action."""
        self._observe(observation)
        plan = self.planner.plan(self._frames, self._actions)
        self._taken(plan.action)
        self.last_plan = plan
        return plan

    def act(self, observation) -> int:
        """The action for the env's newest ``observation``: ``plan(observation).action``, or with
        probability ``epsilon`` a uniformly random action (then no search is run)."""
        if self.epsilon > 0.0 and self.rng.random() < self.epsilon:
            self._observe(observation)
            action = int(self.rng.integers(self.num_actions))
            self._taken(action)
            self.last_plan = None
            return action
        return self.plan(observation).action

    # --- state (for exact resume of training) -------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {"frames": torch.from_numpy(self._frames.copy()), "actions": torch.from_numpy(self._actions.copy()),
                "started": self._started}

    def load_state(self, state: dict[str, Any]) -> None:
        self._frames[:] = state["frames"].numpy()
        self._actions[:] = state["actions"].numpy()
        self._started = bool(state["started"])


# ---------------------------------------------------------------------------------------------
# Building planners and loading agents
# ---------------------------------------------------------------------------------------------


def _check_env(env, qnet_cfg: QNetConfig, game: str | None, what: str) -> None:
    if not isinstance(env, AtariEnv):
        raise UsageError(f"{what} needs a gantree AtariEnv (gantree.make_env), got {type(env).__name__}")
    s = env.settings
    if tuple(s.frame_shape) != tuple(qnet_cfg.frame_shape) or s.num_actions != qnet_cfg.num_actions:
        raise UsageError(f"{what}: the env gives frames {s.frame_shape} with {s.num_actions} actions, the agent "
                         f"takes frames {qnet_cfg.frame_shape} with {qnet_cfg.num_actions} actions")
    if game is not None and s.game != game:
        raise UsageError(f"{what}: the env plays {s.game}, the agent was trained on {game}")


def resolve_dynamics(dynamics, env=None, qnet_cfg: QNetConfig | None = None, game: str | None = None,
                     planner: str = "tree"):
    """``"copy"``, ``"oracle"`` (on ``env``), a checkpoint path, or a Dynamics / TreeModel object ->
    the model of planner ``planner``, checked against the agent's frames, actions and game."""
    from .models.dynamics import copy_dynamics

    if dynamics is None:
        raise UsageError(f"planner {planner!r} needs dynamics: 'copy', 'oracle' (with env=), a dynamics checkpoint "
                         "path, or a Dynamics object")
    if isinstance(dynamics, str | Path):
        name = str(dynamics)
        if name == "copy":
            model = copy_dynamics()
        elif name == "oracle":
            if env is None:
                raise UsageError("dynamics 'oracle' plans on the live emulator: pass the env the agent plays in "
                                 "(load_agent(..., env=env))")
            from .planning.oracle import oracle_dynamics

            if qnet_cfg is not None:
                _check_env(env, qnet_cfg, game, "dynamics 'oracle'")
            model = oracle_dynamics(env)
        elif Path(name).exists() or shipped_path(name, "dynamics") is not None:
            from .models.learned import load_dynamics

            model = load_dynamics(name)
        else:
            raise UsageError(f"unknown dynamics {name!r}: not 'copy', 'oracle', an existing checkpoint path or a "
                             "shipped model (pong/gan, breakout/planning, ...)")
    else:
        model = dynamics
        if not (isinstance(model, Dynamics) or all(hasattr(model, n) for n in ("root", "expand", "keys"))):
            raise UsageError(f"dynamics {type(model).__name__} is neither a Dynamics (history, action_history, "
                             "step) nor a TreeModel")
    name = getattr(model, "name", type(model).__name__)
    if qnet_cfg is not None:
        shape = getattr(model, "frame_shape", None)
        if shape is not None and tuple(shape) != tuple(qnet_cfg.frame_shape):
            raise UsageError(f"the {name} dynamics works on frames {tuple(shape)}, the agent on frames "
                             f"{tuple(qnet_cfg.frame_shape)}")
        actions = getattr(model, "num_actions", None)
        if actions is not None and actions != qnet_cfg.num_actions:
            raise UsageError(f"the {name} dynamics has {actions} actions, the agent {qnet_cfg.num_actions}")
    model_game = getattr(model, "game", None)
    if game is not None and model_game is not None and model_game != game:
        raise UsageError(f"the {name} dynamics was trained on {model_game}, the agent on {game}")
    return model


AGENT_TIE_TOLERANCE = DEFAULT_TIE_TOLERANCE
"""The tie tolerance (trust margin tau) a planning agent uses when neither the caller nor the
planning model's checkpoint gives one (:data:`gantree.planning.rule.DEFAULT_TIE_TOLERANCE`)."""


def build_planner(qnet: QNetwork, planner: str | None, depth: int | None = None, dynamics=None, env=None,
                  game: str | None = None, gamma: float = 0.99, tie_tolerance: float | None = None,
                  blend: float | None = None, **options) -> Planner:
    """The planner named ``planner`` (``None``/``"none"``: the DQN alone; a name of
    :data:`~gantree.planning.registry.PLANNERS`) over ``dynamics`` for ``qnet``. Depth, tie tolerance and
    blend left ``None`` come from the model's checkpoint or :data:`PLANNING_DEFAULTS` (MCTS: depth from
    its own default); ``options`` are the planner's own (``simulations=64``), ``None`` ones left out."""
    entry = planner_entry(planner)
    if depth is not None:
        check_depth(depth)
    model = None
    if entry.needs_model:
        model = resolve_dynamics(dynamics, env, qnet.cfg, game, planner)
    elif dynamics is not None:
        raise UsageError(f"dynamics {dynamics!r} given without a planner: pass planner='tree' or 'mcts'")
    request = PlannerRequest(qnet.q_values, qnet.cfg.num_actions, qnet.cfg.history, model, depth, tie_tolerance,
                             blend, gamma, {k: v for k, v in options.items() if v is not None})
    return entry.build(request)


def qnet_from_state(state: dict[str, Any], path: Path | str = "checkpoint") -> QNetwork:
    try:
        qnet = QNetwork(QNetConfig(**state["qnet"]["config"]))
        qnet.load_state_dict(state["weights"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: mismatched or incomplete agent checkpoint "
                              f"({str(error).splitlines()[0][:200]})") from None
    return qnet.eval()


def load_agent(path: str | Path, planner: str | None = None, depth: int | None = None, dynamics=None, env=None,
               epsilon: float = 0.0, seed: int | None = None, tie_tolerance: float | None = None,
               blend: float | None = None, device: str | torch.device = "auto", **options) -> Agent:
    """An :class:`Agent` from an agent checkpoint (a run folder, its ``model.pt`` or a ``ckpt-*.pt``).

    Args:
        planner: ``None`` (greedy DQN), ``"tree"``, ``"mcts"`` (any name of ``gantree.planning.PLANNERS``).
        depth: tree depth d >= 1 (default: the dynamics checkpoint's planning default, else 1); MCTS's
            maximum depth (default: ``MCTSConfig.max_depth``).
        dynamics: with a planner: ``"copy"`` (copy-last-frame), ``"oracle"`` (the live
            emulator of ``env``), a dynamics checkpoint path, or any Dynamics / TreeModel object.
        env: the env the agent will play in; required for the oracle, and checked against the
            agent (game, frame shape, actions) whenever given.
        epsilon: probability of a random action in ``act``.
        seed: seeds the generator of those random actions.
        tie_tolerance: tau, root scores within this of the best are ties, which go to the DQN's greedy
            action (default: the checkpoint's, else :data:`AGENT_TIE_TOLERANCE`; 0 is the paper's strict argmax).
        blend: w, the weight of the tree's values against the DQN's own Q in each first action's score
            (default: the checkpoint's, else 1, the tree alone; see ``TreeSearchConfig.blend``).
        device: where the Q-network and a learned model loaded from a path run: ``auto`` (a CUDA GPU when
            present, else the CPU), ``cpu`` or ``cuda``.
        options: the planner's own, e.g. ``simulations=64`` for MCTS (see ``MCTSConfig``).
    """
    device = resolve_device(device)
    path = resolve_model_path(path, "agent")
    if path.is_dir():
        path = path / "model.pt"
    state = load_checkpoint(path, kind="agent")
    qnet = qnet_from_state(state, path).to(device)
    settings = None
    if "env" in state:
        env_state = dict(state["env"])
        env_state["action_meanings"] = tuple(env_state["action_meanings"])
        settings = EnvSettings(**env_state)
    game = settings.game if settings else None
    if env is not None:
        _check_env(env, qnet.cfg, game, "load_agent")
    if (planner_entry(planner).needs_model and isinstance(dynamics, str | Path) and str(dynamics) not in ("copy", "oracle")
            and (Path(dynamics).exists() or shipped_path(dynamics, "dynamics") is not None)):
        from .models.learned import load_dynamics

        dynamics = load_dynamics(dynamics, device=device)
    search = build_planner(qnet, planner, depth, dynamics, env, game, tie_tolerance=tie_tolerance, blend=blend,
                           **options)
    return Agent(qnet, search, epsilon=epsilon, rng=np.random.default_rng(seed), settings=settings)


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------


def play_episode(agent: Agent, env: AtariEnv, seed: int, episode: int, screens: list | None = None,
                 video_every: int = 1, progress: GameProgress | None = None) -> dict[str, Any]:
    """Play game ``episode`` of an evaluation with ``seed``: ``env.reset(seed=seed + episode)`` and the
    agent's random actions from a generator seeded by ``(seed, episode)``, so each game is a function
    of the agent, the env settings, ``seed`` and ``episode`` alone (games can be resumed or split).
    Returns its raw score, length (agent steps), whether the env cut it, a fingerprint of its frames
    and actions (``game_sha1``: equal for games played alike) and each decision's wall time in ms.
    ``screens``: append the emulator's RGB screen every ``video_every``-th agent step (to a list, or to a
    :class:`~gantree.video.VideoWriter`, which encodes it at once). ``progress``: told the agent steps and
    score after every step."""
    agent.rng = np.random.default_rng([seed, episode])
    observation, _ = env.reset(seed=seed + episode)
    agent.reset()
    score, length, latencies, game = 0.0, 0, [], hashlib.sha1()
    planned = overrides = 0
    while True:
        if screens is not None and length % video_every == 0:
            screens.append(env.render())
        started = time.perf_counter()
        action = agent.act(observation)
        latencies.append(round((time.perf_counter() - started) * 1e3, 2))  # 10 us: short episodes.jsonl lines
        if agent.last_plan is not None:
            planned += 1
            overrides += agent.last_plan.overrode
        game.update(np.ascontiguousarray(observation).data)
        game.update(bytes([int(action)]))
        observation, reward, terminated, truncated, _ = env.step(action)
        score += reward
        length += 1
        if progress is not None:
            progress.step(episode, length, score)
        if terminated or truncated:
            return {"episode": episode, "score": score, "length": length, "truncated": bool(truncated),
                    "game_sha1": game.hexdigest()[:16], "planned_decisions": planned, "overrides": overrides,
                    "latency_ms": latencies}


def evaluate_agent(agent: Agent, env: AtariEnv, episodes: int = 10, seed: int = 0,
                   epsilon: float | None = None, video: str | Path | None = None,
                   video_every: int = 1, played: dict[int, dict[str, Any]] | None = None,
                   on_episode: Callable[[dict[str, Any]], None] | None = None,
                   progress: GameProgress | None = None) -> dict[str, Any]:
    """Play ``episodes`` full games; raw scores (unclipped, whole games, not per life).

    Game ``k`` is :func:`play_episode` ``(seed, k)``, so the result is a function of the agent, the env
    settings and ``seed`` (the agent's own generator is left as it was). ``epsilon`` overrides the
    agent's for the evaluation. Returns scores, lengths (agent steps), their mean/std, and decision
    latency (wall time of each ``act``) in ms: mean, p50, p95. ``video``: write the first game as a video
    (``.mp4`` or ``.gif``, encoded as it plays) of the emulator's RGB screen, every ``video_every``-th agent
    step, in real time (60 emulator frames/s). ``played``: games
    already played (by number, as :func:`play_episode` returned them), not played again;
    ``on_episode`` is called with each new game's record (``gantree evaluate --resume`` keeps them);
    ``progress`` shows each step and game (:class:`~gantree.progress.GameProgress`).
    """
    if episodes < 1:
        raise UsageError(f"episodes must be >= 1, got {episodes}")
    model = agent.planner.model
    if model is not None and getattr(model, "name", None) == "oracle" and getattr(model, "env", None) is not env:
        raise UsageError("the agent's oracle plans on another env than the one being evaluated: load the agent "
                         "with env= this env")
    saved_rng, saved_epsilon = agent.rng, agent.epsilon
    if epsilon is not None:
        if not 0.0 <= epsilon <= 1.0:
            raise UsageError(f"epsilon must be in [0, 1], got {epsilon}")
        agent.epsilon = float(epsilon)
    if video is not None and video_every < 1:
        raise UsageError(f"video_every must be >= 1, got {video_every}")
    games = dict(played or {})
    try:
        for episode in range(episodes):
            if episode in games:
                continue
            if video is not None and episode == 0:
                with VideoWriter(video, fps=60 / (env.settings.frameskip * video_every)) as screens:
                    record = play_episode(agent, env, seed, episode, screens, video_every, progress)
            else:
                record = play_episode(agent, env, seed, episode, None, video_every, progress)
            games[episode] = record
            if progress is not None:
                progress.game_done(record)
            if on_episode is not None:
                on_episode(record)
    finally:
        agent.rng, agent.epsilon = saved_rng, saved_epsilon
    return summarise_games(agent, [games[k] for k in range(episodes)], seed,
                           agent.epsilon if epsilon is None else float(epsilon))


def summarise_games(agent: Agent, records: list[dict[str, Any]], seed: int, epsilon: float) -> dict[str, Any]:
    """What :func:`evaluate_agent` returns, from the records of its games (as :func:`play_episode` gives them)."""
    episodes = len(records)
    scores = [r["score"] for r in records]
    # Under a deterministic protocol two seeds that draw the same no-op count replay the same game
    # (frame for frame): count the games that differ.
    fingerprints = [r.get("game_sha1") for r in records]
    distinct = len(set(fingerprints)) if None not in fingerprints else None
    ms = np.concatenate([np.asarray(r["latency_ms"], dtype=np.float64) for r in records])
    planned = sum(r.get("planned_decisions", 0) for r in records)
    overrides = sum(r.get("overrides", 0) for r in records)
    settings = agent.planner.settings()
    options = {k: v for k, v in settings.items() if k not in ("depth", "tie_tolerance", "blend")}
    return {
        "episodes": episodes,
        "seed": seed,
        "epsilon": epsilon,
        "planner": agent.model_name,
        "search": agent.planner.name,
        "search_label": agent.planner.describe(),
        **({"planner_options": options} if options else {}),
        "depth": settings["depth"],
        "scores": scores,
        "lengths": [r["length"] for r in records],
        "score_mean": float(np.mean(scores)),
        "score_std": float(np.std(scores)),
        "score_sem": float(np.std(scores, ddof=1) / np.sqrt(len(scores))) if len(scores) > 1 else None,
        "tie_tolerance": settings["tie_tolerance"],
        "blend": settings["blend"],
        "override_rate": overrides / planned if planned else None,
        "truncated_episodes": sum(r["truncated"] for r in records),
        "distinct_games": distinct,
        "decisions": int(ms.size),
        "latency_ms": {"mean": float(ms.mean()), "p50": float(np.percentile(ms, 50)),
                       "p95": float(np.percentile(ms, 95))},
    }


def evaluation_settings(settings: EnvSettings, protocol: str = "agent", max_episode_steps: int | None = None,
                        noop_max: int | None = None) -> EnvSettings:
    """The env settings of games played by an agent trained under ``settings``: ``protocol`` ``agent``
    (its own), ``paper`` or ``machado``; a cap of ``max_episode_steps`` agent steps; ``noop_max``."""
    if protocol != "agent":
        proto = resolve_protocol(protocol)
        settings = replace(settings, protocol=proto.name, repeat_action_probability=proto.repeat_action_probability,
                           frameskip=proto.frameskip, max_episode_steps=proto.max_episode_steps)
    if max_episode_steps is not None:
        if max_episode_steps < 1:
            raise UsageError(f"--max-episode-steps must be >= 1, got {max_episode_steps}")
        settings = replace(settings, max_episode_steps=int(max_episode_steps))
    if noop_max is not None:
        if not 0 <= noop_max <= 1000:
            raise UsageError(f"--noop-max must be in 0..1000, got {noop_max}")
        settings = replace(settings, noop_max=int(noop_max))
    return settings


def evaluate_to_folder(cfg: EvaluateConfig, command: str | None = None) -> tuple[dict[str, Any], str]:
    """``gantree evaluate``: play ``cfg.episodes`` full games, write ``cfg.out``/evaluation.json and
    evaluation.md (the options are :class:`~gantree.configs.EvaluateConfig`'s; ``command``: the command
    line recorded as provenance).

    Each finished game is appended to ``out``/episodes.jsonl as it ends, so with ``resume`` an evaluation
    stopped part way plays only the games it is missing (same settings required). With ``workers`` > 1
    the games are played in that many processes (one thread each): the same games as one process up to
    floating-point near-ties, which can differ between thread counts. Returns the result (what
    evaluation.json holds) and its markdown table row.
    """
    from .provenance import git_revision

    out, games_file = _check_evaluation_folder(cfg)
    settings = load_agent(cfg.agent).settings
    if settings is None:
        raise UsageError(f"{cfg.agent}: the agent checkpoint records no env settings")
    settings = evaluation_settings(settings, cfg.protocol, cfg.max_episode_steps)  # recorded as the agent's noop_max
    played_settings = replace(settings, noop_max=cfg.noop_max)
    env = AtariEnv(played_settings)
    tree = planner_entry(cfg.planner).needs_model  # it plans over --dynamics
    options = {"simulations": cfg.simulations} if cfg.simulations is not None else {}
    loader = dict(path=cfg.agent, planner=cfg.planner, depth=cfg.depth, dynamics=cfg.dynamics if tree else None,
                  tie_tolerance=cfg.tie_tolerance, blend=cfg.blend, device=cfg.device, options=options)
    agent = _load_evaluated_agent(loader, env)
    rule = agent.planner.settings() if tree else {}  # as resolved from the options and the model's defaults
    recorded = {"agent_path": str(cfg.agent), "planner": cfg.planner, "depth": rule.get("depth", 0),
                "dynamics": cfg.dynamics if tree else None, "tie_tolerance": rule.get("tie_tolerance"),
                "blend": rule.get("blend"), "settings": settings.to_dict(), "noop_max": cfg.noop_max,
                "epsilon": float(cfg.epsilon), "seed": cfg.seed, **({"planner_options": options} if options else {})}
    played = _played_games(games_file, recorded) if cfg.resume and games_file.exists() else {}
    played = {k: v for k, v in played.items() if k < cfg.episodes}
    out.mkdir(parents=True, exist_ok=True)
    # (Re)write the log: the settings, then the games kept (a line cut short by a kill is dropped).
    atomic_write_text(games_file, "".join(json.dumps(line) + "\n" for line in
                                          [{"settings": recorded}, *(played[k] for k in sorted(played))]))
    if 0 < len(played) < cfg.episodes:
        print(f"{out}: resuming, {len(played)} of {cfg.episodes} games already played")

    def keep(record: dict[str, Any]) -> None:
        with games_file.open("a") as handle:
            handle.write(json.dumps(record) + "\n")

    video_path = out / "episode0.mp4" if cfg.video and 0 not in played else None
    with GameProgress(cfg.episodes, len(played), enabled=not cfg.quiet) as progress:
        if cfg.workers > 1 and cfg.episodes - len(played) > 1:
            loader.update(settings=played_settings, epsilon=cfg.epsilon)
            _play_in_workers(loader, cfg, played, video_path, keep, progress)
            video_path = None
        result = evaluate_agent(agent, env, cfg.episodes, cfg.seed, epsilon=cfg.epsilon, video=video_path,
                                played=played, on_episode=keep, progress=progress)
    result.update(game=settings.game, protocol=settings.protocol, noop_max=cfg.noop_max,
                  max_episode_steps=settings.max_episode_steps, dynamics=cfg.dynamics if tree else None,
                  agent_path=str(cfg.agent), command=command, git_revision=git_revision())
    atomic_write_json(out / "evaluation.json", result)
    line = agent_table_row(result)
    atomic_write_text(out / "evaluation.md", AGENT_TABLE_HEADER + line + "\n")
    return result, line


def _check_evaluation_folder(cfg: EvaluateConfig) -> tuple[Path, Path]:
    """The evaluation's options that need no model, and its folder: refused where it would overwrite a
    finished or partial evaluation without --overwrite / --resume. Returns the folder and its game log."""
    if not isinstance(cfg.episodes, int) or cfg.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {cfg.episodes}")
    if not isinstance(cfg.workers, int) or cfg.workers < 1:
        raise UsageError(f"--workers must be an integer >= 1, got {cfg.workers!r}")
    if not 0 <= cfg.noop_max <= 1000:
        raise UsageError(f"--noop-max must be in 0..1000, got {cfg.noop_max}")
    resolve_device(cfg.device)
    out = Path(cfg.out)
    if cfg.overwrite and cfg.resume:
        raise UsageError("--overwrite and --resume contradict each other: choose one")
    if not cfg.overwrite and (out / "evaluation.json").exists():
        what = "a finished evaluation (evaluation.json)" if cfg.resume else "evaluation.json"
        raise UsageError(f"{out} already holds {what}; pass --overwrite or choose another --out")
    games_file = out / "episodes.jsonl"
    if games_file.exists() and not (cfg.resume or cfg.overwrite):
        raise UsageError(f"{out} holds a partial evaluation ({games_file.name}); pass --resume to finish it or "
                         f"--overwrite to start again")
    return out, games_file


def _load_evaluated_agent(loader: dict[str, Any], env: AtariEnv) -> Agent:
    """The agent of an evaluation from its loader (the options a worker process loads it with too)."""
    return load_agent(loader["path"], planner=loader["planner"], depth=loader["depth"], dynamics=loader["dynamics"],
                      env=env, tie_tolerance=loader["tie_tolerance"], blend=loader["blend"], device=loader["device"],
                      **loader["options"])


def _play_in_workers(loader: dict[str, Any], cfg: EvaluateConfig, played: dict[int, dict[str, Any]],
                     video_path: Path | None, keep: Callable[[dict[str, Any]], None], progress: GameProgress) -> None:
    """Play the games missing from ``played`` in ``cfg.workers`` processes, adding each in game order (so the
    game log stays in order)."""
    missing = [k for k in range(cfg.episodes) if k not in played]
    context = multiprocessing.get_context("spawn")  # safe whatever the parent has imported
    with futures.ProcessPoolExecutor(min(cfg.workers, len(missing)), mp_context=context, initializer=_init_worker,
                                     initargs=(loader,)) as pool:
        for record in pool.map(functools.partial(_worker_game, seed=cfg.seed, video=video_path), missing):
            played[record["episode"]] = record
            keep(record)
            progress.game_done(record)


AGENT_TABLE_HEADER = ("| game | agent | raw score (mean ± std) | s.e. | episodes | overrides | ms per decision |\n"
                      "|---|---|---|---|---|---|---|\n")
"""The header of the agent tables: one row per ``gantree evaluate`` (:func:`agent_table_row`)."""


def agent_table_row(result: dict[str, Any]) -> str:
    """The agent-table row of an evaluation (what evaluation.json holds; older files lack the blend, the
    standard error and the override rate: the blend is then 1, the others are computed or shown as -)."""
    planned = result.get("depth", 0) > 0
    what = "DQN"
    if planned:
        rule = decision_rule(result.get("blend") or 1.0, result["tie_tolerance"])
        search = result.get("search_label") or f"tree d={result['depth']}"  # files before MCTS: the tree
        what = f"DQN + {search} over {result['dynamics']} ({rule})"
    if result.get("protocol", "paper") != "paper":
        what += f", {result['protocol']} protocol"
    notes, episodes = [], result["episodes"]
    if result["truncated_episodes"]:
        notes.append(f"{result['truncated_episodes']} cut at {result['max_episode_steps']:,} steps")
    if result.get("distinct_games") is not None and result["distinct_games"] < episodes:
        notes.append(f"{result['distinct_games']} distinct")
    games = f"{episodes} ({'; '.join(notes)})" if notes else str(episodes)
    scores = np.asarray(result["scores"], dtype=np.float64)
    sem = result.get("score_sem")
    if sem is None and len(scores) > 1:
        sem = float(scores.std(ddof=1) / np.sqrt(len(scores)))
    rate = result.get("override_rate")
    overrides = "-" if not planned or rate is None else f"{100 * rate:.1f}%"
    return (f"| {result['game']} | {what} | {result['score_mean']:.1f} ± {result['score_std']:.1f} | "
            f"{'-' if sem is None else f'{sem:.1f}'} | {games} | {overrides} | {result['latency_ms']['mean']:.1f} ms |")


def decision_rule(blend: float, tie_tolerance: float) -> str:
    """How a table names a planner's decision rule: ``ties within 0.02``, or ``w 0.5, ties within 0.02``."""
    ties = f"ties within {tie_tolerance:g}"
    return ties if blend == 1.0 else f"w {blend:g}, {ties}"


def _played_games(path: Path, recorded: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """The finished games of a partial evaluation, after checking it was made with ``recorded``'s
    settings (a line cut short by a kill is dropped: that game is played again)."""
    lines = path.read_text().splitlines()
    try:
        header = json.loads(lines[0])["settings"] if lines else None
    except (ValueError, KeyError, TypeError):
        header = None
    if not isinstance(header, dict):
        raise UsageError(f"{path} is not a gantree evaluation's game log; remove it or pass --overwrite")
    header.setdefault("blend", 1.0 if header.get("planner") == "tree" else None)  # logs from before the blend
    differ = sorted(k for k in set(header) | set(recorded) if header.get(k) != recorded.get(k))
    if differ:
        raise UsageError(f"cannot resume {path.parent}: its games were played with other settings "
                         f"({', '.join(differ)}); pass --overwrite to start again")
    games: dict[int, dict[str, Any]] = {}
    for line in lines[1:]:
        try:
            record = json.loads(line)
            games[int(record["episode"])] = record
        except (ValueError, KeyError, TypeError):
            continue
    return games


_WORKER: dict[str, Any] = {}
"""A worker process's agent and env (``evaluate --workers``)."""


def _init_worker(loader: dict[str, Any]) -> None:
    die_with_parent()  # a killed evaluate leaves no worker playing on
    torch.set_num_threads(1)  # workers run side by side, one per core
    env = AtariEnv(loader["settings"])
    agent = _load_evaluated_agent(loader, env)
    agent.epsilon = float(loader["epsilon"])
    _WORKER.update(agent=agent, env=env)


def _worker_game(episode: int, seed: int, video: Path | None) -> dict[str, Any]:
    env = _WORKER["env"]
    if video is None or episode != 0:
        return play_episode(_WORKER["agent"], env, seed, episode)
    with VideoWriter(video, fps=60 / env.settings.frameskip) as screens:
        return play_episode(_WORKER["agent"], env, seed, episode, screens, video_every=1)

