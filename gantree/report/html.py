"""``gantree report``: one self-contained HTML page from results folders and run folders.

Every input path is scanned recursively for what the other commands write, and each part found becomes a
section; a part that is missing is left out with a one-line note saying which command produces it:

- ``metrics.json`` (``gantree eval-model``): the paper's Table 1 regenerated, per game, model and horizon,
  with the paper's own 1-step numbers beside ours, and a plot of PSNR on changed pixels against the horizon.
- ``figure3.png``, ``figure4.png`` (+ ``figure4.json``), ``rollout.gif`` (``gantree figures``).
- ``evaluation.json`` (``gantree evaluate``): raw scores of DQN alone and DQN + tree search.
- agent run folders, ``config.json`` + ``metrics.jsonl`` (``gantree train-agent``): Figure 5, the raw
  evaluation score against agent steps, IQM over seeds with a 95% stratified-bootstrap band (as rliable computes it), and the final scores.
- ``plan.json`` + ``plan.png`` (:func:`gantree.report.plots.draw_plan`): one planning decision drawn.

What is found is read by :mod:`gantree.report.scan`, the plots are drawn by :mod:`gantree.report.plots`.
Each table carries the command, config and git revision behind it in a ``<details>`` block. Images are
embedded as base64 data URIs and the page has no script, so the one file is the whole report, readable
offline. Nothing here imports torch: a report is built from JSON, JSONL and images alone.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from .. import __version__
from ..benchmark_table import BENCHMARK_COLUMNS, benchmark_cells, benchmark_intro
from ..configs import ReportConfig as _ReportOptions
from ..errors import UsageError
from ..files import atomic_write_text, read_json
from ..models.kinds import SHUFFLED
from ..results import games_played, iqm_interval, override_share, protocol_played, standard_error
from .plots import PLOT_DPI, agent_groups, curve_figure, draw_plan, finish_axes, shared_steps
from .scan import (
    MODEL_NOTES,
    MODEL_ORDER,
    ORACLE,
    PAPER_ROW_NAMES,
    PAPER_TABLE1,
    TABLE_HORIZONS,
    AgentRun,
    FigureSet,
    Found,
    Prediction,
    base_model,
    game_key,
    game_name,
    is_number,
    is_read,
    model_key,
    scan,
)

__all__ = ["ORACLE", "ReportConfig", "build_report", "curve_figure", "draw_plan", "render", "report_settings", "run_report", "scan"]

IMAGE_TYPES = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}

COMMANDS = {
    "metrics": "gantree eval-model --checkpoint GAN.pt MATHIEU.pt ... --data DATA --out results/GAME/prediction",
    "figures": "gantree figures --checkpoint GAN.pt --data DATA --out results/GAME/figures",
    "evaluation": "gantree evaluate --agent RUN --out results/GAME/eval/NAME [--planner tree --depth 1 "
                  "--dynamics GAN.pt|copy|oracle]",
    "curves": "gantree train-agent --game GAME --seed SEED --out runs/NAME [--planner tree --dynamics GAN.pt|oracle]"
              ", for each seed and agent",
    "benchmark": "gantree eval-planner --states STATES --agent AGENT --dynamics MODEL.pt --depth 1 --out OUT",
    "plan": "gantree plan --agent RUN --dynamics GAN.pt|copy|oracle --out results/GAME/plan (plan.png and plan.json)",
}


# --- the command ------------------------------------------------------------------------------------------
def build_report(inputs: list[Path], out: Path, title: str | None = None) -> Path:
    """Scan ``inputs`` (folders recursively, or result files), write the HTML page to ``out``; returns ``out``.

    Raises ``UsageError`` for an input path that does not exist; anything found but unreadable or not in
    the expected format is listed at the end of the page rather than failing the report.
    """
    inputs = [Path(p) for p in inputs]
    if not inputs:
        raise UsageError("give at least one results folder, run folder or result file")
    absent = [str(p) for p in inputs if not p.exists()]
    if absent:
        raise UsageError(f"no such file or folder: {', '.join(absent)}")
    unread = [str(p) for p in inputs if p.is_file() and not is_read(p)]
    if unread:
        raise UsageError(f"{', '.join(unread)}: not a file the report reads (a .json or .jsonl result, or a "
                         "figure it embeds); give it a results folder or a result file")
    found = scan(inputs)
    page = render(found, title, inputs)
    written = atomic_write_text(out, page)  # a killed build never leaves half a page under the real name
    if not (found.predictions or found.figures or found.evaluations or found.runs or found.plans or found.benchmarks):
        print(f"gantree report: no results found under {', '.join(map(str, inputs))}: the page says what each "
              "section needs", file=sys.stderr)
    if found.skipped:
        path, why = found.skipped[0]
        print(f"gantree report: {len(found.skipped)} file(s) could not be used (listed at the end of the page), "
              f"e.g. {path}: {why}", file=sys.stderr)
    return written


# --- HTML pieces ------------------------------------------------------------------------------------------
def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _num(value: Any, digits: int = 2) -> str:
    """A number for a table cell; missing or non-finite values are a dash."""
    if not is_number(value) or not math.isfinite(value):
        return "\u2014"
    return f"{value:.{digits}f}"


def _table(headers: list[str], rows: list[list[str]], caption: str = "", classes: dict[int, str] | None = None
           ) -> str:
    """A table from already-escaped cells; ``classes`` gives a CSS class to some columns (by index)."""
    classes = classes or {}

    def cell(tag: str, k: int, text: str) -> str:
        css = f' class="{classes[k]}"' if k in classes else ""
        return f"<{tag}{css}>{text}</{tag}>"

    head = "".join(cell("th", k, h) for k, h in enumerate(headers))
    body = "\n".join("<tr>" + "".join(cell("td", k, c) for k, c in enumerate(row)) + "</tr>" for row in rows)
    top = f"<caption>{caption}</caption>" if caption else ""
    return f'<table>{top}<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody></table>'


def _missing(what: str, command: str) -> str:
    return f'<p class="missing">not available: {_e(what)} (produce it with <code>{_e(command)}</code>)</p>'


def _provenance(entries: list[tuple[str, dict[str, Any]]], summary: str = "Provenance: command, config, git revision"
                ) -> str:
    """A collapsed block, one entry per source: ``(source, {"command", "git revision", "config", ...})``."""
    parts = []
    for source, fields in entries:
        items = []
        for key, value in fields.items():
            if isinstance(value, dict | list):
                items.append(f"<dt>{_e(key)}</dt><dd><pre>{_e(json.dumps(value, indent=2, default=str))}</pre></dd>")
            else:
                shown = "not recorded" if value in (None, "") else value
                items.append(f"<dt>{_e(key)}</dt><dd><code>{_e(shown)}</code></dd>")
        parts.append(f"<h4>{_e(source)}</h4><dl>{''.join(items)}</dl>")
    return f"<details><summary>{_e(summary)}</summary>{''.join(parts)}</details>"


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _image(path: Path, alt: str, caption: str) -> str:
    """An image file embedded in a captioned figure (or a note when it cannot be read)."""
    try:
        data = path.read_bytes()
    except OSError as error:
        return f'<p class="missing">not available: {_e(path)} ({_e(error.strerror or error)})</p>'
    uri = _data_uri(data, IMAGE_TYPES.get(path.suffix.lower(), "application/octet-stream"))
    return (f'<figure><img src="{uri}" alt="{_e(alt)}"><figcaption>{caption}'
            f' <span class="source">({_e(path)})</span></figcaption></figure>')


def _plot(figure: Figure, alt: str, caption: str) -> str:
    """A matplotlib figure as an embedded PNG in a captioned figure."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=PLOT_DPI)
    uri = _data_uri(buffer.getvalue(), "image/png")
    return f'<figure><img src="{uri}" alt="{_e(alt)}"><figcaption>{caption}</figcaption></figure>'


