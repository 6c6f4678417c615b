"""A DQN-confidence gate on the decision rule, measured offline on a finished planning benchmark.

The rule (w, tau) of ``gantree eval-planner`` overrides the DQN wherever the blended score of another action
beats the DQN's own by more than tau. The gate adds a third setting, kappa: an override is kept only where the
DQN itself is unsure, i.e. its own Q of the rule's action is within kappa of its best Q (kappa = inf: no gate,
the plain rule). Where the DQN's Q is far apart the DQN is mostly right (the benchmark's risk set), so the
gate aims at the figures the issue's targets name: override precision, and keeping the oracle's action on
the risk set, at the cost of some opportunity.

No planning is done: the root values of each row come from the benchmark's values.npz, the states (Q and the
oracle's labels) from its state set, so a run takes seconds. (w, tau, kappa) is fitted on the fit split by the
benchmark's own criterion (lowest mean regret, ties to higher agreement; ``--min-override`` as eval-planner's)
and reported on the held-out split beside the plain fitted rule::

    python scripts/confidence_gate.py --benchmark BENCH [--states STATES] [--out OUT]

BENCH is a ``gantree eval-planner --out`` folder (benchmark.json and values.npz), or a benchmark json file
committed under another name (``d12.json``) with its values beside it as ``<stem>-values.npz``; ``--states``
defaults to the state set the json names. Writes OUT/confidence-gate.json and .md (benchmark.md's columns).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from gantree.benchmark_table import overrides_cell, precision_cell, share_cell
from gantree.errors import GantreeError, UsageError
from gantree.files import atomic_write_json, atomic_write_text
from gantree.planner_benchmark import (
    BLENDS,
    TOLERANCES,
    best_rule,
    decision_metrics,
    load_states,
    select_states,
)
from gantree.planning.rule import choose_actions, decision_scores
from gantree.provenance import git_revision

STATE_IDENTITY = ("config", "agent_sha1", "game", "protocol", "states")
"""The state-set meta a benchmark records and the set given must share (how it was made, by which agent)."""
GATE_QUANTILES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""kappa candidates: these quantiles of the DQN's own gap max Q - second Q on the fit states (and inf)."""


def gated_actions(q: np.ndarray, chosen: np.ndarray, greedy: np.ndarray, kappa: float) -> np.ndarray:
    """The rule's actions ``chosen`` where the DQN's Q of them is within ``kappa`` of its best, else the DQN's."""
    rows = np.arange(len(q))
    gap = q[rows, greedy] - q[rows, chosen]
    return np.where(gap <= kappa, chosen, greedy)


def candidates(q: np.ndarray, values: np.ndarray, q_scale: float, greedy: np.ndarray, kappas: list[float]):
    """Every (w, tau, kappa) of the grid with the actions it takes."""
    for blend in BLENDS:
        scores = decision_scores(q, values, blend, q_scale)
        for tau in TOLERANCES:
            chosen = choose_actions(scores, greedy, tau)
            for kappa in kappas:
                yield (blend, tau, kappa), gated_actions(q, chosen, greedy, kappa)


def gate_row(row: dict, values: np.ndarray, states, depth: int, min_override: float) -> dict:
    """The fitted gate of one benchmark row, with the plain fitted rule's and the DQN's figures beside."""
    fit, test = states.split("fit"), states.split("test")
    q = states.q.astype(np.float64)
    oracle = states.oracle[depth]
    greedy = states.greedy
    sorted_q = np.sort(q[fit], axis=1)
    kappas = [float(np.quantile(sorted_q[:, -1] - sorted_q[:, -2], p)) for p in GATE_QUANTILES] + [float("inf")]
    best = best_rule(candidates(q[fit], values[fit], row["q_scale"], greedy[fit], kappas), greedy[fit], oracle[fit],
                     min_override)
    if best is None:
        raise UsageError(f"no gated rule overrides the DQN in >= {min_override:.0%} of the fit states")
    blend, tau, kappa = best
    plain = (row["fitted"]["blend"], row["fitted"]["tie_tolerance"])

    def figures(setting: tuple[float, float, float], index: np.ndarray) -> dict:
        scores = decision_scores(q[index], values[index], setting[0], row["q_scale"])
        chosen = gated_actions(q[index], choose_actions(scores, greedy[index], setting[1]), greedy[index], setting[2])
        return decision_metrics(chosen, greedy[index], oracle[index])

    return {"dynamics": row["dynamics"], "depth": depth, "gate": {"blend": blend, "tie_tolerance": tau,
                                                                  "kappa": kappa},
            "kappa_quantile": None if kappa == float("inf") else GATE_QUANTILES[kappas.index(kappa)],
            "test": {"dqn": decision_metrics(greedy[test], greedy[test], oracle[test]),
                     "fitted": figures((*plain, float("inf")), test), "gated": figures(best, test)},
            "fit": {"fitted": figures((*plain, float("inf")), fit), "gated": figures(best, fit)}}


