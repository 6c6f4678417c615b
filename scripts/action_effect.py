"""How much of the action's effect on the next frame does a model draw? Measured on counterfactual data.

The action-shuffle gain of ``eval-model`` (PSNR under the true actions minus PSNR under another window's) mixes
two things: how often the action changes the next frame at all, which is the game's, and how much of that
change the model draws, which is the model's. A dataset from ``collect --counterfactual`` holds, at every
step, the emulator's next frame for every action from the same state, so the two can be told apart. For
random windows (1 step) and every action b other than the one taken, a:

- *same frame*: the share of pairs (window, b) whose true next frame under b equals the one under a to the
  pixel: a shuffle onto b cannot cost any model anything there (in Ms. Pac-Man, Ms. Pac-Man keeps going
  when the joystick points into a wall).
- on the pairs where the frames differ: the *emulator* row, PSNR of the true frame under b against the true
  frame under a (what choosing the wrong action costs a perfect model); per model, PSNR of its prediction
  under a and under b against the true frame under a, their difference (this same-state shuffle gain), PSNR
  of its prediction under b against the true frame under b (how well it predicts an action not taken), and
  the *drawn share*: sum |prediction under b - prediction under a| over sum |true under b - true under a|,
  both over the pixels where the true frames differ (1: the model moves what the action moves, as much; 0:
  it ignores the action);
- on the pairs with the same frame: the model's PSNR under b minus under a (0 for a model that draws no
  effect where there is none; below 0 where it invents one).

PSNR is uint8 (eq. 4 of the paper, 255 peak), per pair, then averaged; pairs whose frames match exactly are
left out of the PSNR means (+inf) and counted.

    python scripts/action_effect.py --data DATASET MODEL.pt [MODEL.pt ...] [--names ...] [--split test]
        [--windows 300] [--seed 0] [--out FOLDER [--overwrite]]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from gantree.data.episodes import open_dataset
from gantree.errors import GantreeError, UsageError
from gantree.files import atomic_write_json, atomic_write_text, make_folder
from gantree.metrics import psnr
from gantree.models.dynamics import check_fits_dataset
from gantree.models.learned import load_dynamics
from gantree.provenance import git_revision


def windows(dataset, split: str, count: int, seed: int, first: int) -> dict[str, np.ndarray]:
    """``count`` random steps t >= ``first`` of ``split``'s counterfactual episodes: the frames up to x_t
    [B, first + 1, H, W], the actions up to a_t [B, first + 1] and every action's next frame [B, A, H, W]."""
    episodes = [dataset.episode(i) for i in dataset.episode_indices(split)]
    starts = [(e, t) for e, episode in enumerate(episodes) for t in range(first, episode.steps)]
    if not starts:
        raise UsageError(f"{dataset.root}: no {split} step with {first + 1} frames of history")
    rng = np.random.default_rng(seed)
    picked = [starts[i] for i in np.sort(rng.choice(len(starts), min(count, len(starts)), replace=False))]
    return {"frames": np.stack([episodes[e].frames[t - first : t + 1] for e, t in picked]),
            "actions": np.stack([episodes[e].actions[t - first : t + 1] for e, t in picked]),
            "next_frames": np.stack([episodes[e].sibling_frames[t] for e, t in picked])}


def predictions(model, data: dict[str, np.ndarray], batch: int) -> np.ndarray:
    """uint8 [B, A, H, W]: the model's next frame under every action a_t, the past actions as played."""
    frames = torch.from_numpy(data["frames"][:, -model.history :])
    past = torch.from_numpy(data["actions"][:, data["actions"].shape[1] - model.action_history :])
    count, actions = data["next_frames"].shape[:2]
    out = np.empty_like(data["next_frames"])
    with torch.no_grad():
        for start in range(0, count, batch):
            rows = slice(start, start + batch)
            for action in range(actions):
                chosen = past[rows].clone()
                chosen[:, -1] = action
                out[rows, action] = model.step(frames[rows], chosen).next_frame.numpy()
    return out