# --- sections ---------------------------------------------------------------------------------------------
def _section_table1(found: Found) -> str:
    parts = ['<h2 id="table1">1. Prediction quality: Table 1 regenerated</h2>']
    if not found.predictions:
        return parts[0] + _missing("prediction metrics (metrics.json)", COMMANDS["metrics"])
    parts.append(
        "<p>Open-loop prediction with the true actions on held-out windows: at horizon <i>h</i> the model has been "
        "fed its own predictions for <i>h</i>&minus;1 steps. PSNR, Sharp.Diff. and SSIM are on uint8 frames "
        "(peak 255); <i>PSNR changed</i> is PSNR on the pixels where the true frame differs from the last input "
        "frame (in Pong fewer than 1% change per step, so full-frame PSNR mostly measures the background). "
        "The <i>paper convention</i> is PSNR and Sharp.Diff. on [&minus;1, 1] frames with peak 1, the convention "
        "the paper's Table 1 most likely used (about 6 dB below the uint8 one): compare the paper's numbers, in "
        "the shaded columns, with ours in that convention. The paper reports 1-step numbers after 300,000 "
        "training iterations, for its action-conditional network (our <code>gan</code>) and the non-action "
        "Mathieu et al. network (our <code>mathieu</code>).</p>")
    parts.append(_models_legend(found))
    parts.append(_table1_side_by_side(found))
    for prediction in found.predictions:
        parts.append(_prediction_block(prediction))
    return "\n".join(parts)


