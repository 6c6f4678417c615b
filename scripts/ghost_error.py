"""Where does a model's Ms. Pac-Man error lie: on the ghosts, on Ms. Pac-Man, or on the rest? The paper's claim, measured.

Xiao & Kesineni (section 5) blame Ms. Pac-Man's poor predictions on "the large amount of uncertainty on
the actions of the ghosts": the agent's action moves Ms. Pac-Man, nothing in the input says where a ghost
turns. If that holds, a model's error per pixel is much larger on ghost pixels than elsewhere and grows
with the horizon there faster than on Ms. Pac-Man.

The script plays held-out games of random play with two emulators in lockstep (same seed, same actions,
the paper protocol is deterministic): one gives the 84x84 gray frames the models see, the other the
full-size colour screens the gray frames are pooled from, where each object has its own colour. A pixel
of an 84x84 frame is a *ghost* pixel when any ghost colour covers part of it on either pooled screen of
the true frame or of the last frame the model saw (where a model that does not move a ghost draws it);
likewise *Ms. Pac-Man*; the *rest* is the maze, pellets and background (the score rows are left out).
On random windows it rolls each model open-loop under the true actions and prints, per horizon and
pixel class: the class's share of pixels, the mean squared error per pixel (uint8 units), its PSNR, and
the class's share of the frame's squared error (the score rows hold the remainder). Copy-last is the
reference.

With ``--action-effect`` it also prints where the action changes each model's 1-step prediction: each
class's share of the summed |prediction under a - prediction under NOOP| over the actions a.

    python scripts/ghost_error.py MODEL.pt [MODEL.pt ...] [--names gan] [--games 4] [--seed 900]
        [--windows 500] [--horizon 10] [--action-effect] [--out results/ms_pacman/ghosts]
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from gantree.envs import AtariEnv, env_settings
from gantree.files import atomic_write_json, atomic_write_text, make_folder
from gantree.models.dynamics import copy_dynamics, open_loop_rollout
from gantree.models.learned import load_dynamics
from gantree.provenance import git_revision

GHOST_COLOURS = [(200, 72, 72), (198, 89, 179), (84, 184, 153), (180, 122, 48), (66, 114, 194)]
"""Blinky, Pinky, Inky, Sue (read off the emulator's screens), and the frightened ghosts' blue."""
MS_PACMAN_COLOUR = (210, 164, 74)
MAZE_ROWS = 172
"""Screen rows above the score and lives."""
HORIZONS = (1, 3, 5, 10)
CLASSES = ("ghosts", "ms_pacman", "rest")


def class_masks(screens: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """bool [3, H, W]: the ghost, Ms. Pac-Man and other pixels of the frame pooled from ``screens``
    (uint8 [2, 210, 160, 3]) at ``size``; a small pixel belongs to a class when it covers any of its colour."""
    def covered(colours) -> np.ndarray:
        full = np.zeros(screens.shape[1:3], np.float32)
        for colour in colours:
            full = np.maximum(full, (screens == np.array(colour, np.uint8)).all(axis=-1).any(axis=0))
        full[MAZE_ROWS:] = 0
        return cv2.resize(full, (size[1], size[0]), interpolation=cv2.INTER_AREA) > 0

    ghosts, player = covered(GHOST_COLOURS), covered([MS_PACMAN_COLOUR])
    player &= ~ghosts
    maze = np.zeros(size, bool)
    maze[: int(np.ceil(MAZE_ROWS * size[0] / screens.shape[1]))] = True
    return np.stack([ghosts, player, maze & ~ghosts & ~player])


def play(games: int, seed: int, max_steps: int) -> list[dict[str, np.ndarray]]:
    """Random play: per game its gray frames uint8 [T+1, 84, 84], actions [T] and class masks [T+1, 3, 84, 84]."""
    gray_settings = replace(env_settings("ms_pacman"), max_episode_steps=max_steps)
    gray, colour = AtariEnv(gray_settings), AtariEnv(replace(gray_settings, grayscale=False))
    rng = np.random.default_rng(seed)
    played = []
    for game in range(games):
        frame, _ = gray.reset(seed=seed + game)
        colour.reset(seed=seed + game)
        frames, actions, masks = [frame], [], [class_masks(colour.raw_screens(), frame.shape)]
        while True:
            action = int(rng.integers(gray.action_space.n))
            frame, _, terminated, truncated, _ = gray.step(action)
            colour.step(action)
            frames.append(frame)
            actions.append(action)
            masks.append(class_masks(colour.raw_screens(), frame.shape))
            if terminated or truncated:
                break
        played.append({"frames": np.stack(frames), "actions": np.array(actions), "masks": np.stack(masks)})
    return played


def windows(played: list[dict[str, np.ndarray]], count: int, horizon: int, seed: int, history: int = 4,
            action_history: int = 2) -> dict[str, torch.Tensor]:
    """``count`` random windows: frames [B, history], actions [B, action_history + horizon - 1] (the past
    ones, then the future true ones), truth [B, horizon] and the masks [B, horizon + 1, 3, H, W] of the last
    seen frame and of the truth."""
    first = max(history, action_history) - 1
    starts = [(g, t) for g, game in enumerate(played) for t in range(first, len(game["actions"]) - horizon + 1)]
    rng = np.random.default_rng(seed)
    picked = [starts[i] for i in np.sort(rng.choice(len(starts), min(count, len(starts)), replace=False))]

    def gather(key, lo, hi):
        return torch.from_numpy(np.stack([played[g][key][t + lo : t + hi] for g, t in picked]))

    return {"frames": gather("frames", 1 - history, 1), "actions": gather("actions", 1 - action_history, horizon),
            "truth": gather("frames", 1, horizon + 1), "masks": gather("masks", 0, horizon + 1)}


def step_masks(masks: torch.Tensor, horizon: int) -> torch.Tensor:
    """bool [B, 3, H, W]: the classes at ``horizon`` steps ahead of windows' masks [B, horizon + 1, 3, H, W]:
    an object's pixels are where it is in the true frame or in the last frame the model saw (where a model
    that leaves it in place draws it); ghosts win over Ms. Pac-Man, the rest is what neither covers."""
    ghosts = masks[:, horizon, 0] | masks[:, 0, 0]
    player = (masks[:, horizon, 1] | masks[:, 0, 1]) & ~ghosts
    maze = masks[:, horizon].any(dim=1)
    return torch.stack([ghosts, player, maze & ~ghosts & ~player], dim=1)


def class_errors(predicted: torch.Tensor, truth: torch.Tensor, masks: torch.Tensor) -> dict[str, dict[str, float]]:
    """Per class: pixel share, squared error per pixel, its PSNR (dB) and share of the squared error, over
    predicted/truth uint8 [B, H, W] and masks bool [B, 3, H, W]."""
    squared = (predicted.double() - truth.double()) ** 2
    total = float(squared.sum())
    figures = {}
    for index, name in enumerate(CLASSES):
        mask = masks[:, index]
        pixels = int(mask.sum())
        mse = float(squared[mask].mean()) if pixels else float("nan")
        figures[name] = {"pixel_share": pixels / mask.numel(),
                         "mse": mse, "psnr": float(10 * np.log10(255.0**2 / max(mse, 1e-10))),
                         "error_share": float(squared[mask].sum()) / total if total else 0.0}
    return figures


def predict_under(model, frames: torch.Tensor, past: torch.Tensor, action: int) -> torch.Tensor:
    """float64 [B, H, W]: the 1-step prediction from histories ``frames`` when a_t is ``action`` after the
    played past actions ``past`` [B, j] (their last, the played a_t, replaced)."""
    chosen = torch.cat([past[:, :-1], torch.full((len(past), 1), action)], dim=1)
    return model.step(frames[:, -model.history :], chosen).next_frame.double()


def action_effect(model, data: dict[str, torch.Tensor], batch: int) -> dict[str, float]:
    """Per class: its share of sum_a |prediction under a - prediction under NOOP| at 1 step (a over all
    actions), i.e. where the action changes the model's next frame; classes as at horizon 1."""
    moved = torch.zeros(len(data["frames"]), *data["frames"].shape[2:], dtype=torch.float64)
    last = data["actions"].shape[1] - data["truth"].shape[1]  # the column of a_t: the future ones follow it
    past_columns = slice(last + 1 - model.action_history, last + 1)
    for start in range(0, len(moved), batch):
        frames = data["frames"][start : start + batch]
        past = data["actions"][start : start + batch, past_columns]  # a_{t-j+1..t}, as played
        noop = predict_under(model, frames, past, 0)
        moved[start : start + batch] = sum((predict_under(model, frames, past, a) - noop).abs()
                                           for a in range(1, model.num_actions))
    classes = step_masks(data["masks"], 1)
    total = float(moved.sum()) or 1.0  # a model blind to the action changes nothing: every share 0
    return {name: float(moved[classes[:, index]].sum()) / total for index, name in enumerate(CLASSES)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("models", nargs="+", help="dynamics checkpoints of Ms. Pac-Man models")
    parser.add_argument("--names", nargs="*", help="their names in the table (default: file stems)")
    parser.add_argument("--games", type=int, default=4, help="held-out games of random play")
    parser.add_argument("--seed", type=int, default=900, help="game k is reset with seed + k (training data: 0)")
    parser.add_argument("--max-steps", type=int, default=2000, help="agent steps per game at most")
    parser.add_argument("--windows", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--action-effect", action="store_true",
                        help="also: where the action changes each model's 1-step prediction, by class")
    parser.add_argument("--out", type=Path, help="write ghost-error.json and ghost-error.md here")
    args = parser.parse_args(argv)
    names = args.names or [Path(path).stem for path in args.models]
    if len(names) != len(args.models):
        parser.error(f"{len(args.models)} models but {len(names)} --names")
    models = {name: load_dynamics(path) for name, path in zip(names, args.models, strict=True)}
    models["copy_last"] = copy_dynamics()
    played = play(args.games, args.seed, args.max_steps)
    learned = [model for name, model in models.items() if name != "copy_last"]
    data = windows(played, args.windows, args.horizon, args.seed, history=max(m.history for m in learned),
                   action_history=max(max(m.action_history for m in learned), 1))
    horizons = [h for h in HORIZONS if h <= args.horizon]
    result: dict = {"models": dict(zip(names, map(str, args.models), strict=True)), "windows": len(data["frames"]),
                    "games": args.games, "seed": args.seed, "game_steps": [len(g["actions"]) for g in played],
                    "git_revision": git_revision(), "errors": {}}
    for name, model in models.items():
        predicted = open_loop_rollout(model, data["frames"], data["actions"], args.horizon, batch_size=args.batch)
        result["errors"][name] = {h: class_errors(predicted[:, h - 1], data["truth"][:, h - 1],
                                                  step_masks(data["masks"], h)) for h in horizons}
        if args.action_effect and model.action_history:
            result.setdefault("action_effect", {})[name] = action_effect(model, data, args.batch)
    table = markdown(result)
    print(table, end="")
    if args.out is not None:
        make_folder(args.out)
        atomic_write_json(args.out / "ghost-error.json", result)
        atomic_write_text(args.out / "ghost-error.md", table)
    return 0


def markdown(result: dict) -> str:
    lines = [f"{result['windows']} windows of {result['games']} held-out random games (seeds {result['seed']}-"
             f"{result['seed'] + result['games'] - 1}; {sum(result['game_steps'])} agent steps), git "
             f"{result['git_revision']}", "",
             "| model | horizon | class | pixels | MSE per pixel | PSNR dB | share of squared error |",
             "|---|---|---|---|---|---|---|"]
    for name, by_horizon in result["errors"].items():
        for horizon, figures in by_horizon.items():
            for cls in CLASSES:
                f = figures[cls]
                lines.append(f"| {name} | {horizon} | {cls} | {100 * f['pixel_share']:.1f}% | {f['mse']:.1f} | "
                             f"{f['psnr']:.2f} | {100 * f['error_share']:.1f}% |")
    if result.get("action_effect"):
        lines += ["", "Where the action changes the 1-step prediction: each class's share of sum over actions of "
                  "|prediction(a) - prediction(NOOP)| (classes of the last input and the true next frame).", "",
                  "| model | " + " | ".join(CLASSES) + " |", "|---|" + "---|" * len(CLASSES)]
        for name, shares in result["action_effect"].items():
            lines.append(f"| {name} | " + " | ".join(f"{100 * shares[c]:.1f}%" for c in CLASSES) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