def measure(data: dict[str, np.ndarray], predicted: dict[str, np.ndarray]) -> dict:
    """The figures of the module docstring for every model in ``predicted`` (name -> [B, A, H, W])."""
    truth = data["next_frames"]
    count, actions = truth.shape[:2]
    taken = data["actions"][:, -1]
    rows = np.repeat(np.arange(count), actions - 1)
    others = np.array([[b for b in range(actions) if b != a] for a in taken]).reshape(-1)
    true_taken, true_other = truth[rows, taken[rows]], truth[rows, others]
    differs = (true_taken != true_other).reshape(len(rows), -1).any(axis=1)
    result = {"windows": count, "pairs": len(rows), "same_frame_share": float(1 - differs.mean()),
              "emulator_psnr": float(psnr(true_other[differs], true_taken[differs]).mean()), "models": {}}
    changed = (true_taken != true_other)[differs]
    true_change = np.abs(true_other[differs].astype(np.int32) - true_taken[differs])
    for name, frames in predicted.items():
        under_taken, under_other = frames[rows, taken[rows]], frames[rows, others]
        drawn = np.abs(under_other[differs].astype(np.int32) - under_taken[differs])

        def mean_psnr(pred, true):
            values = psnr(pred, true)
            return float(values[np.isfinite(values)].mean()) if np.isfinite(values).any() else float("nan")

        taken_psnr = mean_psnr(under_taken[differs], true_taken[differs])
        other_psnr = mean_psnr(under_other[differs], true_taken[differs])
        result["models"][name] = {
            "taken_psnr": taken_psnr, "shuffled_psnr": other_psnr, "shuffle_gain": taken_psnr - other_psnr,
            "counterfactual_psnr": mean_psnr(under_other[differs], true_other[differs]),
            "drawn_share": float(drawn[changed].sum() / max(true_change[changed].sum(), 1)),
            "same_frame_gain": (mean_psnr(under_taken[~differs], true_taken[~differs])
                                - mean_psnr(under_other[~differs], true_taken[~differs])) if (~differs).any()
            else float("nan")}
    return result


def markdown(result: dict) -> str:
    lines = [f"{result['windows']} windows, {result['pairs']} (window, other action) pairs of {result['data']} "
             f"({result['split']} split, git {result['git_revision']}); the true next frame is the same under the "
             f"other action in **{result['same_frame_share']:.1%}** of pairs; where it differs, the true frame under "
             f"the other action scores {result['emulator_psnr']:.2f} dB against the taken one's.", "",
             "| model | PSNR, taken action | PSNR, other action (vs taken truth) | same-state shuffle gain | "
             "PSNR, other action (vs its truth) | drawn share of the change | gain where the frame is the same |",
             "|---|---|---|---|---|---|---|"]
    for name, m in result["models"].items():
        lines.append(f"| {name} | {m['taken_psnr']:.2f} | {m['shuffled_psnr']:.2f} | {m['shuffle_gain']:+.2f} | "
                     f"{m['counterfactual_psnr']:.2f} | {m['drawn_share']:.2f} | {m['same_frame_gain']:+.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("models", nargs="+", help="dynamics checkpoints with action input")
    parser.add_argument("--data", type=Path, required=True, help="a dataset from collect --counterfactual")
    parser.add_argument("--names", nargs="*", help="their names in the table (default: file stems)")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--windows", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0, help="picks the windows")
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--out", type=Path, help="write action-effect.json and action-effect.md here")
    parser.add_argument("--overwrite", action="store_true", help="replace the files of an earlier --out")
    args = parser.parse_args(argv)
    names = args.names or [Path(path).stem for path in args.models]
    if len(names) != len(args.models):
        parser.error(f"{len(args.models)} models but {len(names)} --names")
    if args.windows < 1:
        parser.error(f"--windows must be >= 1, got {args.windows}")
    try:
        if args.out is not None and (args.out / "action-effect.json").exists() and not args.overwrite:
            raise UsageError(f"{args.out} already holds action-effect.json; pass --overwrite or choose another --out")
        dataset = open_dataset(args.data)
        if not dataset.counterfactual:
            raise UsageError(f"{args.data} holds no counterfactual frames (collect it with --counterfactual)")
        models = {name: load_dynamics(path) for name, path in zip(names, args.models, strict=True)}
        for name, model in models.items():
            check_fits_dataset(model, dataset, name)
            if not model.action_history:
                raise UsageError(f"model {name} takes no action input: the action has no effect on it to measure")
        first = max(max(m.history, m.action_history) for m in models.values()) - 1
        data = windows(dataset, args.split, args.windows, args.seed, first)
        result = measure(data, {name: predictions(model, data, args.batch) for name, model in models.items()})
        result.update({"data": str(args.data), "split": args.split, "seed": args.seed,
                       "git_revision": git_revision(),
                       "model_files": dict(zip(names, map(str, args.models), strict=True))})
        table = markdown(result)
        print(table, end="")
        if args.out is not None:
            make_folder(args.out)
            atomic_write_json(args.out / "action-effect.json", result)
            atomic_write_text(args.out / "action-effect.md", table)
    except GantreeError as error:  # a usage error exits 2, a dataset or write error 1, as the CLI's do
        parser.exit(2 if isinstance(error, UsageError) else 1, f"action_effect.py: {error}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