def table(rows: list[dict]) -> str:
    head = ("| model | d | rule | agreement | regret (x DQN) | opportunity: picks oracle's | risk: keeps | overrides "
            "| override precision |\n|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for row in rows:
        for name, figures in row["test"].items():
            gate = row["gate"]
            rule = {"dqn": "DQN alone", "fitted": "fitted rule, no gate",
                    "gated": f"gated: w {gate['blend']:g}, tau {gate['tie_tolerance']:g}, kappa {gate['kappa']:.4g}"
                             + (f" (q{row['kappa_quantile']:.1f} of the DQN's gap)" if row["kappa_quantile"] else "")}
            ratio = figures["regret_ratio"]
            lines.append(f"| {Path(row['dynamics']).stem} | {row['depth']} | {rule[name]} | "
                         f"{figures['agreement']:.1%} | {figures['regret']:.4f} "
                         f"({'-' if ratio is None else f'{ratio:.2f}x'}) | "
                         f"{share_cell(figures['opportunity_agreement'])} | {share_cell(figures['risk_keep'])} | "
                         f"{overrides_cell(figures)} | {precision_cell(figures)} |")
    return head + "\n".join(lines) + "\n"


ROW_FIELDS = ("dynamics", "depth", "values", "q_scale", "fitted")
"""What :func:`gate_row` reads of a benchmark row (and ``fitted``'s blend and tie_tolerance); a copy row is
skipped, so only its first two are read."""


def benchmark_field(bench, key: str, bench_file: Path):
    """``bench[key]``, or a one-line UsageError naming the field a hand-edited or foreign json lacks."""
    try:
        return bench[key]
    except (KeyError, TypeError, IndexError):
        raise UsageError(f"{bench_file}: not a finished eval-planner benchmark (no {key!r})") from None


def gated_rows(bench, values, bench_file: Path, values_file: Path) -> list[tuple[dict, np.ndarray]]:
    """The benchmark's rows over a model (not copy-last) with their root values, each field checked up front so
    that malformed input is a one-line UsageError rather than a KeyError part way through."""
    rows = benchmark_field(bench, "rows", bench_file)
    if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
        raise UsageError(f"{bench_file}: not a finished eval-planner benchmark (its rows are not a list of rows)")
    kept = []
    for k, row in enumerate(rows):
        for key in ROW_FIELDS[:2]:  # every row's depth is needed (the oracle's labels), the rest of kept rows only
            benchmark_field(row, key, f"{bench_file} row {k}")
        if row["dynamics"] == "copy":
            continue
        for key in ROW_FIELDS[2:]:
            benchmark_field(row, key, f"{bench_file} row {k}")
        for key in ("blend", "tie_tolerance"):
            benchmark_field(row["fitted"], key, f"{bench_file} row {k} fitted")
        if row["values"] not in getattr(values, "files", ()):  # a .npy (one array) names none
            raise UsageError(f"{values_file} holds no values {row['values']!r} (row {k} of {bench_file}, "
                             f"{row['dynamics']} at depth {row['depth']}): not this benchmark's values")
        kept.append((row, values[row["values"]].astype(np.float64)))
    return kept


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", type=Path, required=True, help="a gantree eval-planner --out folder")
    parser.add_argument("--states", type=Path, help="its state set (default: the one benchmark.json names)")
    parser.add_argument("--min-override", type=float, default=0.0, help="as eval-planner's --min-override")
    parser.add_argument("--out", type=Path, help="where to write confidence-gate.json/.md (default: print only)")
    args = parser.parse_args(argv)
    try:
        if args.benchmark.is_dir():
            bench_file, values_file = args.benchmark / "benchmark.json", args.benchmark / "values.npz"
        else:
            bench_file, values_file = args.benchmark, args.benchmark.with_name(f"{args.benchmark.stem}-values.npz")
        try:
            bench = json.loads(bench_file.read_text())
            values = np.load(values_file)
        except (OSError, ValueError) as error:
            raise UsageError(f"{args.benchmark}: not a finished eval-planner folder ({error})") from None
        folder = args.states or Path(benchmark_field(bench, "states", bench_file))
        kept = gated_rows(bench, values, bench_file, values_file)
        depths = sorted({row["depth"] for row in benchmark_field(bench, "rows", bench_file)})
        sizes = (benchmark_field(bench, "fit_states", bench_file), benchmark_field(bench, "test_states", bench_file))
        states = select_states(load_states(folder), int(bench.get("every", 1)), depths, folder)
        made = bench.get("state_meta") or {}
        if {k: made.get(k) for k in STATE_IDENTITY} != {k: states.meta.get(k) for k in STATE_IDENTITY} or \
                (len(states.split("fit")), len(states.split("test"))) != sizes:
            raise UsageError(f"{folder} is not the state set the benchmark {args.benchmark} was measured on "
                             f"(its meta or size differs): give that set with --states")
        rows = [gate_row(row, row_values, states, row["depth"], args.min_override) for row, row_values in kept]
    except GantreeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    text = (f"{len(states.split('test'))} held-out states of {folder} (fit split: {len(states.split('fit'))}), "
            f"rows of {args.benchmark}\n\n{table(rows)}")
    print(text, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out / "confidence-gate.json", {
            "benchmark": str(args.benchmark), "states": str(folder), "rows": rows,
            "command": shlex.join(["python", "scripts/confidence_gate.py", *argv]), "git_revision": git_revision()})
        atomic_write_text(args.out / "confidence-gate.md", text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