def model_description(model: str, checkpoint: str | None) -> str:
    """What a row of an eval-model table is: the kind's description, and where its weights came from
    (a shipped file, a training checkpoint at some iteration, or a run)."""
    if model.endswith(SHUFFLED):  # eval-model --action-shuffle's second row of a model
        return (f"{model_description(model[:-len(SHUFFLED)], checkpoint)}; fed another window's actions "
                "(the action-shuffle test)")
    kind = base_model(model)
    if kind not in MODEL_NOTES and checkpoint:  # a row named by the user (gan_2000, demo_gan): its file's kind
        kind = _checkpoint_kind(model, Path(checkpoint)) or kind
    what = MODEL_NOTES.get(kind, "a dynamics model")
    if not checkpoint:
        return what
    path = Path(checkpoint)
    if "pretrained" in path.parts:
        where = f"the shipped {'/'.join(path.parts[path.parts.index('pretrained') + 1:])}"
    elif path.stem.startswith("ckpt-") and path.stem[5:].isdigit():
        where = f"the training checkpoint at iteration {int(path.stem[5:]):,} of the run {path.parent.parent.name}"
    elif path.name == "model.pt":
        where = f"the run {path.parent.name}"
    else:
        where = str(path)
    return f"{what}; {where}"


def _checkpoint_kind(model: str, checkpoint: Path) -> str | None:
    """The kind of a user-named row's checkpoint: its train-model run's config.json where that is found
    beside it, else a kind in the file's name (gan-fast.pt), the row's name (gan_2000) or the run folder's
    name (beam_rider-gan-crop32, for model.pt or checkpoints/ckpt-*.pt)."""
    run = checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else checkpoint.parent
    config = read_json(run / "config.json")
    if isinstance(config, dict) and config.get("model") in MODEL_NOTES:
        return config["model"]
    stem = checkpoint.stem
    run_words = run.name.split("-") if stem == "model" or run != checkpoint.parent else []
    return next((k for k in MODEL_ORDER if stem == k or stem.startswith(f"{k}-") or model.startswith(k)
                 or k in run_words), None)


def _models_legend(found: Found) -> str:
    described: dict[str, set[str]] = {}
    for p in found.predictions:
        checkpoints = p.info.get("checkpoints") or {}
        for m in p.models:
            checkpoint = checkpoints.get(m.removesuffix(SHUFFLED))
            described.setdefault(m, set()).add(model_description(m, checkpoint))
    # A name whose files differ between results (each game's gan) is described by its kind alone.
    described = {m: next(iter(d)) if len(d) == 1 else model_description(m, None) for m, d in described.items()}
    items = "".join(f"<li><code>{_e(m)}</code>: {_e(described[m])}</li>" for m in sorted(described, key=model_key))
    return f"<ul class='legend'>{items}</ul>"


def _is_shipped(prediction: Prediction, model: str) -> bool:
    checkpoint = str((prediction.info.get("checkpoints") or {}).get(model, ""))
    return Path(checkpoint).name == f"{model}.pt" and "pretrained" in Path(checkpoint).parts


def table1_source(found: Found, game: str, model: str) -> Prediction | None:
    """The one eval-model result a Table 1 row shows: one in a folder named ``prediction`` (each game's main
    comparison, on the data its models were trained on: the folder ``gantree experiment`` writes, and
    results/GAME/prediction), then the shipped model of that kind where one was measured (another folder may
    score it on other data, e.g. the agent's play), then the result that scored the most models, then the first."""
    ours = [p for p in found.predictions if p.game == game and 1 in p.metrics.get(model, {})]
    if not ours:
        return None
    return max(ours, key=lambda p: (Path(p.path).parent.name == "prediction", _is_shipped(p, model), len(p.models),
                                    -ours.index(p)))


def _table1_side_by_side(found: Found) -> str:
    """The paper's eight Table 1 rows with ours beside each (1 step, paper convention): one row each, from
    :func:`table1_source` (every other result has its own table below)."""
    rows, sources = [], []
    for (game, model), (paper_psnr, paper_sharp) in sorted(PAPER_TABLE1.items(), key=lambda k: game_key(k[0][0])):
        p = table1_source(found, game, model)
        name = f"{game_name(game)} {PAPER_ROW_NAMES[model]} (<code>{model}</code>)"
        if p is None:
            rows.append([name, _num(paper_psnr, 1), "not measured", _num(paper_sharp, 1), "not measured", ""])
            continue
        m = p.metrics[model][1]
        rows.append([name, _num(paper_psnr, 1), _num(m.get("psnr_paper")), _num(paper_sharp, 1),
                     _num(m.get("sharp_diff_paper")), _e(p.path)])
        if all(p is not s for s in sources):
            sources.append(p)
    table = _table(["network", "paper PSNR", "our PSNR", "paper Sharp.Diff.", "our Sharp.Diff.", "source"], rows,
                   caption="Table 1 side by side: 1-step PSNR / Sharp.Diff. in dB, paper convention",
                   classes={1: "paper", 3: "paper", 5: "t"})
    return "<h3>Table 1 side by side</h3>" + table + _provenance([_prediction_provenance(p) for p in sources])


