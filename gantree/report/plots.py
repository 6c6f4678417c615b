"""The report's matplotlib figures, torch-free: Figure 5 (:func:`curve_figure`) and one planning decision
drawn (:func:`draw_plan`, the plan.png + plan.json pair ``gantree report`` embeds)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ..files import atomic_write, atomic_write_text
from ..results import iqm_interval
from .scan import ORACLE, AgentRun, game_name, label_key

PLOT_DPI = 100


def finish_axes(figure: Figure, ax, xlabel: str, ylabel: str, title: str) -> None:
    """Labels, title, grid and legend of a one-axes report plot."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    figure.tight_layout()


def shared_steps(group: list[AgentRun]) -> list[int]:
    """The agent steps at which every run of ``group`` was evaluated (all of one run's for a single run),
    so that each point of a curve and the final scores compare the same seeds."""
    steps = set.intersection(*({int(e["agent_steps"]) for e in run.evals} for run in group))
    return sorted(steps)


def agent_groups(runs: list[AgentRun]) -> dict[str, list[AgentRun]]:
    groups: dict[str, list[AgentRun]] = {}
    for run in runs:
        groups.setdefault(run.label, []).append(run)
    return dict(sorted(groups.items(), key=lambda item: label_key(item[0])))


def curve_figure(game: str, runs: list[AgentRun]) -> Figure:
    """Figure 5 of one game: raw evaluation score against agent steps, one line per agent (IQM over its
    seeds at each evaluation step all of them reached: :func:`shared_steps`) with a 95% bootstrap band when
    there are several seeds."""
    figure = Figure(figsize=(7.2, 4.0), dpi=PLOT_DPI)
    ax = figure.add_subplot()
    for label, group in agent_groups(runs).items():
        shared = set(shared_steps(group))
        by_step: dict[int, list[float]] = {}
        for run in group:
            for record in run.evals:
                if int(record["agent_steps"]) in shared:
                    by_step.setdefault(int(record["agent_steps"]), []).append(float(record["score_mean"]))
        if not by_step:  # seeds evaluated on schedules that never meet: nothing to average
            continue
        steps = np.array(sorted(by_step))
        estimates = [iqm_interval(by_step[s]) for s in steps]
        style = "--" if ORACLE in label else "-"
        training = sum(not run.finished for run in group)
        unfinished = f", {training} unfinished" if training else ""  # its points: the evaluations so far
        line, = ax.plot(steps, [e["iqm"] for e in estimates], style, marker="o", markersize=3,
                        label=f"{label} ({len(group)} seed(s){unfinished})")
        if len(group) > 1:
            ax.fill_between(steps, [e["low"] for e in estimates], [e["high"] for e in estimates],
                            color=line.get_color(), alpha=0.2, linewidth=0)
    finish_axes(figure, ax, "agent steps", "raw evaluation score",
                 f"{game_name(game)}: IQM over seeds, band 95% stratified-bootstrap CI")
    return figure


def draw_plan(frames_per_action, leaf_values, chosen: int, action_meanings: list[str], out_png,
              info: dict[str, Any] | None = None) -> Path:
    """Draw one tree-search decision: per first action its predicted next frame and best leaf value.

    ``frames_per_action``: A uint8 frames, gray ``[H, W]`` or colour ``[C, H, W]`` (numpy arrays or CPU tensors),
    the model's prediction of ``x_{t+1}`` for each first action; ``leaf_values``: A floats, the best leaf value
    reachable through each first action (a :class:`~gantree.planning.tree.Plan`'s ``root_values``); ``chosen``:
    the action taken. Writes ``out_png`` and a JSON beside it (same name, ``.json``: ``plan.png`` and
    ``plan.json`` are the pair ``gantree report`` embeds); ``info`` (e.g. command, git_revision, game, model,
    depth) goes into that JSON as the decision's provenance. Returns the PNG's path.
    """
    frames = [np.asarray(f) for f in frames_per_action]
    values = [float(v) for v in np.asarray(leaf_values, dtype=np.float64).ravel()]
    count = len(action_meanings)
    if not count or len(frames) != count or len(values) != count:
        raise ValueError(f"need one frame and one value per action: {count} action meanings, {len(frames)} frames, "
                         f"{len(values)} values")
    if not 0 <= chosen < count:
        raise ValueError(f"chosen {chosen} is not an action (0..{count - 1})")
    if any(f.dtype != np.uint8 or f.ndim not in (2, 3) for f in frames):
        raise ValueError("frames must be uint8 [H, W] or [C, H, W]")
    figure = Figure(figsize=(max(count, 3) * 1.8, 4.4), dpi=PLOT_DPI)
    grid = figure.add_gridspec(2, count, height_ratios=(2.2, 1))
    for k, frame in enumerate(frames):
        ax = figure.add_subplot(grid[0, k])
        image = frame if frame.ndim == 2 else (frame[0] if frame.shape[0] == 1 else np.moveaxis(frame, 0, -1))
        ax.imshow(image, cmap="gray" if image.ndim == 2 else None, vmin=0, vmax=255, interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{action_meanings[k]}{' (chosen)' if k == chosen else ''}\nV = {values[k]:.3f}", fontsize=8,
                     color="tab:red" if k == chosen else "black")
        if k == chosen:  # a thick red frame marks the choice even in a grayscale print
            for spine in ax.spines.values():
                spine.set_color("tab:red")
                spine.set_linewidth(3)
    bars = figure.add_subplot(grid[1, :])
    bars.bar(range(count), values, color=["tab:red" if k == chosen else "tab:gray" for k in range(count)])
    bars.set_xticks(range(count), action_meanings, fontsize=8)
    bars.set_ylabel("best leaf value", fontsize=8)
    figure.suptitle("One tree-search decision: predicted next frame and best leaf value per first action", fontsize=9)
    path = atomic_write(out_png, lambda handle: figure.savefig(handle, format="png", dpi=PLOT_DPI))
    atomic_write_text(path.with_suffix(".json"), json.dumps({
        "chosen": action_meanings[chosen], "chosen_index": chosen, "action_meanings": list(action_meanings),
        "leaf_values": values, "info": info or {}}, indent=2) + "\n")
    return path
