"""Playing full games with an agent: one at a time, or N at a time in N environments whose roots the
planner searches together (:class:`~gantree.agents.AgentBatch`), and the summary of an evaluation.

Game ``k`` of an evaluation with ``seed`` is ``env.reset(seed=seed + k)`` with the agent's random actions
drawn from a generator seeded by ``(seed, k)``: a function of the agent, the env settings, ``seed`` and
``k`` alone, whichever environment slot plays it and whatever else is played beside it (up to the float
rounding batch sizes bring to a network, which can flip a near-tie between two actions).
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .agents import Agent, AgentBatch
from .envs import AtariEnv, EnvSettings, check_seed, resolve_protocol
from .errors import UsageError, check_number
from .progress import GameProgress
from .video import VideoWriter

__all__ = ["evaluate_agent", "evaluation_settings", "game_statistics", "play_games", "summarise_games"]


@dataclass
class _Game:
    """A game being played in one environment slot."""

    episode: int
    observation: np.ndarray
    score: float = 0.0
    length: int = 0
    planned: int = 0
    overrides: int = 0
    effective_overrides: int = 0
    latencies: list[float] = field(default_factory=list)
    fingerprint: Any = field(default_factory=hashlib.sha1)

    def step(self, env: AtariEnv, action: int, plan, latency_ms: float) -> tuple[bool, bool]:
        """Take ``action`` (decided by ``plan``, ``None`` for a random one); returns (ended, truncated)."""
        self.latencies.append(latency_ms)
        if plan is not None:
            self.planned += 1
            if plan.overrode:
                self.overrides += 1
                # The emulator only labels the override (its action was already chosen without it).
                self.effective_overrides += not env.same_outcome(plan.action, plan.greedy_action)
        self.fingerprint.update(np.ascontiguousarray(self.observation).data)
        self.fingerprint.update(bytes([int(action)]))
        self.observation, reward, terminated, truncated, _ = env.step(action)
        self.score += reward
        self.length += 1
        return terminated or truncated, truncated

    def record(self, truncated: bool) -> dict[str, Any]:
        return {"episode": self.episode, "score": self.score, "length": self.length, "truncated": bool(truncated),
                "game_sha1": self.fingerprint.hexdigest()[:16], "planned_decisions": self.planned,
                "overrides": self.overrides, "effective_overrides": self.effective_overrides,
                "latency_ms": self.latencies}


def play_games(batch: AgentBatch, envs: list[AtariEnv], episodes: list[int], seed: int,
               on_game: Callable[[dict[str, Any]], None] | None = None, progress: GameProgress | None = None,
               screens=None, video_every: int = 1) -> dict[int, dict[str, Any]]:
    """Play games ``episodes`` of an evaluation with ``seed``, ``len(envs)`` at a time (slot ``i`` is
    ``envs[i]`` and agent ``i`` of ``batch``; a slot whose game ends takes the next game). Each agent step
    the agents of all slots decide together in one :meth:`AgentBatch.act`.

    Returns each game's record by number: raw score, length (agent steps), whether the env cut it, a
    fingerprint of its frames and actions (``game_sha1``: equal for games played alike), decisions
    planned and overriding the DQN, and each decision's wall time in ms (the batch's time shared by the
    games in it). ``on_game`` and ``progress`` are told of each game as it ends (``progress`` of every
    agent step too). ``screens``: the emulator's RGB screen of game 0 is appended to it every
    ``video_every``-th agent step (a list, or a :class:`~gantree.video.VideoWriter`).
    """
    if len(envs) != batch.count:
        raise UsageError(f"{len(envs)} envs for an agent batch of {batch.count}")
    waiting = list(reversed(episodes))
    slots: list[_Game | None] = [None] * len(envs)
    records: dict[int, dict[str, Any]] = {}

    def start(slot: int) -> None:
        if not waiting:
            slots[slot] = None
            return
        episode = waiting.pop()
        batch.rngs[slot] = np.random.default_rng([seed, episode])
        observation, _ = envs[slot].reset(seed=seed + episode)
        batch.reset(slot)
        slots[slot] = _Game(episode, observation)

    for slot in range(len(envs)):
        start(slot)
    while any(game is not None for game in slots):
        active = [slot for slot, game in enumerate(slots) if game is not None]
        for slot in active:
            if screens is not None and slots[slot].episode == 0 and slots[slot].length % video_every == 0:
                screens.append(envs[slot].render())
        started = time.perf_counter()
        actions = batch.act([slots[slot].observation for slot in active], active)
        latency = round((time.perf_counter() - started) * 1e3 / len(active), 2)  # 10 us: short log lines
        for slot, action in zip(active, actions, strict=True):
            game = slots[slot]
            ended, truncated = game.step(envs[slot], action, batch.last_plans[slot], latency)
            if progress is not None:
                progress.step(game.episode, game.length, game.score)
            if ended:
                records[game.episode] = record = game.record(truncated)
                if on_game is not None:
                    on_game(record)
                if progress is not None:
                    progress.game_done(record)
                start(slot)
    return records


def _check_oracles(batch: AgentBatch, envs: list[AtariEnv]) -> None:
    """A planner over a live emulator must plan on the env its games are played in."""
    planners = batch.planners or [batch.planner] * len(envs)
    for planner, env in zip(planners, envs, strict=True):
        planned_env = getattr(planner.model, "env", None)
        if planned_env is not None and planned_env is not env:
            raise UsageError("the agent's oracle plans on another env than the one being evaluated: load the agent "
                             "with env= this env (one agent per env to play several at a time)")


def evaluate_agent(agent: Agent | AgentBatch, env: AtariEnv | list[AtariEnv], episodes: int = 10, seed: int = 0,
                   epsilon: float | None = None, video: str | Path | None = None, video_every: int = 1,
                   played: dict[int, dict[str, Any]] | None = None,
                   on_episode: Callable[[dict[str, Any]], None] | None = None,
                   progress: GameProgress | None = None) -> dict[str, Any]:
    """Play ``episodes`` full games; raw scores (unclipped, whole games, not per life).

    ``env`` is one env, or N envs to play N games at a time with ``agent`` an :class:`AgentBatch` of N
    (or an :class:`Agent` whose planner plans several roots: then one is made). Game ``k`` is the same
    whatever N (module docstring), so the result is a function of the agent, the env settings and
    ``seed`` (the agent's own generator, or an agent batch's, is left as it was). ``epsilon`` overrides the agent's for the
    evaluation. Returns scores, lengths (agent steps), their mean/std, and decision latency (wall time of
    each decision) in ms: mean, p50, p95. ``video``: write game 0 as a video (``.mp4`` or ``.gif``,
    encoded as it plays) of the emulator's RGB screen, every ``video_every``-th agent step, in real time
    (60 emulator frames/s). ``played``: games already played (by number, as :func:`play_games` returned
    them), not played again; ``on_episode`` is called with each new game's record (``gantree evaluate
    --resume`` keeps them); ``progress`` shows each step and game (:class:`~gantree.progress.GameProgress`).
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int | np.integer) or episodes < 1:
        raise UsageError(f"episodes must be an integer >= 1, got {episodes!r}")
    seed = check_seed(seed)
    envs = list(env) if isinstance(env, list | tuple) else [env]
    batch = agent if isinstance(agent, AgentBatch) else AgentBatch(agent, len(envs), rngs=[agent.rng] * len(envs))
    if batch.count != len(envs):
        raise UsageError(f"an agent batch of {batch.count} for {len(envs)} envs")
    _check_oracles(batch, envs)
    if epsilon is not None and not 0.0 <= check_number("epsilon", epsilon) <= 1.0:
        raise UsageError(f"epsilon must be in [0, 1], got {epsilon}")
    if video is not None and video_every < 1:
        raise UsageError(f"video_every must be >= 1, got {video_every}")
    games = dict(played or {})
    missing = [k for k in range(episodes) if k not in games]
    saved_epsilon, saved_rngs = batch.epsilon, list(batch.rngs)  # each game draws from its own generator
    batch.epsilon = batch.epsilon if epsilon is None else float(epsilon)
    try:
        if video is not None and 0 in missing:
            with VideoWriter(video, fps=60 / (envs[0].settings.frameskip * video_every)) as screens:
                games.update(play_games(batch, envs, missing, seed, on_episode, progress, screens, video_every))
        else:
            games.update(play_games(batch, envs, missing, seed, on_episode, progress))
        used = batch.epsilon
    finally:
        batch.epsilon, batch.rngs = saved_epsilon, saved_rngs
    return summarise_games(batch.agent, [games[k] for k in range(episodes)], seed, used)


