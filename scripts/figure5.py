"""Figure 5 from agent run folders: the plot (PNG) and every evaluation's raw numbers (JSON, Markdown).

    python scripts/figure5.py RUN_FOLDER [RUN_FOLDER ...] --out results/pong/figure5 [--keep-runs]

Each RUN_FOLDER is a ``gantree train-agent`` run (config.json + metrics.jsonl); runs still training are
drawn up to their latest evaluation and marked as such. The plot is the one ``gantree report`` embeds:
per agent, the IQM over its seeds at each evaluation step, with a 95% stratified-bootstrap band (as rliable computes it).
``--keep-runs`` also copies each run's small files (config.json, metrics.jsonl, summary.json) to
OUT/runs/<run folder name>/, so that ``gantree report`` and this script can redraw the figure from
the committed results alone (checkpoints and replay buffers stay where they are).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

from gantree.files import atomic_write_text
from gantree.report.plots import PLOT_DPI, curve_figure, shared_steps
from gantree.report.scan import game_key, scan


def mean_of_evaluations(record: dict) -> float:
    """A run's mean evaluation score over all its evaluations (each the mean of its games)."""
    return sum(e["score_mean"] for e in record["evaluations"]) / len(record["evaluations"])


def draw_and_record(found, out: Path) -> tuple[list[dict], list[str]]:
    """Figure 5 per game into ``out``; every run's record (curves.json) and every evaluation's table row."""
    records = []
    lines = ["| game | agent | seed | agent steps | raw score per evaluation game | mean |", "|---|---|---|---|---|---|"]
    games = sorted({r.game for r in found.runs}, key=game_key)
    for game in games:
        runs = sorted((r for r in found.runs if r.game == game), key=lambda r: (r.label, r.config.get("seed", 0)))
        png = out / ("figure5.png" if len(games) == 1 else f"figure5-{game}.png")
        curve_figure(game, runs).savefig(png, dpi=PLOT_DPI)
        for run in runs:
            seed = run.config.get("seed")
            records.append({"game": game, "agent": run.label, "seed": seed, "folder": str(run.folder),
                            "finished": run.finished, "agent_steps_planned": run.config.get("agent_steps"),
                            "evaluations": [{k: e[k] for k in ("agent_steps", "frames", "scores", "score_mean",
                                                               "latency_ms_mean") if k in e} for e in run.evals]})
            for e in run.evals:
                lines.append(f"| {game} | {run.label} | {seed} | {e['agent_steps']:,} | "
                             f"{', '.join(f'{s:g}' for s in e['scores'])} | {e['score_mean']:.1f} |")
        latest = ", ".join(f"{r.evals[-1]['agent_steps']:,}" for r in runs)
        print(f"{png}: {len(runs)} runs ({sum(r.finished for r in runs)} finished, latest evaluations at "
              f"{latest} agent steps)")
    return records, lines


def summary_table(records: list[dict]) -> list[str]:
    """One row per run: finished, evaluations, the last one and the mean of all."""
    summary = ["| game | agent | seed | finished | evaluations (agent steps) | last evaluation | mean of all evaluations |",
               "|---|---|---|---|---|---|---|"]
    for r in records:
        last = r["evaluations"][-1]
        summary.append(f"| {r['game']} | {r['agent']} | {r['seed']} | {'yes' if r['finished'] else 'no'} | "
                       f"{len(r['evaluations'])} (to {last['agent_steps']:,}) | {last['score_mean']:.1f} | "
                       f"{mean_of_evaluations(r):.2f} |")
    return summary


def last_shared(group: list[dict]) -> tuple[list[dict], int | None]:
    """Each record's evaluation at the last agent step every record of ``group`` reached (the plot's and the
    report's), and that step where some seed went further (None where all stop there); each one's last where
    their schedules never meet."""
    shared = shared_steps([SimpleNamespace(evals=r["evaluations"]) for r in group])  # it reads run.evals alone
    if not shared:
        return [r["evaluations"][-1] for r in group], None
    finals = [[e for e in r["evaluations"] if int(e["agent_steps"]) == shared[-1]][-1] for r in group]
    beyond = any(int(r["evaluations"][-1]["agent_steps"]) != shared[-1] for r in group)
    return finals, shared[-1] if beyond else None


def aggregate_table(records: list[dict]) -> list[str]:
    """One row per game and agent: the means over its seeds (the last evaluation's at one agent step)."""
    aggregate = ["| game | agent | seeds | last evaluation, mean over seeds (each seed) | "
                 "mean of all evaluations, mean over seeds (each seed) |", "|---|---|---|---|---|"]
    for game, agent in sorted({(r["game"], r["agent"]) for r in records}):
        group = [r for r in records if r["game"] == game and r["agent"] == agent]
        finals, step = last_shared(group)  # a seed still training would mix budgets into the mean
        last = [e["score_mean"] for e in finals]
        at = "" if step is None else f" at {step:,} agent steps"
        overall = [mean_of_evaluations(r) for r in group]
        aggregate.append(f"| {game} | {agent} | {len(group)} | {sum(last) / len(last):.1f}{at} "
                         f"({', '.join(f'{x:.1f}' for x in last)}) | {sum(overall) / len(overall):.2f} "
                         f"({', '.join(f'{x:.2f}' for x in overall)}) |")
    return aggregate


def wide_table(records: list[dict]) -> list[str]:
    """One row per evaluation step, one column per run."""
    steps = sorted({e["agent_steps"] for r in records for e in r["evaluations"]})
    columns = [f"{r['agent']} seed {r['seed']}" for r in records]
    wide = ["| agent steps | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for step in steps:
        cells = []
        for r in records:
            score = next((e["score_mean"] for e in r["evaluations"] if e["agent_steps"] == step), None)
            cells.append("\u2014" if score is None else f"{score:.1f}")
        wide.append(f"| {step:,} | " + " | ".join(cells) + " |")
    return wide


def keep_runs(found, out: Path) -> None:
    """Copy each run folder's small files to OUT/runs/<its name>/ (runs read from a curves.json have none)."""
    for run in found.runs:
        kept = out / "runs" / run.folder.name
        if run.source is not None or kept.resolve() == run.folder.resolve():
            continue
        kept.mkdir(parents=True, exist_ok=True)
        for name in ("config.json", "metrics.jsonl", "summary.json"):
            if (run.folder / name).is_file():
                shutil.copy2(run.folder / name, kept / name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--keep-runs", action="store_true", help="copy each run's config, metrics and summary to OUT/runs/")
    args = parser.parse_args()
    found = scan(args.runs)
    if not found.runs:
        raise SystemExit(f"error: no agent run with an evaluation under {', '.join(map(str, args.runs))}")
    args.out.mkdir(parents=True, exist_ok=True)
    records, lines = draw_and_record(found, args.out)
    summary, aggregate = summary_table(records), aggregate_table(records)
    if args.keep_runs:
        keep_runs(found, args.out)
    atomic_write_text(args.out / "curves.json", json.dumps(records, indent=1) + "\n")
    atomic_write_text(args.out / "curves.md", "\n".join(aggregate) + "\n\n" + "\n".join(wide_table(records)) + "\n\n"
                      + "\n".join(summary) + "\n\n" + "\n".join(lines) + "\n")
    print("\n".join(aggregate))
    print("\n".join(summary))


if __name__ == "__main__":
    main()