def _prediction_provenance(prediction: Prediction) -> tuple[str, dict[str, Any]]:
    info = prediction.info
    return str(prediction.path), {"command": info.get("command"), "git revision": info.get("git_revision"),
                                  "checkpoints": info.get("checkpoints"), "seconds": info.get("seconds"),
                                  "config": info.get("config")}


def _prediction_block(prediction: Prediction) -> str:
    any_model = next(iter(prediction.metrics.values()))
    horizons = [h for h in TABLE_HORIZONS if any(h in prediction.metrics[m] for m in prediction.models)]
    rows = []
    for model in prediction.models:
        for h in horizons:
            m = prediction.metrics[model].get(h)
            if m is None:
                continue
            paper = PAPER_TABLE1.get((prediction.game, model)) if h == 1 else None
            rows.append([f"<code>{_e(model)}</code>", str(h), _num(m.get("psnr")), _num(m.get("psnr_changed")),
                         _num(m.get("sharp_diff")), _num(m.get("ssim"), 4), _num(m.get("psnr_paper")),
                         _num(paper[0], 1) if paper else "", _num(m.get("sharp_diff_paper")),
                         _num(paper[1], 1) if paper else ""])
    first = any_model.get(1, next(iter(any_model.values())))
    changed, skipped = first.get("psnr_changed_frames"), first.get("psnr_changed_nan")
    coverage = (f" At h = 1, PSNR changed is over the {changed} of {changed + skipped} windows whose true frame "
                "changed." if isinstance(changed, int) and isinstance(skipped, int) else "")
    caption = (f"{_e(game_name(prediction.game))}: {_e(prediction.split)} split, "
               f"{_e(prediction.windows if prediction.windows is not None else '?')} windows, horizons "
               f"{', '.join(map(str, horizons))}; dB except SSIM.{_e(coverage)}")
    headers = ["model", "horizon", "PSNR", "PSNR changed", "Sharp.Diff.", "SSIM", "PSNR (paper conv.)",
               "paper's PSNR", "Sharp.Diff. (paper conv.)", "paper's Sharp.Diff."]
    table = _table(headers, rows, caption=caption, classes={7: "paper", 9: "paper"})
    return (f"<h3>{_e(game_name(prediction.game))} <span class='source'>({_e(prediction.path)})</span></h3>"
            + table + _provenance([_prediction_provenance(prediction)]) + _horizon_plot(prediction))


def _horizon_plot(prediction: Prediction) -> str:
    figure = Figure(figsize=(6.4, 3.4), dpi=PLOT_DPI)
    ax = figure.add_subplot()
    drawn = 0
    for model in prediction.models:
        points = [(h, m.get("psnr_changed")) for h, m in prediction.metrics[model].items()]
        points = [(h, v) for h, v in points if isinstance(v, int | float) and math.isfinite(v)]
        if points:
            h, v = zip(*points)
            ax.plot(h, v, marker="o", markersize=3, label=model, linestyle="--" if model == "copy_last" else "-")
            drawn += 1
    if not drawn:
        return _missing(f"{game_name(prediction.game)} PSNR on changed pixels (no finite value in {prediction.path})",
                        COMMANDS["metrics"])
    finish_axes(figure, ax, "horizon h (open-loop steps)", "PSNR, changed pixels (dB, uint8)",
                 f"{game_name(prediction.game)}: PSNR on changed pixels vs horizon")
    return _plot(figure, f"{game_name(prediction.game)} PSNR changed vs horizon",
                 f"PSNR on the changed pixels against the open-loop horizon, per model "
                 f"({_e(game_name(prediction.game))}, {_e(prediction.path)}).")


