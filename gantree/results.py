"""What the evaluation files of ``gantree evaluate`` name, read the same whatever version of gantree wrote
them, and the interquartile mean over runs the report draws. Imports neither torch nor the planners, so the
report can use it."""

from __future__ import annotations

import statistics
from typing import Any

import numpy as np


def planner_and_model(result: dict[str, Any]) -> tuple[str, str]:
    """(planner, model) of an evaluation result as :func:`gantree.playing.summarise_games` writes it, or as older files did:
    the model's name under ``planner`` and the planner's under ``search``, or (before MCTS) no planner key:
    the tree wherever a model was named."""
    named = str(result.get("planner", "none"))
    if "model" in result:
        return named, str(result["model"])
    if "search" in result:
        return str(result["search"]), named
    return ("none" if named == "none" else "tree"), named


def standard_error(result: dict[str, Any]) -> float | None:
    """The standard error of the mean score (sample std, ddof 1); computed from the scores for files that
    do not record it; ``None`` for one game."""
    sem = result.get("score_sem")
    scores = [float(score) for score in result.get("scores", [])]
    if sem is None and len(scores) > 1:
        sem = statistics.stdev(scores) / len(scores) ** 0.5
    return sem


def games_played(result: dict[str, Any]) -> str:
    """The game count, with the games cut at the step cap and the distinct games where fewer than played
    (a deterministic protocol replays a game when two seeds draw the same no-op count)."""
    notes, episodes = [], result["episodes"]
    if result.get("truncated_episodes"):
        cap = result.get("max_episode_steps")
        notes.append(f"{result['truncated_episodes']} cut at " + (f"{cap:,} steps" if isinstance(cap, int) else "the step cap"))
    if result.get("distinct_games") is not None and result["distinct_games"] < episodes:
        notes.append(f"{result['distinct_games']} distinct")
    return f"{episodes} ({'; '.join(notes)})" if notes else str(episodes)


def override_share(result: dict[str, Any]) -> str:
    """The share of planned decisions that override the DQN, and where the log counted them the effective
    ones (whose action leads the emulator elsewhere than the DQN's would); ``-`` for the DQN alone or a
    file that does not record it."""
    rate = result.get("override_rate")
    if result.get("depth", 0) <= 0 or rate is None:
        return "-"
    effective = result.get("effective_override_rate")
    share = f"{100 * rate:.1f}%"
    if rate and effective is not None:  # overrides to a twin action change nothing
        share += f" ({100 * effective:.1f}% effective)"
    return share


def protocol_played(result: dict[str, Any]) -> str:
    """The protocol the games were played under (files before it was recorded: the paper's), with the
    epsilon of random actions where there were any."""
    protocol = str(result.get("protocol") or "paper")
    return protocol + (f", epsilon {result['epsilon']:g}" if result.get("epsilon") else "")


def iqm_interval(run_scores, reps: int = 2_000, seed: int = 0, confidence: float = 0.95) -> dict[str, float]:
    """Interquartile mean over runs with a stratified-bootstrap percentile confidence interval.

    ``run_scores``: one score per run (e.g. each seed's mean raw score over its evaluation games), or
    [runs, games] for several games. The IQM is the 25% trimmed mean over all scores, and the
    interval the percentile stratified bootstrap (runs resampled with replacement within each
    game), both as rliable computes them (Agarwal et al. 2021, "Deep Reinforcement Learning at the
    Edge of the Statistical Precipice", https://arxiv.org/abs/2108.13264), with the resamples drawn
    from ``numpy.random.default_rng(seed)`` so that the same seed gives the same interval. Returns
    ``iqm``, ``low``, ``high`` and ``runs``; with one run the interval is that run's score."""
    from scipy.stats import trim_mean

    scores = np.asarray(run_scores, dtype=np.float64)
    if scores.ndim == 1:
        scores = scores[:, None]
    if scores.ndim != 2 or scores.shape[0] < 1 or not np.isfinite(scores).all():
        raise ValueError(f"run_scores must be finite [runs] or [runs, games], got shape {scores.shape}")
    iqm = float(trim_mean(scores, 0.25, axis=None))
    runs, games = scores.shape
    if runs == 1:
        return {"iqm": iqm, "low": iqm, "high": iqm, "runs": 1}
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, runs, size=(reps, runs, games))
    resampled = np.take_along_axis(np.broadcast_to(scores, (reps, runs, games)), picks, axis=1)
    iqms = trim_mean(resampled.reshape(reps, -1), 0.25, axis=1)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(iqms, [tail, 100 - tail])
    return {"iqm": iqm, "low": float(low), "high": float(high), "runs": int(runs)}
