"""Agents: a trained Q-network, alone or with the tree planner over a dynamics model.

``load_agent(path, planner=None | "tree", depth=1, dynamics=...)`` gives an :class:`Agent` any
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
With ``planner="tree"``, the :class:`~gantree.planning.tree.TreePlanner` expands every action to
``depth`` with the dynamics model and scores leaves with the Q-network (Algorithm 1 of the paper).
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
from .envs import AtariEnv, EnvSettings, resolve_protocol
from .errors import UsageError
from .files import atomic_write_json, atomic_write_text
from .models.dynamics import Dynamics
from .models.qnet import QNetConfig, QNetwork
from .planning.tree import DEFAULT_TIE_TOLERANCE, Plan, TreePlanner, TreeSearchConfig, check_depth
from .processes import die_with_parent
from .video import VideoWriter

PLANNERS = ("none", "tree")


class Agent:
    """A Q-network agent, optionally planning with a :class:`TreePlanner` (see the module docstring).

    Args:
        qnet: the Q-network.
        planner: a tree planner whose ``q_values`` is this net's, or ``None`` for the greedy DQN.
        epsilon: probability that ``act`` takes a uniformly random action instead (0 by default, so
            ``act(obs) == plan(obs).action``; evaluation protocols use ~0.001).
        rng: the generator of those random actions.
        settings: the env settings the net was trained on (for checks and records), if known.
    """

    def __init__(self, qnet: QNetwork, planner: TreePlanner | None = None, epsilon: float = 0.0,
                 rng: np.random.Generator | None = None, settings: EnvSettings | None = None):
        if not 0.0 <= epsilon <= 1.0:
            raise UsageError(f"epsilon must be in [0, 1], got {epsilon}")
        self.qnet = qnet
        self.planner = planner
        self.epsilon = float(epsilon)
        self.rng = rng if rng is not None else np.random.default_rng()
        self.settings = settings
        self.num_actions = qnet.cfg.num_actions
        self.frame_shape = qnet.cfg.frame_shape
        self.history = qnet.cfg.history
        self.frames_kept = max(planner.frames_kept, self.history) if planner else self.history
        self.actions_kept = planner.actions_kept if planner else 0
        self._frames = np.zeros((self.frames_kept, *self.frame_shape), np.uint8)
        self._actions = np.zeros(self.actions_kept, np.int64)
        self._started = False
        self.last_plan: Plan | None = None
        """The plan behind the last action ``act`` or ``plan`` returned (``None`` after a random one)."""

    def __repr__(self) -> str:
        if self.planner:
            config = self.planner.config
            what = (f"tree depth {config.depth} over {self.planner.model.name}, blend {config.blend:g}, "
                    f"ties within {config.tie_tolerance:g}")
        else:
            what = "greedy"
        game = f" {self.settings.game}" if self.settings else ""
        return f"<gantree Agent{game} {what}, epsilon {self.epsilon}>"

    @property
    def model_name(self) -> str:
        """``none`` without a planner, else the planner model's name (``copy``, ``oracle``, ``gan``...)."""
        return self.planner.model.name if self.planner else "none"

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
    def _decide(self) -> Plan:
        if self.planner is not None:
            return self.planner.plan(self._frames, self._actions)
        started = time.perf_counter()
        q = self.qnet.q_values(self._frames[None, -self.history:])[0]
        action = int(q.argmax())
        values = q.double()
        return Plan(action=action, root_values=values, greedy_action=action, root_q=q, leaf_values=values,
                    depth=0, model="none", value_mode="q", nodes_expanded=0, leaves_evaluated=1,
                    seconds=time.perf_counter() - started, q_calls=1)

    def plan(self, observation) -> Plan:
        """Append ``observation``, search (or take the greedy action), record the plan's action."""
        self._observe(observation)
        plan = self._decide()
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