def _section_figures(found: Found) -> str:
    head = '<h2 id="figures">2. Prediction figures</h2>'
    if not found.figures:
        return head + _missing("prediction figures (figure3.png, figure4.png, rollout.gif)", COMMANDS["figures"])
    parts = [head]
    for figures in found.figures:
        model = (figures.figure4_json or {}).get("model")
        parts.append(f"<h3>{_e(figures.folder)}" + (f": <code>{_e(model)}</code>" if model else "") + "</h3>")
        if figures.figure3:
            parts.append(_image(figures.figure3, "Figure 3", "<b>Figure 3.</b> The prediction of the next frame at "
                                "each scale of the generator, coarse to fine, beside the input frames and the "
                                "true next frame."))
        else:
            parts.append(_missing("Figure 3 (figure3.png)", COMMANDS["figures"]))
        if figures.figure4:
            parts.append(_image(figures.figure4, "Figure 4", "<b>Figure 4.</b> From one history, the next frame "
                                "predicted for every action, and each prediction minus the one for NOOP (what the "
                                "action changes)."))
            parts.append(_action_differences(figures))
        else:
            parts.append(_missing("Figure 4 (figure4.png)", COMMANDS["figures"]))
        if figures.rollout:
            parts.append(_image(figures.rollout, "open-loop rollout", "<b>Rollout.</b> Open loop with the true "
                                "actions, the model fed its own predictions: truth | prediction | |difference|."))
        else:
            parts.append(_missing("rollout GIF (rollout.gif)", COMMANDS["figures"]))
    return "\n".join(parts)


def _action_differences(figures: FigureSet) -> str:
    """Figure 4's JSON: how much each action changes the prediction (all zero: the model ignores actions)."""
    data = figures.figure4_json or {}
    differences = data.get("mean_abs_difference_to_reference")
    if not isinstance(differences, dict):
        return _missing("the per-action differences of Figure 4 (figure4.json)", COMMANDS["figures"])
    reference = data.get("reference_action", "action 0")
    rows = [[_e(action), _num(value, 3)] for action, value in differences.items()]
    table = _table(["action a_t", f"mean |prediction \u2212 prediction for {reference}| (0..255)"], rows,
                   caption="Figure 4 in numbers: 0 for every action means the model ignores the action")
    source = str(figures.figure4.with_suffix(".json")) if figures.figure4 else str(figures.folder)
    made = figures.provenance or {}  # figures.json, where `gantree figures` wrote one
    inputs = {k: v for k, v in made.items() if k not in ("command", "git_revision")}
    return table + _provenance([(source, {
        "command": made.get("command") or "not recorded (its command is: " + COMMANDS["figures"] + ")",
        "git revision": made.get("git_revision"),
        "config": {**inputs, **{k: v for k, v in data.items() if k != "mean_abs_difference_to_reference"}}})])


def _section_scores(found: Found) -> str:
    head = '<h2 id="scores">3. Agent scores</h2>'
    if not found.evaluations:
        return head + _missing("agent evaluations (evaluation.json)", COMMANDS["evaluation"])
    rows, sources = [], []
    for evaluation in found.evaluations:
        d = evaluation.data
        latency = d.get("latency_ms") if isinstance(d.get("latency_ms"), dict) else {}
        learned = d.get("dynamics") if evaluation.model not in ("copy", "oracle", "none") else None
        overrides = override_share(d)
        rows.append([_e(game_name(str(d.get("game")))), _e(evaluation.label), _e(learned or "\u2014"),
                     _e(protocol_played(d)),
                     f"{_num(d.get('score_mean'), 1)} \u00b1 {_num(d.get('score_std'), 1)}",
                     _num(standard_error(d), 1), _e(games_played(d) if "episodes" in d else "?"),
                     _e("\u2014" if overrides == "-" else overrides),
                     f"{_num(latency.get('p50'))} / {_num(latency.get('p95'))}",
                     _e(evaluation.path)])
        sources.append((str(evaluation.path), {
            "command": d.get("command"), "git revision": d.get("git_revision"),
            "config": {"agent_path": d.get("agent_path"), "planner": evaluation.planner, "model": evaluation.model,
                       **{k: d.get(k) for k in ("depth", "dynamics", "protocol", "noop_max", "epsilon", "seed",
                                                "episodes") if k in d}}}))
    table = _table(["game", "agent", "learned model", "protocol", "raw score (mean \u00b1 std over games)", "s.e.",
                    "games", "overrides of the DQN", "ms per decision (p50 / p95)", "source"], rows,
                   caption="Full games, raw (unclipped) scores; s.e.: the standard error of the mean; games: "
                           "distinct ones where fewer (a deterministic protocol replays a game when two seeds draw "
                           "the same no-op count); overrides: the share of decisions where the planner chose "
                           "another action than the DQN's greedy one (effective: one that leads the emulator "
                           "elsewhere). The oracle plans on the real emulator: an upper bound for tree search, "
                           "not a learned model.", classes={1: "t", 2: "t", 9: "t"})
    return head + table + _provenance(sources)


