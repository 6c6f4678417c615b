"""What the evaluation files of ``gantree evaluate`` name, read the same whatever version of gantree wrote
them. Imports neither torch nor the planners, so the report can use it."""

from __future__ import annotations

import statistics
from typing import Any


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
        notes.append(f"{result['truncated_episodes']} cut at {result['max_episode_steps']:,} steps")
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