def summarise_games(agent: Agent, records: list[dict[str, Any]], seed: int, epsilon: float) -> dict[str, Any]:
    """What :func:`evaluate_agent` returns, from the records of its games (as :func:`play_games` gives them):
    ``planner`` is the planner's registry name (``none``: the DQN alone), ``model`` the name of the model it
    plans over (``none``, ``oracle``, ``gan``...)."""
    settings = agent.planner.settings()
    options = {k: v for k, v in settings.items() if k not in ("depth", "tie_tolerance", "blend")}
    stats = game_statistics(records)
    return {
        "episodes": stats.pop("episodes"),
        "seed": seed,
        "epsilon": epsilon,
        "planner": agent.planner.name,
        "model": agent.model_name,
        "search_label": agent.planner.describe(),
        **({"planner_options": options} if options else {}),
        "depth": settings["depth"],
        "scores": stats.pop("scores"),
        "lengths": stats.pop("lengths"),
        "score_mean": stats.pop("score_mean"),
        "score_std": stats.pop("score_std"),
        "score_sem": stats.pop("score_sem"),
        "tie_tolerance": settings["tie_tolerance"],
        "blend": settings["blend"],
        **stats,
    }


def game_statistics(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of a list of game records (as :func:`play_games` gives them): scores and their mean,
    std, standard error; lengths; override rate; cut and distinct games; decisions and their latency."""
    scores = [r["score"] for r in records]
    # Under a deterministic protocol two seeds that draw the same no-op count replay the same game
    # (frame for frame): count the games that differ.
    fingerprints = [r.get("game_sha1") for r in records]
    distinct = len(set(fingerprints)) if None not in fingerprints else None
    ms = np.concatenate([np.asarray(r["latency_ms"], dtype=np.float64) for r in records])
    planned = sum(r.get("planned_decisions", 0) for r in records)
    overrides = sum(r.get("overrides", 0) for r in records)
    # Logs from before the count lack it: no rate then rather than a partial one.
    effective = (sum(r["effective_overrides"] for r in records)
                 if all("effective_overrides" in r for r in records) else None)
    return {
        "episodes": len(records),
        "scores": scores,
        "lengths": [r["length"] for r in records],
        "score_mean": float(np.mean(scores)),
        "score_std": float(np.std(scores)),
        "score_sem": float(np.std(scores, ddof=1) / np.sqrt(len(scores))) if len(scores) > 1 else None,
        "override_rate": overrides / planned if planned else None,
        "effective_override_rate": effective / planned if planned and effective is not None else None,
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