def _section_curves(found: Found) -> str:
    head = '<h2 id="curves">4. Learning curves (Figure 5)</h2>'
    if not found.runs:
        return head + _missing("agent learning curves (run folders with metrics.jsonl and config.json)",
                               COMMANDS["curves"])
    frameskips = sorted({str((r.config.get("env_settings") or {}).get("frameskip", "?")) for r in found.runs})
    parts = [head, "<p>Raw evaluation score (full games, unclipped) against agent steps (1 agent step = "
                   f"{_e(' or '.join(frameskips))} emulator frames). Each line is the mean over the seeds of one game "
                   "and agent, evaluated at the same steps: the interquartile mean (IQM) over the seeds, with its 95% "
                   "stratified-bootstrap confidence interval as the band (as rliable computes it; no band for a single seed). The oracle tree plans on the real emulator: an upper bound, "
                   "not a learned model.</p>"]
    for game in sorted({r.game for r in found.runs}, key=game_key):
        runs = [r for r in found.runs if r.game == game]
        parts.append(f"<h3>{_e(game_name(game))}</h3>")
        parts.append(_curve_plot(game, runs))
        parts.append(_final_table(game, runs))
    return "\n".join(parts)



def _curve_plot(game: str, runs: list[AgentRun]) -> str:
    return _plot(curve_figure(game, runs), f"Figure 5, {game_name(game)}", f"<b>Figure 5 ({_e(game_name(game))}).</b> Raw evaluation "
                 "score vs agent steps: line = interquartile mean over seeds, band = its 95% stratified-bootstrap "
                 "confidence interval (as rliable computes it; no band for one seed).")


def _final_table(game: str, runs: list[AgentRun]) -> str:
    rows, sources = [], []
    for label, group in agent_groups(runs).items():
        finals = _common_finals(group)
        means = np.array([float(f["score_mean"]) for f in finals])
        per_seed = ", ".join(f"seed {run.config.get('seed', '?')}: {_num(f['score_mean'], 1)} \u00b1 "
                             f"{_num(f.get('score_std'), 1)}" for run, f in zip(group, finals))
        steps = sorted({int(f["agent_steps"]) for f in finals})
        done = sum(run.finished for run in group)
        estimate = iqm_interval(means)
        across = (f"{_num(means.mean(), 1)} \u00b1 {_num(means.std(), 1)}; IQM {_num(estimate['iqm'], 1)} "
                  f"[{_num(estimate['low'], 1)}, {_num(estimate['high'], 1)}]") if len(group) > 1 else \
            f"{_num(means[0], 1)} (one seed)"
        seeds = [run.config.get("seed") for run in group]
        repeated = sorted({str(s) for s in seeds if seeds.count(s) > 1})
        count = str(len(group)) + (f" (seed {', '.join(repeated)} repeated: other runs of one seed)" if repeated else "")
        rows.append([_e(label), _e(count), _e(", ".join(f"{s:,}" for s in steps)), across, _e(per_seed),
                     _num(float(np.mean([f.get("latency_ms_mean", math.nan) for f in finals]))),
                     f"{done} of {len(group)}"])
        sources += [(str(run.folder), _run_provenance(run)) for run in group]
    table = _table(["agent", "seeds", "agent steps at the last evaluation", "final raw score (mean \u00b1 std over "
                    "seeds; IQM [95% CI])", "per seed (mean \u00b1 std over evaluation games)", "ms per decision (mean)",
                    "runs finished"], rows,
                   caption=f"{_e(game_name(game))}: each run's evaluation at the last agent step every seed of the "
                           "agent was evaluated at (a seed still training holds the others at its step, so the "
                           "seeds are compared at one budget)", classes={4: "t"})
    return table + _provenance(sources)


def _common_finals(group: list[AgentRun]) -> list[dict[str, Any]]:
    """Each run's evaluation at the latest agent step every run of ``group`` was evaluated at; each run's
    last where their schedules never meet (the steps column then shows them all)."""
    shared = shared_steps(group)
    if not shared:
        return [run.evals[-1] for run in group]
    return [[e for e in run.evals if int(e["agent_steps"]) == shared[-1]][-1] for run in group]


