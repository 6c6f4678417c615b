"""Where is a model's 1-step error on BeamRider: in the steps where the screen flashes, or elsewhere?

BeamRider's screen brightens as a whole for a few frames (results/movement-sampler.md: in 10% of random
play's clips half the frame or more changes). On random test windows of a dataset this splits the steps by
how much of the true next frame differs from the last frame the model saw: *screen change* where half the
pixels or more differ (``--threshold``), *the rest* otherwise. Per model (and copy-last, the reference) and
group it prints the group's share of windows, the PSNR of the group's pooled squared error (uint8, peak 255),
the mean per-window PSNR as eval-model averages it (exact frames counted as 100 dB) and the group's share of
all the squared error; a last row gives the pixels of the rest's windows by screen band (``--bands``: the
score rows at the top, the play field, the ship's rows, the lives' rows at the bottom). Last, the share of the train split's steps
whose next frame is a screen change, per action (whether the action brings it on).

    python scripts/flash_error.py MODEL.pt [MODEL.pt ...] --data DATA [--names gan] [--split test]
        [--windows 500] [--seed 0] [--threshold 0.5] [--out results/beam_rider/flash-error]
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from gantree.data import open_dataset
from gantree.data.windows import Windows
from gantree.files import atomic_write_json, atomic_write_text, make_folder
from gantree.models.dynamics import copy_dynamics, open_loop_rollout
from gantree.models.learned import load_dynamics
from gantree.provenance import git_revision

BANDS = {"score rows": (0, 17), "play field": (17, 66), "ship rows": (66, 72), "lives rows": (72, 84)}
"""Row spans of an 84x84 BeamRider frame (read off the test frames' bright pixels per row): the score, sector and
enemies-left lines; the beams; the ship (rows 66-71); the lives and the black border below."""
EXACT_DB = 100.0
GROUPS = ("screen change", "the rest")


def changed_share(last: np.ndarray, following: np.ndarray) -> np.ndarray:
    """Per window: the share of pixels where ``following`` [B, H, W] differs from ``last`` [B, H, W]."""
    return (last != following).reshape(len(last), -1).mean(axis=1)


def psnr(mse) -> np.ndarray:
    """PSNR (dB, uint8 peak 255) of mean squared errors; an exact prediction is :data:`EXACT_DB`."""
    mse = np.asarray(mse, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return np.where(mse > 0, 10 * np.log10(255.0**2 / np.maximum(mse, 1e-300)), EXACT_DB)


def group_errors(predicted: np.ndarray, truth: np.ndarray, groups: np.ndarray) -> dict[str, dict[str, float]]:
    """Per group (``groups``: bool [B], True for a screen change): window share, pooled PSNR, mean per-window
    PSNR and share of the squared error; then, for the rest's windows, each screen band's pooled PSNR and share."""
    squared = (predicted.astype(np.float64) - truth.astype(np.float64)) ** 2
    total = squared.sum()
    figures: dict[str, dict[str, float]] = {}
    for name, members in zip(GROUPS, (groups, ~groups), strict=True):
        if not members.any():
            figures[name] = {"window_share": 0.0, "error_share": 0.0}
            continue
        part = squared[members]
        figures[name] = {"window_share": float(members.mean()), "psnr_pooled": float(psnr(part.mean())),
                         "psnr_mean": float(psnr(part.reshape(len(part), -1).mean(axis=1)).mean()),
                         "error_share": float(part.sum() / total) if total else 0.0}
    rest = squared[~groups]
    for band, (top, bottom) in BANDS.items():
        part = rest[:, top:bottom]
        figures[band] = {"psnr_pooled": float(psnr(part.mean())) if part.size else float("nan"),
                         "error_share": float(part.sum() / total) if total else 0.0}
    return figures


def screen_changes_by_action(windows: Windows, threshold: float, actions_count: int) -> list[float]:
    """Over every window of ``windows``: the share of steps whose next frame is a screen change, per action a_t
    (does the action at that step bring the flash on?), for each of the game's ``actions_count`` actions."""
    t = windows.positions
    changes = np.concatenate([changed_share(windows.frames[chunk], windows.frames[chunk + 1]) >= threshold
                              for chunk in np.array_split(t, max(1, len(t) // 4096))])  # bounded memory
    actions = windows.actions[t]
    return [float(changes[actions == a].mean()) if (actions == a).any() else float("nan")
            for a in range(actions_count)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("models", nargs="+", help="dynamics checkpoints")
    parser.add_argument("--data", required=True, help="a dataset folder (gantree collect)")
    parser.add_argument("--names", nargs="*", help="their names in the table (default: file stems)")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--windows", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threshold", type=float, default=0.5, help="a screen change: this share of pixels or more")
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--out", type=Path, help="write flash-error.json and flash-error.md here")
    args = parser.parse_args(argv)
    names = args.names or [Path(path).stem for path in args.models]
    if len(names) != len(args.models) or len(set(names)) != len(names) or "copy_last" in names:
        parser.error(f"{len(args.models)} models need as many distinct --names, none of them copy_last (the reference)")
    models = {name: load_dynamics(path) for name, path in zip(names, args.models, strict=True)}
    models["copy_last"] = copy_dynamics()
    learned = [model for name, model in models.items() if name != "copy_last"]
    windows = Windows(open_dataset(args.data), args.split, history=max(m.history for m in learned),
                      action_history=max(max(m.action_history for m in learned), 1))
    rng = np.random.default_rng(args.seed)
    picked = np.sort(rng.choice(windows.positions, min(args.windows, len(windows)), replace=False))
    data = windows.gather(picked)
    truth = data["next_frame"].numpy()
    if truth.ndim != 3:
        parser.error(f"{args.data}: gray frames [H, W] expected, got frames of shape {truth.shape[1:]}")
    share = changed_share(data["frames"][:, -1].numpy(), truth)
    groups = share >= args.threshold
    result: dict = {"models": dict(zip(names, map(str, args.models), strict=True)), "data": str(args.data),
                    "split": args.split, "windows": len(picked), "seed": args.seed, "threshold": args.threshold,
                    "command": shlex.join(["python", "scripts/flash_error.py", *(sys.argv[1:] if argv is None else argv)]),
                    "git_revision": git_revision(), "errors": {}}
    for name, model in models.items():
        predicted = open_loop_rollout(model, data["frames"], data["actions"], 1, batch_size=args.batch)[:, 0].numpy()
        result["errors"][name] = group_errors(predicted, truth, groups)
    dataset = open_dataset(args.data)
    train = Windows(dataset, "train", history=1, action_history=1)
    result["screen_change_by_action"] = screen_changes_by_action(train, args.threshold, dataset.num_actions)
    table = markdown(result)
    print(table, end="")
    if args.out is not None:
        make_folder(args.out)
        atomic_write_json(args.out / "flash-error.json", result)
        atomic_write_text(args.out / "flash-error.md", table)
    return 0


def markdown(result: dict) -> str:
    lines = [f"{result['windows']} windows of the {result['split']} split ({result['data']}), 1 step; a screen change: "
             f"{result['threshold']:.0%} of the pixels or more differ from the last input frame. PSNR in dB (uint8): "
             "of the group's pooled squared error, and the mean per-window PSNR (exact frames 100 dB).", "",
             "| model | group | windows | PSNR (pooled) | PSNR (mean per window) | share of the squared error |",
             "|---|---|---|---|---|---|"]
    for name, figures in result["errors"].items():
        for group in GROUPS:
            f = figures[group]
            if not f["window_share"]:
                lines.append(f"| {name} | {group} | 0% | - | - | 0% |")
                continue
            lines.append(f"| {name} | {group} | {f['window_share']:.1%} | {f['psnr_pooled']:.2f} | {f['psnr_mean']:.2f} | "
                         f"{f['error_share']:.1%} |")
        for band in BANDS:
            f = figures[band]
            lines.append(f"| {name} | the rest: {band} | | {f['psnr_pooled']:.2f} | | {f['error_share']:.1%} |")
    by_action = ", ".join(f"{a}: {share:.1%}" for a, share in enumerate(result["screen_change_by_action"]))
    lines += ["", f"Screen-change steps per action a_t over the train split's windows: {by_action}. The test windows' "
              "share of screen changes is a sample of those in this table."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