def resolve_dynamics(dynamics, env=None, qnet_cfg: QNetConfig | None = None, game: str | None = None):
    """``"copy"``, ``"oracle"`` (on ``env``), a checkpoint path, or a Dynamics / TreeModel object ->
    the planner's model, checked against the agent's frames, actions and game."""
    from .models.dynamics import copy_dynamics

    if dynamics is None:
        raise UsageError("planner 'tree' needs dynamics: 'copy', 'oracle' (with env=), a dynamics checkpoint "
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
        elif Path(name).exists():
            from .models.learned import load_dynamics

            model = load_dynamics(name)
        else:
            raise UsageError(f"unknown dynamics {name!r}: not 'copy', 'oracle' or an existing checkpoint path")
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
planning model's checkpoint gives one (:data:`gantree.planning.tree.DEFAULT_TIE_TOLERANCE`)."""

PLANNING_DEFAULTS = {"depth": 1, "tie_tolerance": DEFAULT_TIE_TOLERANCE, "blend": 1.0}
"""The decision-rule settings a planning agent uses when neither the caller nor the model gives them."""


def planning_settings(model, depth: int | None = None, tie_tolerance: float | None = None,
                      blend: float | None = None) -> dict[str, Any]:
    """depth, tie_tolerance and blend for planning over ``model``: each explicit argument, else the
    model's own ``planning_defaults`` (a ``planning.pt`` checkpoint's, fitted by ``gantree eval-planner``;
    with another depth than its default, the rule fitted at that depth, or none), else
    :data:`PLANNING_DEFAULTS`."""
    stored = dict(getattr(model, "planning_defaults", None) or {})
    if depth is not None and depth != stored.get("depth"):  # the rule fitted at that depth, if there is one
        stored = {"depth": depth, **stored.get("by_depth", {}).get(depth, {})}
    given = {"depth": depth, "tie_tolerance": tie_tolerance, "blend": blend}
    settings = {key: given[key] if given[key] is not None else stored.get(key, default)
                for key, default in PLANNING_DEFAULTS.items()}
    settings["depth"] = check_depth(settings["depth"])
    return settings


def build_planner(qnet: QNetwork, planner: str | None, depth: int | None = None, dynamics=None, env=None,
                  game: str | None = None, gamma: float = 0.99, tie_tolerance: float | None = None,
                  blend: float | None = None) -> TreePlanner | None:
    """The planner ``planner`` (``None``/``"none"`` or ``"tree"``) over ``dynamics`` for ``qnet``; depth,
    tie tolerance and blend left ``None`` come from the model's checkpoint or :data:`PLANNING_DEFAULTS`."""
    if depth is not None:
        check_depth(depth)
    planner = "none" if planner is None else planner
    if planner not in PLANNERS:
        raise UsageError(f"unknown planner {planner!r}; choose one of None, 'tree'")
    if planner == "none":
        if dynamics is not None:
            raise UsageError(f"dynamics {dynamics!r} given without a planner: pass planner='tree'")
        return None
    model = resolve_dynamics(dynamics, env, qnet.cfg, game)
    settings = planning_settings(model, depth, tie_tolerance, blend)
    return TreePlanner(model, qnet.q_values, qnet.cfg.num_actions,
                       TreeSearchConfig(gamma=gamma, q_history=qnet.cfg.history, **settings))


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
               blend: float | None = None) -> Agent:
    """An :class:`Agent` from an agent checkpoint (a run folder, its ``model.pt`` or a ``ckpt-*.pt``).

    Args:
        planner: ``None`` (greedy DQN) or ``"tree"``.
        depth: tree depth d >= 1 (default: the dynamics checkpoint's planning default, else 1).
        dynamics: with ``planner="tree"``: ``"copy"`` (copy-last-frame), ``"oracle"`` (the live
            emulator of ``env``), a dynamics checkpoint path, or any Dynamics / TreeModel object.
        env: the env the agent will play in; required for the oracle, and checked against the
            agent (game, frame shape, actions) whenever given.
        epsilon: probability of a random action in ``act``.
        seed: seeds the generator of those random actions.
        tie_tolerance: tau, root scores within this of the best are ties, which go to the DQN's greedy
            action (default: the checkpoint's, else :data:`AGENT_TIE_TOLERANCE`; 0 is the paper's strict argmax).
        blend: w, the weight of the tree's values against the DQN's own Q in each first action's score
            (default: the checkpoint's, else 1, the tree alone; see ``TreeSearchConfig.blend``).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "model.pt"
    state = load_checkpoint(path, kind="agent")
    qnet = qnet_from_state(state, path)
    settings = None
    if "env" in state:
        env_state = dict(state["env"])
        env_state["action_meanings"] = tuple(env_state["action_meanings"])
        settings = EnvSettings(**env_state)
    game = settings.game if settings else None
    if env is not None:
        _check_env(env, qnet.cfg, game, "load_agent")
    search = build_planner(qnet, planner, depth, dynamics, env, game, tie_tolerance=tie_tolerance, blend=blend)
    return Agent(qnet, search, epsilon=epsilon, rng=np.random.default_rng(seed), settings=settings)


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------


def play_episode(agent: Agent, env: AtariEnv, seed: int, episode: int, screens: list | None = None,
                 video_every: int = 1) -> dict[str, Any]:
    """Play game ``episode`` of an evaluation with ``seed``: ``env.reset(seed=seed + episode)`` and the
    agent's random actions from a generator seeded by ``(seed, episode)``, so each game is a function
    of the agent, the env settings, ``seed`` and ``episode`` alone (games can be resumed or split).
    Returns its raw score, length (agent steps), whether the env cut it, a fingerprint of its frames
    and actions (``game_sha1``: equal for games played alike) and each decision's wall time in ms.
    ``screens``: append the emulator's RGB screen every ``video_every``-th agent step (to a list, or to a
    :class:`~gantree.video.VideoWriter`, which encodes it at once)."""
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
        if terminated or truncated:
            return {"episode": episode, "score": score, "length": length, "truncated": bool(truncated),
                    "game_sha1": game.hexdigest()[:16], "planned_decisions": planned, "overrides": overrides,
                    "latency_ms": latencies}


def evaluate_agent(agent: Agent, env: AtariEnv, episodes: int = 10, seed: int = 0,
                   epsilon: float | None = None, video: str | Path | None = None,
                   video_every: int = 1, played: dict[int, dict[str, Any]] | None = None,
                   on_episode: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Play ``episodes`` full games; raw scores (unclipped, whole games, not per life).

    Game ``k`` is :func:`play_episode` ``(seed, k)``, so the result is a function of the agent, the env
    settings and ``seed`` (the agent's own generator is left as it was). ``epsilon`` overrides the
    agent's for the evaluation. Returns scores, lengths (agent steps), their mean/std, and decision
    latency (wall time of each ``act``) in ms: mean, p50, p95. ``video``: write the first game as a video
    (``.mp4`` or ``.gif``, encoded as it plays) of the emulator's RGB screen, every ``video_every``-th agent
    step, in real time (60 emulator frames/s). ``played``: games
    already played (by number, as :func:`play_episode` returned them), not played again;
    ``on_episode`` is called with each new game's record (``gantree evaluate --resume`` keeps them).
    """
    if episodes < 1:
        raise UsageError(f"episodes must be >= 1, got {episodes}")
    model = agent.planner.model if agent.planner else None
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
                    record = play_episode(agent, env, seed, episode, screens, video_every)
            else:
                record = play_episode(agent, env, seed, episode, None, video_every)
            games[episode] = record
            if on_episode is not None:
                on_episode(record)
    finally:
        agent.rng, agent.epsilon = saved_rng, saved_epsilon
    records = [games[k] for k in range(episodes)]
    scores = [r["score"] for r in records]
    # Under a deterministic protocol two seeds that draw the same no-op count replay the same game
    # (frame for frame): count the games that differ.
    fingerprints = [r.get("game_sha1") for r in records]
    distinct = len(set(fingerprints)) if None not in fingerprints else None
    ms = np.concatenate([np.asarray(r["latency_ms"], dtype=np.float64) for r in records])
    planned = sum(r.get("planned_decisions", 0) for r in records)
    overrides = sum(r.get("overrides", 0) for r in records)
    config = agent.planner.config if agent.planner else None
    return {
        "episodes": episodes,
        "seed": seed,
        "epsilon": agent.epsilon if epsilon is None else float(epsilon),
        "planner": agent.model_name if agent.planner else "none",
        "depth": agent.planner.config.depth if agent.planner else 0,
        "scores": scores,
        "lengths": [r["length"] for r in records],
        "score_mean": float(np.mean(scores)),
        "score_std": float(np.std(scores)),
        "score_sem": float(np.std(scores, ddof=1) / np.sqrt(len(scores))) if len(scores) > 1 else None,
        "tie_tolerance": config.tie_tolerance if config else None,
        "blend": config.blend if config else None,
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


def evaluate_to_folder(agent_path: str | Path, out: str | Path, episodes: int = 10, planner: str = "none",
                       depth: int | None = None, dynamics: str = "copy", protocol: str = "agent", noop_max: int = 30,
                       epsilon: float = 0.0, seed: int = 0, overwrite: bool = False,
                       command: str | None = None, video: bool = False,
                       tie_tolerance: float | None = None,
                       max_episode_steps: int | None = None, resume: bool = False,
                       workers: int = 1, blend: float | None = None) -> tuple[dict[str, Any], str]:
    """``gantree evaluate``: play ``episodes`` full games, write ``out``/evaluation.json and evaluation.md.

    Args:
        agent_path: an agent run folder, its model.pt, or a checkpoint.
        planner: ``"none"`` (the DQN alone) or ``"tree"`` over ``dynamics`` (``copy``, ``oracle`` or a
            dynamics checkpoint path) to ``depth``.
        depth, tie_tolerance, blend: the tree's decision rule (see :func:`load_agent`); ``None``: the
            dynamics checkpoint's planning defaults, else :data:`PLANNING_DEFAULTS`.
        protocol: ``"agent"`` (the one the agent was trained under), ``"paper"`` or ``"machado"``.
        noop_max: up to this many random no-op frames at each reset.
        epsilon: probability of a random action at each decision.
        seed: episode k starts from ``env.reset(seed=seed + k)``.
        overwrite: replace an existing evaluation.json (otherwise refused).
        command: the command line recorded as provenance.
        video: also write the first game as ``out``/episode0.mp4 (every agent step, in real time).
        max_episode_steps: cap each game at this many agent steps (default: the protocol's, 27,000
            = 108k frames); a capped game is counted in ``truncated_episodes`` and the table says so.
        resume: each finished game is appended to ``out``/episodes.jsonl as it ends; with ``resume`` an
            evaluation stopped part way plays only the games it is missing (same settings required).
        workers: play the games in this many processes at once (one thread each); the same games as
            one process up to floating-point near-ties, which can differ between thread counts.

    Returns the result (what evaluation.json holds) and its markdown table row.
    """
    from .provenance import git_revision

    if episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {episodes}")
    if not isinstance(workers, int) or workers < 1:
        raise UsageError(f"--workers must be an integer >= 1, got {workers!r}")
    out = Path(out)
    if overwrite and resume:
        raise UsageError("--overwrite and --resume contradict each other: choose one")
    if not overwrite and (out / "evaluation.json").exists():
        what = "a finished evaluation (evaluation.json)" if resume else "evaluation.json"
        raise UsageError(f"{out} already holds {what}; pass --overwrite or choose another --out")
    games_file = out / "episodes.jsonl"
    if games_file.exists() and not (resume or overwrite):
        raise UsageError(f"{out} holds a partial evaluation ({games_file.name}); pass --resume to finish it or "
                         f"--overwrite to start again")
    settings = load_agent(agent_path).settings
    if settings is None:
        raise UsageError(f"{agent_path}: the agent checkpoint records no env settings")
    settings = evaluation_settings(settings, protocol, max_episode_steps)
    if not 0 <= noop_max <= 1000:
        raise UsageError(f"--noop-max must be in 0..1000, got {noop_max}")
    env = AtariEnv(replace(settings, noop_max=noop_max))
    tree = None if planner == "none" else "tree"
    agent = load_agent(agent_path, planner=tree, depth=depth, dynamics=dynamics if tree else None, env=env,
                       tie_tolerance=tie_tolerance, blend=blend)
    if tree:  # the settings as resolved from the arguments and the model's planning defaults
        depth, tie_tolerance, blend = (agent.planner.config.depth, agent.planner.config.tie_tolerance,
                                       agent.planner.config.blend)
    recorded = {"agent_path": str(agent_path), "planner": planner, "depth": depth if tree else 0,
                "dynamics": dynamics if tree else None, "tie_tolerance": tie_tolerance if tree else None,
                "blend": blend if tree else None,
                "settings": settings.to_dict(), "noop_max": noop_max, "epsilon": float(epsilon), "seed": seed}
    played = _played_games(games_file, recorded) if resume and games_file.exists() else {}
    played = {k: v for k, v in played.items() if k < episodes}
    out.mkdir(parents=True, exist_ok=True)
    # (Re)write the log: the settings, then the games kept (a line cut short by a kill is dropped).
    games_file.write_text("".join(json.dumps(line) + "\n" for line in
                                  [{"settings": recorded}, *(played[k] for k in sorted(played))]))
    if 0 < len(played) < episodes:
        print(f"{out}: resuming, {len(played)} of {episodes} games already played")

    def keep(record: dict[str, Any]) -> None:
        with games_file.open("a") as handle:
            handle.write(json.dumps(record) + "\n")

    video_path = out / "episode0.mp4" if video and 0 not in played else None
    missing = [k for k in range(episodes) if k not in played]
    if workers > 1 and len(missing) > 1:
        game = functools.partial(_worker_game, seed=seed, video=video_path)
        context = multiprocessing.get_context("spawn")  # safe whatever the parent has imported
        loader = dict(path=agent_path, planner=tree, depth=depth, dynamics=dynamics if tree else None,
                      tie_tolerance=tie_tolerance, blend=blend, settings=replace(settings, noop_max=noop_max), epsilon=epsilon)
        with futures.ProcessPoolExecutor(min(workers, len(missing)), mp_context=context, initializer=_init_worker,
                                         initargs=(loader,)) as pool:
            for record in pool.map(game, missing):
                played[record["episode"]] = record
                keep(record)
        video_path = None
    result = evaluate_agent(agent, env, episodes, seed, epsilon=epsilon, video=video_path, played=played,
                            on_episode=keep)
    result.update(game=settings.game, protocol=settings.protocol, noop_max=noop_max,
                  max_episode_steps=settings.max_episode_steps,
                  dynamics=dynamics if tree else None, agent_path=str(agent_path), command=command,
                  git_revision=git_revision())
    atomic_write_json(out / "evaluation.json", result)
    line = agent_table_row(result)
    atomic_write_text(out / "evaluation.md", AGENT_TABLE_HEADER + line + "\n")
    return result, line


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
        what = f"DQN + tree d={result['depth']} over {result['dynamics']} ({rule})"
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
    """How a table names a tree's decision rule: ``ties within 0.02``, or ``w 0.5, ties within 0.02``."""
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
    agent = load_agent(loader["path"], planner=loader["planner"], depth=loader["depth"], dynamics=loader["dynamics"],
                       env=env, tie_tolerance=loader["tie_tolerance"], blend=loader["blend"])
    agent.epsilon = float(loader["epsilon"])
    _WORKER.update(agent=agent, env=env)


def _worker_game(episode: int, seed: int, video: Path | None) -> dict[str, Any]:
    env = _WORKER["env"]
    if video is None or episode != 0:
        return play_episode(_WORKER["agent"], env, seed, episode)
    with VideoWriter(video, fps=60 / env.settings.frameskip) as screens:
        return play_episode(_WORKER["agent"], env, seed, episode, screens, video_every=1)