def _run_provenance(run: AgentRun) -> dict[str, Any]:
    """The command and git revision of each start of the run (its provenance.jsonl); for a run from
    before that file, the command rebuilt from its config.json."""
    c = run.config
    config = {k: v for k, v in c.items() if k not in ("env_settings", "qnet")}
    if run.source is not None:
        return {"command": f"not recorded: scripts/figure5.py kept this run's evaluations in {run.source}, not its "
                           "command", "git revision": None, "config": config}
    if run.starts:
        def since(start):
            return f" (from agent step {int(start['agent_steps']):,}, {start.get('started', '?')})"

        return {"command": "; ".join(f"{s.get('command')}{since(s)}" for s in run.starts),
                "git revision": ", ".join(f"{s.get('git_revision')}{since(s)}" for s in run.starts),
                "gantree version": run.starts[-1].get("gantree_version"), "config": config}
    options = [f"--out {run.folder}"] + [f"--{k.replace('_', '-')} {c[k]}" for k in
                                         ("game", "seed", "agent_steps", "planner", "depth", "dynamics") if k in c]
    return {"command": "gantree train-agent " + " ".join(options) + " (rebuilt from config.json)",
            "git revision": None, "gantree version": c.get("gantree_version"), "config": config}


def _section_plan(found: Found) -> str:
    head = '<h2 id="plan">5. One planning decision</h2>'
    if not found.plans:
        return head + _missing("a planning decision (plan.json + plan.png)", COMMANDS["plan"])
    parts = [head]
    for plan in found.plans:
        d = plan.data
        meanings = d.get("action_meanings") or []
        values = d.get("leaf_values") or []
        chosen = d.get("chosen_index")
        parts.append(_image(plan.png, "planning decision", "<b>One decision of the tree search.</b> For each first "
                            "action, the predicted next frame and the best leaf value V = max<sub>a</sub> Q reachable "
                            "through it; the chosen action is marked."))
        rows = [[_e(meaning), _num(value, 3), "chosen" if k == chosen else ""]
                for k, (meaning, value) in enumerate(zip(meanings, values))]
        parts.append(_table(["first action", "best leaf value", ""], rows, caption="The decision in numbers"))
        info = d.get("info") if isinstance(d.get("info"), dict) else {}
        parts.append(_provenance([(str(plan.png.with_suffix(".json")), {
            "command": info.get("command"), "git revision": info.get("git_revision"), "config": info})]))
    return "\n".join(parts)


def _section_benchmark(found: Found) -> str:
    head = ('<h2 id="benchmark">6. The planning benchmark</h2><p>How a planner over a model decides, offline, judged '
            "by the tree over the emulator at the same depth on stored states of the agent's play "
            "(<code>gantree eval-planner</code>): per model, depth and decision rule on the held-out games, the "
            "share of states where it takes the oracle tree's action, its regret against that action (and "
            "its ratio to the DQN alone's: below 1, the rule decides better than the DQN), the oracle's "
            "action picked where the oracle and the DQN disagree (opportunity) and kept where they agree (risk), "
            "how often it overrides the DQN and how often the oracle rates an override better.</p>")
    if not found.benchmarks:
        return head + _missing("planner benchmarks (benchmark.json)", COMMANDS["benchmark"])
    parts = [head]
    for game in sorted({b.game for b in found.benchmarks}, key=game_key):
        parts.append(f"<h3>{_e(game_name(game))}</h3>")
        for benchmark in (b for b in found.benchmarks if b.game == game):
            try:
                rows, intro = benchmark_cells(benchmark.data), benchmark_intro(benchmark.data)
            except (KeyError, TypeError, ValueError) as error:  # a row without a figure this version writes
                parts.append(f"<p><code>{_e(benchmark.path)}</code>: not readable as a benchmark "
                             f"({_e(type(error).__name__)}: {_e(error)})</p>")
                continue
            table = _table(list(BENCHMARK_COLUMNS), [[_e(cell) for cell in row] for row in rows], caption=_e(intro),
                           classes={0: "t", 2: "t"})
            parts.append(f"<details><summary><code>{_e(benchmark.path)}</code>: {len(rows)} rows</summary>{table}"
                         "</details>")
            parts.append(_provenance([(str(benchmark.path), {
                "command": benchmark.data.get("command"), "git revision": benchmark.data.get("git_revision"),
                "config": {k: benchmark.data.get(k) for k in ("states", "every", "agent")}})]))
    return "\n".join(parts)


def _section_skipped(found: Found) -> str:
    if not found.skipped:
        return ""
    items = "".join(f"<li><code>{_e(path)}</code>: {_e(why)}</li>" for path, why in found.skipped)
    return f'<h2 id="skipped">Files not used</h2><ul>{items}</ul>'


STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222;
       line-height: 1.45; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 2px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
