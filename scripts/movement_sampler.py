"""Does the "with movement" sampler focus GAN training on what moves? The paper's BeamRider claim, measured.

Xiao & Kesineni (section 5) say BeamRider fails because "the entire image is moving", so sampling crops
"with movement" (Mathieu et al.) finds no focus. For each dataset, on random windows of its train split
(4 history frames and the next one, as the GAN trains on them), this prints:

- ``moving px``: the share of pixels that change between consecutive frames of a clip;
- ``half-frame clips``: the share of clips in which half the frame or more changes somewhere over the clip (on
  BeamRider: the screen's flashes);
- for full frames at the cpu preset's threshold (10), for 32x32 crops at the paper preset's (100), and for
  32x32 crops at the game's own 90th percentile of crop movement (every game then accepts 10%):
  ``accept``, the share of random clips whose summed squared frame differences pass the threshold (the
  sampler keeps those, and redraws the others with probability 0.95), and ``focus``, the moving-pixel
  share of the clips the sampler returns divided by that of random clips (1.0: it picks no differently
  from chance); and ``p90 crops >= 80% changed``, the share of the last setting's returned crops in which 80% of
  the pixels or more change over the clip (a crop of a screen-wide change, not of an object).

    python scripts/movement_sampler.py DATA [DATA ...] [--windows 4000] [--seed 0] [--crops FOLDER]

``--crops FOLDER`` also draws, per dataset, ``FOLDER/GAME-crops.png``: 32x32 crops as the GAN's training batches
would hold them, one row per sampler (random crops; the paper's threshold; the game's 90th percentile), each the
clip's next frame with the pixels that changed over the clip in red.

The frames are the datasets' (84x84 gray here; the paper cropped 32x32 from 210x160 colour frames).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gantree.data import open_dataset
from gantree.data.windows import Windows

PER_GAME = "32x32, game's p90"
SETTINGS = {"full, 10 (cpu)": (None, 10.0), "32x32, 100 (paper)": (32, 100.0), PER_GAME: (32, None)}
"""Label -> (crop, movement_threshold) of the two presets' samplers (gantree/training/dynamics.py), and 32x32
crops at a threshold that 10% of the game's random crops pass (so the games compare at one acceptance)."""


def moving_share(frames: np.ndarray, next_frame: np.ndarray) -> np.ndarray:
    """Per clip: the share of pixels that differ between consecutive frames (history + next), [B]."""
    clip = np.concatenate([frames, next_frame[:, None]], axis=1).astype(np.int16)
    return (np.diff(clip, axis=1) != 0).reshape(len(clip), -1).mean(axis=1)


def changed_share(frames: np.ndarray, next_frame: np.ndarray) -> np.ndarray:
    """Per clip: the share of pixels that change anywhere over the clip (history + next), [B]."""
    clip = np.concatenate([frames, next_frame[:, None]], axis=1).astype(np.int16)
    return (np.diff(clip, axis=1) != 0).any(axis=1).reshape(len(clip), -1).mean(axis=1)


def measure(windows: Windows, count: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    height, width = windows.frame_shape[-2:]
    t = windows.positions[rng.integers(0, len(windows), count)]
    row: dict[str, float] = {}
    full = windows.gather(t)
    row["moving px"] = float(moving_share(full["frames"].numpy(), full["next_frame"].numpy()).mean())
    row["half-frame clips"] = float((changed_share(full["frames"].numpy(), full["next_frame"].numpy()) >= 0.5).mean())
    for label, (crop, threshold) in SETTINGS.items():
        top = rng.integers(0, height - crop + 1, count) if crop else None
        left = rng.integers(0, width - crop + 1, count) if crop else None
        score = windows.movement(t, top, left, crop=crop)
        threshold = float(np.quantile(score, 0.9)) if threshold is None else threshold
        random_clips = windows.gather(t, top, left, crop)
        sampled = windows.sample(count, np.random.default_rng(seed + 1), crop=crop, movement=True,
                                 movement_threshold=threshold)
        random_share = moving_share(random_clips["frames"].numpy(), random_clips["next_frame"].numpy()).mean()
        sampled_share = moving_share(sampled["frames"].numpy(), sampled["next_frame"].numpy()).mean()
        row[f"{label}: accept"] = float((score > threshold).mean())
        row[f"{label}: focus"] = float(sampled_share / max(random_share, 1e-12))
        if label == PER_GAME:
            whole = changed_share(sampled["frames"].numpy(), sampled["next_frame"].numpy()) >= 0.8
            row["p90 crops >= 80% changed"] = float(whole.mean())
    return row


def draw_crops(windows: Windows, path: str, title: str, count: int = 10, seed: int = 0, scored: int = 4000) -> None:
    """``count`` 32x32 crops of each sampler (random; the paper preset's threshold; the game's 90th percentile,
    from ``scored`` random crops), each the next frame in gray with the pixels that changed over the clip in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    height, width = windows.frame_shape[-2:]
    t = windows.positions[rng.integers(0, len(windows), scored)]
    top, left = rng.integers(0, height - 31, scored), rng.integers(0, width - 31, scored)
    p90 = float(np.quantile(windows.movement(t, top, left, crop=32), 0.9))
    rows = {"random crops": windows.gather(t[:count], top[:count], left[:count], 32)}
    for label, threshold in (("paper: threshold 100", 100.0), (f"game's p90: {p90:.1f}", p90)):
        rows[label] = windows.sample(count, np.random.default_rng(seed + 1), crop=32, movement=True,
                                     movement_threshold=threshold)
    figure, axes = plt.subplots(len(rows), count, figsize=(count * 1.1, len(rows) * 1.3), squeeze=False)
    for r, (label, clips) in enumerate(rows.items()):
        frames, next_frame = clips["frames"].numpy(), clips["next_frame"].numpy()
        clip = np.concatenate([frames, next_frame[:, None]], axis=1).astype(np.int16)
        moved = (np.diff(clip, axis=1) != 0).any(axis=1).reshape(count, 32, 32)
        gray = next_frame.reshape(count, 32, 32).astype(np.float32) / 255.0
        for c in range(count):
            image = np.repeat(gray[c][..., None], 3, axis=-1)
            image[moved[c]] = (1.0, 0.15, 0.15)
            axes[r, c].imshow(image, interpolation="nearest")
            axes[r, c].set_xticks([]), axes[r, c].set_yticks([])
            axes[r, c].set_xlabel(f"{moved[c].mean():.0%}", fontsize=7)
        axes[r, 0].set_ylabel(label, fontsize=7)
    figure.suptitle(f"{title}: 32x32 crops (red: pixels that changed over the clip; below: their share)", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="+", help="dataset folders (gantree collect)")
    parser.add_argument("--windows", type=int, default=4000, help="random windows per dataset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--crops", help="a folder for GAME-crops.png per dataset")
    args = parser.parse_args()
    rows = {}
    for path in args.data:
        dataset = open_dataset(path)
        windows = Windows(dataset, "train", history=4, action_history=0)
        rows[f"{dataset.meta['game']} ({path.rstrip('/').split('/')[-1]})"] = measure(windows, args.windows, args.seed)
        if args.crops:
            Path(args.crops).mkdir(parents=True, exist_ok=True)
            draw_crops(windows, str(Path(args.crops) / f"{dataset.meta['game']}-crops.png"), dataset.meta["game"],
                       seed=args.seed)
    columns = list(next(iter(rows.values())))
    print("| dataset | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for name, row in rows.items():
        print(f"| {name} | " + " | ".join(f"{row[c]:.3f}" for c in columns) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
