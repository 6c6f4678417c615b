"""The decision rule every planner shares: blend w, trust margin tau, and the planning defaults.

A planner scores each first action ``a`` at the root (the tree: its best leaf; MCTS: its mean
backed-up value) and the agent takes ``choose_actions(decision_scores(Q(root, .), values, w, c),
greedy, tau)``: the values blended with the DQN's own Q, ties within tau going to the DQN's action.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import GantreeError, UsageError

DEFAULT_TIE_TOLERANCE = 0.02
"""tau's default: root scores within 0.02 of the best are ties, and a tie goes to the DQN's action.

Measured on Pong (pretrained/pong/dqn.pt, depth 1 over the oracle): the successors of one state
differ by a paddle's pixel, their values by ~0.04 on average against ~0.10 between the DQN's own
Q(s, a), and a strict argmax over them agreed with the DQN's choice in 20% of 600 decisions: mostly
noise. Over 10 games it scored -14.9 against the DQN's -3.6, and +3.2 with 0.02 (results/pong/README.md).
``gantree eval-planner`` fits tau (and the blend w) for a model on states of its own."""

FLOAT_TIE = 1e-5
"""Scores this close (relative to the best's magnitude, at least 1) are tied even under a zero tau: the
leaf values are fp32, and one leaf evaluated at two positions of a batch can come out a few units in the
last place apart on some CPUs (measured: 3.6e-7 between copy-last's identical leaves on an AVX2 CPU), which
a strict argmax would read as a preference."""

MAX_DEPTH = 64
"""A sanity bound on d (the leaf count A**d is capped separately by ``max_leaves``)."""

PLANNING_DEFAULTS = {"depth": 1, "tie_tolerance": DEFAULT_TIE_TOLERANCE, "blend": 1.0}
"""The decision-rule settings a planning agent uses when neither the caller nor the model gives them."""


def check_depth(depth) -> int:
    """``depth`` as the tree depth d, an integer in 1..MAX_DEPTH, or a one-line UsageError."""
    if isinstance(depth, bool) or not isinstance(depth, int | np.integer) or not 1 <= depth <= MAX_DEPTH:
        shown = repr(depth) if len(repr(depth)) <= 20 else repr(depth)[:17] + "..."
        raise UsageError(f"tree depth must be an integer in 1..{MAX_DEPTH}, got {shown}")
    return int(depth)


def decision_scores(root_q, root_values, blend: float, q_scale: float):
    """Scores of the first actions, ``blend * root_values + (1 - blend) * root_q / q_scale`` (numpy or
    torch, any leading batch shape; float64). ``q_scale`` is ``gamma**d`` in the tree's ``q`` value mode,
    else 1 (the planner's ``q_scale``)."""
    return blend * root_values + (1.0 - blend) * (root_q * 1.0) / q_scale


def choose_actions(scores: np.ndarray, greedy: np.ndarray, tie_tolerance: float) -> np.ndarray:
    """Algorithm 1's choice with a trust margin, batched: scores float [S, A], the DQN's actions int [S]
    -> int64 [S]. Scores within ``tie_tolerance`` of the best (and always within :data:`FLOAT_TIE`) are
    tied; a tie goes to the DQN's action, else to the lowest tied index. Non-finite scores (a model that
    diverged) are an error: a NaN would silently lose every comparison."""
    if not tie_tolerance >= 0:
        raise UsageError(f"tie tolerance must be a number >= 0, got {tie_tolerance}")
    scores = np.asarray(scores, dtype=np.float64)
    greedy = np.asarray(greedy, dtype=np.int64)
    broken = ~np.isfinite(scores).all(axis=-1)
    if broken.any():
        raise GantreeError(f"non-finite decision scores (NaN or inf) in {int(broken.sum())} of {len(scores)} "
                           "states: the model's predicted frames or the Q-network's values are broken")
    rows = np.arange(len(scores))
    best = scores.max(axis=1, keepdims=True)
    tied = scores >= best - tie_tolerance - FLOAT_TIE * np.maximum(1.0, np.abs(best))
    return np.where(tied[rows, greedy], greedy, tied.argmax(axis=1)).astype(np.int64)


def stored_rule_at(defaults: dict[str, Any] | None, depth: int | None) -> dict[str, Any]:
    """The part of a model's ``planning_defaults`` that holds at ``depth``: all of it at its own depth (or
    ``None``), else ``{"depth": depth}`` with the blend and tie_tolerance fitted at that depth, if any."""
    stored = dict(defaults or {})
    if depth is not None and depth != stored.get("depth"):
        stored = {"depth": depth, **stored.get("by_depth", {}).get(depth, {})}
    return stored


def planning_settings(model, depth: int | None = None, tie_tolerance: float | None = None,
                      blend: float | None = None) -> dict[str, Any]:
    """depth, tie_tolerance and blend for planning over ``model``: each explicit argument, else the
    model's own ``planning_defaults`` (a ``planning.pt`` checkpoint's, fitted by ``gantree eval-planner``;
    with another depth than its default, the rule fitted at that depth, or none), else
    :data:`PLANNING_DEFAULTS`."""
    stored = stored_rule_at(getattr(model, "planning_defaults", None), depth)
    given = {"depth": depth, "tie_tolerance": tie_tolerance, "blend": blend}
    settings = {key: given[key] if given[key] is not None else stored.get(key, default)
                for key, default in PLANNING_DEFAULTS.items()}
    settings["depth"] = check_depth(settings["depth"])
    return settings


LEGACY_TIE_TOLERANCE = 1e-6
"""The tie tolerance of files written before tau was an option: the paper's strict argmax."""


def describe_rule(blend: float | None, tie_tolerance: float | None) -> str:
    """How tables and reports name a decision rule: ``ties within 0.02``, ``w 0.5, ties within 0.02``, or
    ``strict argmax`` for tau 0 (files written before tau was an option used 1e-6: the same)."""
    tolerance = LEGACY_TIE_TOLERANCE if tie_tolerance is None else tie_tolerance
    ties = "strict argmax" if tolerance <= LEGACY_TIE_TOLERANCE else f"ties within {tolerance:g}"
    return ties if blend is None or blend == 1.0 else f"w {blend:g}, {ties}"


def describe_member_rules(members: list[dict[str, Any]]) -> str:
    """A consensus's rules, one per member tree: ``gan w 0.7, strict argmax; l2 w 0.8, ties within 0.005``."""
    return "; ".join(f"{m['model']} {describe_rule(m.get('blend'), m.get('tie_tolerance'))}" for m in members)