caption { text-align: left; font-style: italic; padding-bottom: 0.3em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; vertical-align: top; }
th { background: #f0f0f0; } td:first-child, th:first-child, .t { text-align: left; }
.paper { background: #fff3d6; }
.missing { color: #8a5a00; background: #fff8e6; border-left: 4px solid #e0a800; padding: 0.4em 0.8em; }
.source { color: #777; font-size: 0.85em; font-weight: normal; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #444; }
details { margin: 0.4em 0 1.2em; font-size: 0.85em; } summary { cursor: pointer; color: #225; }
pre { background: #f7f7f7; padding: 0.5em; overflow-x: auto; max-height: 24em; }
dt { font-weight: bold; } dd { margin-left: 1em; }
footer { margin-top: 3em; color: #777; font-size: 0.85em; border-top: 1px solid #ddd; }
"""


def render(found: Found, title: str | None, inputs: list[Path]) -> str:
    """The whole page."""
    games = sorted({p.game for p in found.predictions} | {str(e.data.get("game")) for e in found.evaluations}
                   | {r.game for r in found.runs} | {b.game for b in found.benchmarks}, key=game_key)
    title = title or "gantree report" + (f": {', '.join(game_name(g) for g in games)}" if games else "")
    sections = [("table1", "1. Prediction quality: Table 1 regenerated", _section_table1(found)),
                ("figures", "2. Prediction figures", _section_figures(found)),
                ("scores", "3. Agent scores", _section_scores(found)),
                ("curves", "4. Learning curves (Figure 5)", _section_curves(found)),
                ("plan", "5. One planning decision", _section_plan(found)),
                ("benchmark", "6. The planning benchmark", _section_benchmark(found))]
    skipped = _section_skipped(found)
    toc = "".join(f'<li><a href="#{anchor}">{_e(name)}</a></li>' for anchor, name, _ in sections)
    if skipped:
        toc += '<li><a href="#skipped">Files not used</a></li>'
    generated = datetime.now(UTC).isoformat(timespec="seconds")
    intro = (
        "<p><b>gantree</b> reproduces Xiao &amp; Kesineni 2017, <i>Generative Adversarial Networks for Model Based "
        "Reinforcement Learning with Tree Search</i>, in PyTorch: an action-conditional multi-scale GAN learns an "
        "Atari game's dynamics from frames, and a breadth-first tree search of depth <i>d</i> over that learned "
        "model, its leaves scored by a DQN's max<sub>a</sub> Q, picks the agent's actions. This page gathers the "
        "prediction metrics (the paper's Table 1), the prediction figures (Figures 3 and 4, an open-loop "
        "rollout), agent scores, learning curves (Figure 5) and the offline planning benchmark.</p>"
        "<p>The <b>oracle</b> is the real emulator (exact ALE clone and restore), planned over by the same tree "
        "search: an upper bound on what any dynamics model can give the planner, <b>not a learned model</b>. "
        "(The paper's public code expanded its tree with a copy of the emulator; here the learned model and the "
        "oracle are never mixed up.)</p>")
    body = "\n".join(text for _, _, text in sections)
    sources = ", ".join(f"<code>{_e(p)}</code>" for p in inputs)
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}</title>
<meta name="{REPORT_META}" content="{_e(json.dumps({"title": title, "sources": [str(p) for p in inputs], "files": found.read}))}">
<style>{STYLE}</style>
</head>
<body>
<h1>{_e(title)}</h1>
<p class="source">generated at {_e(generated)} by gantree {_e(__version__)} from {sources}</p>
{intro}
<nav><h2 id="contents">Contents</h2><ol>{toc}</ol></nav>
{body}
{skipped}
<footer><p>Generated at {_e(generated)} by gantree {_e(__version__)}. Self-contained: every image is embedded, the
page loads nothing else.</p></footer>
</body>
</html>
"""


REPORT_META = "gantree-report"
"""The name of the ``<meta>`` tag in which a report records its title, sources and how many files it read
(:func:`report_settings`)."""


def report_settings(path: Path) -> dict[str, Any] | None:
    """The title and sources a gantree report page at ``path`` was built with (``{}`` for a gantree page from
    before they were recorded); ``None`` where ``path`` is not a gantree report (absent, unreadable, other)."""
    try:
        page = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    found = re.search(rf'<meta name="{REPORT_META}" content="([^"]*)">', page.split("<style>", 1)[0])
    if found is None:
        return {} if re.search(r'<p class="source">generated at [^<]* by gantree ', page) else None
    try:
        settings = json.loads(html.unescape(found.group(1)))
    except ValueError:
        return None
    return settings if isinstance(settings, dict) else None


def run_report(cfg: _ReportOptions) -> int:
    """``gantree report``: refuse an existing ``cfg.out`` unless ``cfg.overwrite``, then build the page."""
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise UsageError(f"{out} already exists; pass --overwrite or choose another --out")
    path = build_report(list(cfg.inputs), out, cfg.title)
    print(f"wrote {path}")
    return 0


class ReportConfig(_ReportOptions):
    __doc__ = _ReportOptions.__doc__

    def run(self) -> int:
        return run_report(self)

