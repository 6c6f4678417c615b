"""Does the "with movement" sampler focus GAN training on what moves? The paper's BeamRider claim, measured.

Xiao & Kesineni (section 5) say BeamRider fails because "the entire image is moving", so sampling crops
"with movement" (Mathieu et al.) finds no focus. For each dataset, on random windows of its train split
(4 history frames and the next one, as the GAN trains on them), this prints:

- ``moving px``: the share of pixels that change between consecutive frames of a clip;
- for full frames at the cpu preset's threshold (10), for 32x32 crops at the paper preset's (100), and for
  32x32 crops at the game's own 90th percentile of crop movement (every game then accepts 10%):
  ``accept``, the share of random clips whose summed squared frame differences pass the threshold (the
  sampler keeps those, and redraws the others with probability 0.95), and ``focus``, the moving-pixel
  share of the clips the sampler returns divided by that of random clips (1.0: it picks no differently
  from chance).

    python scripts/movement_sampler.py DATA [DATA ...] [--windows 4000] [--seed 0]

The frames are the datasets' (84x84 gray here; the paper cropped 32x32 from 210x160 colour frames).
"""

from __future__ import annotations

import argparse

import numpy as np

from gantree.data import open_dataset
from gantree.data.windows import Windows

SETTINGS = {"full, 10 (cpu)": (None, 10.0), "32x32, 100 (paper)": (32, 100.0), "32x32, game's p90": (32, None)}
"""Label -> (crop, movement_threshold) of the two presets' samplers (gantree/training/dynamics.py), and 32x32
crops at a threshold that 10% of the game's random crops pass (so the games compare at one acceptance)."""


def moving_share(frames: np.ndarray, next_frame: np.ndarray) -> np.ndarray:
    """Per clip: the share of pixels that differ between consecutive frames (history + next), [B]."""
    clip = np.concatenate([frames, next_frame[:, None]], axis=1).astype(np.int16)
    return (np.diff(clip, axis=1) != 0).reshape(len(clip), -1).mean(axis=1)


def measure(windows: Windows, count: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    height, width = windows.frame_shape[-2:]
    t = windows.positions[rng.integers(0, len(windows), count)]
    row: dict[str, float] = {}
    full = windows.gather(t)
    row["moving px"] = float(moving_share(full["frames"].numpy(), full["next_frame"].numpy()).mean())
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
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="+", help="dataset folders (gantree collect)")
    parser.add_argument("--windows", type=int, default=4000, help="random windows per dataset")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rows = {}
    for path in args.data:
        dataset = open_dataset(path)
        rows[f"{dataset.meta['game']} ({path.rstrip('/').split('/')[-1]})"] = measure(
            Windows(dataset, "train", history=4, action_history=0), args.windows, args.seed)
    columns = list(next(iter(rows.values())))
    print("| dataset | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for name, row in rows.items():
        print(f"| {name} | " + " | ".join(f"{row[c]:.3f}" for c in columns) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
