"""How much does a grown generator's added scale (``train-model --refine-maps``) change its predictions?

A ``--refine-maps`` generator ends in two full-resolution scales: the preset's finest, then the added one, which
adds its correction to the first's predicted change. On random windows of a dataset this prints, per model, the
PSNR (uint8, peak 255, pooled over the windows) of the last scale's prediction and of the one before it against
the true next frame, and of the one against the other: how far the added capacity moved the prediction (exact
agreement is 100 dB).

    python scripts/scale_share.py MODEL.pt [MODEL.pt ...] --data DATA [--split test] [--windows 256] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from gantree.data import open_dataset
from gantree.models.dynamics import to_uint8
from gantree.models.learned import GeneratorDynamics, load_dynamics

EXACT_DB = 100.0


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB, peak 255) of the pooled squared difference of two uint8-valued arrays; equal ones: EXACT_DB."""
    mse = float(((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean())
    return EXACT_DB if mse == 0 else 10 * np.log10(255.0**2 / mse)


def measure(dynamics: GeneratorDynamics, batch: dict) -> dict[str, float]:
    """The last two scales' predictions of ``batch``'s next frames against the truth and each other."""
    outputs = dynamics.predict_scales(torch.as_tensor(batch["frames"]), torch.as_tensor(batch["actions"]))
    if len(outputs) < 2 or outputs[-1].shape != outputs[-2].shape:
        raise ValueError("the generator's last two scales are not both at full resolution (no --refine-maps scale)")
    last, before = to_uint8(outputs[-1][:, 0]).numpy(), to_uint8(outputs[-2][:, 0]).numpy()
    truth = np.asarray(batch["next_frame"])
    return {"last_vs_truth": psnr(last, truth), "before_vs_truth": psnr(before, truth),
            "last_vs_before": psnr(last, before)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+")
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--windows", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    dataset = open_dataset(args.data)
    windows = dataset.windows(args.split, history=4, action_history=2)
    batch = windows.sample(args.windows, np.random.default_rng(args.seed), movement=False, movement_threshold=0.0)
    print(f"{args.windows} windows of the {args.split} split ({args.data}), 1 step; PSNR in dB, uint8, pooled")
    print("| model | last scale vs truth | the scale before vs truth | last vs the one before |\n|---|---|---|---|")
    for path in args.models:
        try:
            figures = measure(load_dynamics(path, bf16=False, device="cpu"), batch)
        except ValueError as error:
            sys.exit(f"scale_share.py: {path}: {error}")
        print(f"| {path} | {figures['last_vs_truth']:.2f} | {figures['before_vs_truth']:.2f} | "
              f"{figures['last_vs_before']:.2f} |")


if __name__ == "__main__":
    main()
