"""A planner benchmark's results (what ``gantree eval-planner`` writes to benchmark.json) as table cells:
its benchmark.md and the report's tables. Imports neither torch nor the planners, so the report can use it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

BENCHMARK_COLUMNS = ("model", "d", "rule", "agreement", "regret (x DQN)", "opportunity: picks oracle's", "risk: keeps",
                     "overrides", "override precision", "value-diff error", "ms")
"""The columns of :func:`benchmark_cells`."""


def is_benchmark(data: Any) -> bool:
    """Whether a JSON document is a benchmark.json of ``gantree eval-planner`` (any version)."""
    return (isinstance(data, dict) and isinstance(data.get("state_meta"), dict) and isinstance(data.get("rows"), list)
            and all(isinstance(row, dict) and "test" in row and "dynamics" in row for row in data["rows"]))


def share_cell(value: float | None) -> str:
    """A share as a table cell: ``12.3%``, or ``-`` where it is undefined (an empty set)."""
    return "-" if value is None else f"{100 * value:.1f}%"


def by_value_cell(figures: dict[str, Any], split: str) -> str:
    """The opportunity (``split`` ``opportunity``) or risk (``risk``) cell: ``37.3%``, or ``37.3% (40.0% by
    value)`` where picking a twin of the oracle's action makes a difference."""
    by_action = figures["opportunity_agreement" if split == "opportunity" else "risk_keep"]
    by_value = figures.get(f"{split}_zero_regret")
    return share_cell(by_action) if by_value in (None, by_action) else f"{share_cell(by_action)} ({share_cell(by_value)} by value)"


def overrides_cell(figures: dict[str, Any]) -> str:
    """``41.0%``, or ``41.0% (30.0% neutral)`` where some overrides pick an action the oracle values equally
    (rows written before the neutral count show the rate alone)."""
    neutral = figures.get("neutral_override_rate")
    rate = share_cell(figures["override_rate"])
    return rate if not neutral else f"{rate} ({share_cell(neutral)} neutral)"


def precision_cell(figures: dict[str, Any]) -> str:
    """``46.0%``, or ``46.0% (80.0% effective)``: the precision of the overrides that are not neutral."""
    precision, effective = share_cell(figures["override_precision"]), figures.get("effective_override_precision")
    if not figures.get("neutral_override_rate"):
        return precision
    return f"{precision} (all neutral)" if effective is None else f"{precision} ({share_cell(effective)} effective)"


def planner_label(row: dict[str, Any]) -> str:
    """``tree`` or ``MCTS 10 sims`` (``, unvisited q`` where set; rows written before planners were
    recorded are trees)."""
    if row.get("planner", "tree") == "tree":
        return "tree"
    options = row.get("planner_settings") or row.get("planner_options", {})
    simulations, unvisited = options.get("simulations"), row.get("planner_options", {}).get("unvisited")
    return ("MCTS" + ("" if simulations is None else f" {simulations} sims")
            + ("" if unvisited is None else f", unvisited {unvisited}"))


def benchmark_intro(result: dict[str, Any]) -> str:
    """What the benchmark's states are and what judges them."""
    meta = result["state_meta"]
    behaviour = meta["config"].get("behaviour")
    play = "the DQN's play" if behaviour is None else f"the play of the tree over {behaviour}"
    return (f"Planning benchmark: {result['test_states']} held-out states ({result['fit_states']} fit states) of "
            f"{meta['game']} ({meta['protocol']} protocol, {play}), agent {result['agent']}; judged by the oracle "
            "tree at the same depth.")


def benchmark_cells(result: dict[str, Any]) -> list[list[str]]:
    """One row of :data:`BENCHMARK_COLUMNS` per model, depth and decision rule, on the test split."""
    cells = []
    for row in result["rows"]:
        planner = planner_label(row)
        names = {"dqn": "DQN alone", "tree": f"{planner}, strict", "tree_ties_0.02": f"{planner}, ties 0.02"}
        for rule, figures in row["test"].items():
            name = names.get(rule) or f"{rule.split()[0]}: w {figures['blend']:g}, tau {figures['tie_tolerance']:g}"
            ratio = figures["regret_ratio"]
            cells.append([f"{Path(row['dynamics']).stem}{' (bf16)' if row.get('precision') == 'bf16' else ''}",
                          str(row["depth"]), name, share_cell(figures["agreement"]),
                          f"{figures['regret']:.4f} ({'-' if ratio is None else f'{ratio:.2f}x'})",
                          by_value_cell(figures, "opportunity"), by_value_cell(figures, "risk"),
                          overrides_cell(figures), precision_cell(figures), f"{row['value_difference_error']:.4f}",
                          f"{row['ms_per_decision']:.1f}"])
    return cells


def markdown_table(result: dict[str, Any]) -> str:
    """benchmark.md: :func:`benchmark_intro` and :func:`benchmark_cells` as a Markdown table."""
    lines = [benchmark_intro(result), "", "| " + " | ".join(BENCHMARK_COLUMNS) + " |",
             "|" + "---|" * len(BENCHMARK_COLUMNS)]
    lines += ["| " + " | ".join(row) + " |" for row in benchmark_cells(result)]
    return "\n".join(lines) + "\n"
