"""Generator speed: FLOPs per sample, inference and training samples/s, fp32 vs bf16, against a roofline.

The roofline is a bf16 matrix product (2048^3) measured in the same run. Inference is measured at
the tree's batch sizes (1, 6, 36 = one Pong root, depth 1, depth 2); training at the preset's batch
(generator and discriminator, forward and backward, both optimiser steps: one iteration).

    python benchmarks/model.py [--preset cpu] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import torch

from gantree.cpu_memory import keep_large_allocations
from gantree.models.fused_conv import flop_counter
from gantree.models.multiscale import MultiScaleDiscriminator, MultiScaleGenerator, frame_pyramid, targets_at_scales
from gantree.training.dynamics import PRESETS, adversarial_logits, bce, real_and_fake_logits, reconstruction_losses


def best_seconds(fn, repeats: int) -> float:
    fn()  # warm-up (oneDNN picks its kernels on first use)
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return min(times)


def flops(fn) -> int:
    counter = flop_counter()
    with counter:
        fn()
    return counter.get_total_flops()


def matmul_roofline(repeats: int) -> float:
    a = torch.randn(2048, 2048, dtype=torch.bfloat16)
    b = torch.randn(2048, 2048, dtype=torch.bfloat16)
    return 2 * 2048**3 / best_seconds(lambda: a @ b, repeats) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    preset = PRESETS[args.preset]
    keep_large_allocations()  # as gantree's trainer and learned dynamics do
    torch.manual_seed(0)
    generator_cfg = replace(preset.generator)  # 84x84 gray, i = 4, j = 2, 6 actions
    generator = MultiScaleGenerator(generator_cfg)
    discriminator = MultiScaleDiscriminator(preset.discriminator, generator_cfg)
    g_opt = torch.optim.Adam(generator.parameters(), 1e-4)
    d_opt = torch.optim.Adam(discriminator.parameters(), 1e-4)
    h, w = generator_cfg.frame_height, generator_cfg.frame_width

    def batch(n):
        frames = torch.rand(n, generator_cfg.history, h, w) * 2 - 1
        actions = torch.randint(0, generator_cfg.num_actions, (n, generator_cfg.action_history))
        return frames, actions, torch.rand(n, 1, h, w) * 2 - 1

    # The peak varies by up to a third between runs here (turbo, neighbours): take the best of 30.
    roofline = max(matmul_roofline(10) for _ in range(3))
    frames1, actions1, _ = batch(1)
    g_flops = flops(lambda: generator(frames1, actions1))
    print(f"machine: {len(os.sched_getaffinity(0))} cores, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"roofline: bf16 matmul 2048^3 = {roofline:.0f} GFLOP/s")
    print(f"generator ({args.preset} preset, {h}x{w}): {g_flops / 1e9:.3f} GFLOP per sample forward, "
          f"{sum(p.numel() for p in generator.parameters()) / 1e6:.2f} M parameters")
    print()
    print("| what | memory format | batch | fp32 samples/s | bf16 samples/s | bf16 GFLOP/s | % of roofline |")
    print("|---|---|---|---|---|---|---|")
    for memory_format in (torch.contiguous_format, torch.channels_last):
        generator.to(memory_format=memory_format)
        discriminator.to(memory_format=memory_format)
        measure(generator, discriminator, g_opt, d_opt, batch, g_flops, roofline, preset, memory_format, args.repeats)


def measure(generator, discriminator, g_opt, d_opt, batch, g_flops, roofline, preset, memory_format, repeats):
    """One table row per inference batch size and one for a training iteration, in ``memory_format``
    (gantree's trainers and GeneratorDynamics use channels_last)."""
    layout = "channels_last" if memory_format == torch.channels_last else "contiguous"
    for n in (1, 6, 36):
        frames, actions, _ = batch(n)
        rates = {}
        for name, enabled in (("fp32", False), ("bf16", True)):
            def infer(frames=frames, actions=actions, enabled=enabled):
                with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
                    generator(frames, actions)
            rates[name] = n / best_seconds(infer, repeats)
        achieved = rates["bf16"] * g_flops / 1e9
        print(f"| inference | {layout} | {n} | {rates['fp32']:.0f} | {rates['bf16']:.0f} | {achieved:.0f} | "
              f"{100 * achieved / roofline:.0f}% |")
    n = preset.batch_size
    frames, actions, target_frame = batch(n)
    targets = targets_at_scales(target_frame, generator.sizes)

    def iteration(enabled):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
            pyramid = frame_pyramid(frames, generator.sizes)
            predictions = generator(frames, actions, pyramid)
            real, fake = real_and_fake_logits(discriminator, frames, actions, targets, predictions, pyramid)
        d_loss = bce(real, 1.0) + bce(fake, 0.0)
        d_opt.zero_grad()
        d_loss.backward()
        d_opt.step()
        l2, gdl = reconstruction_losses(predictions, targets)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
            adversarial = bce(adversarial_logits(discriminator, frames, actions, predictions, pyramid), 1.0)
        g_opt.zero_grad()
        (l2 + gdl + 0.05 * adversarial).backward()
        g_opt.step()

    train_flops = flops(lambda: iteration(False))
    rates = {name: n / best_seconds(lambda enabled=enabled: iteration(enabled), repeats)
             for name, enabled in (("fp32", False), ("bf16", True))}
    achieved = rates["bf16"] / n * train_flops / 1e9
    print(f"| training iteration (G + D) | {layout} | {n} | {rates['fp32']:.0f} | {rates['bf16']:.0f} | {achieved:.0f} | "
          f"{100 * achieved / roofline:.0f}% |")
    print(f"|  | training: {train_flops / n / 1e9:.3f} GFLOP per sample per iteration, "
          f"{n / rates['bf16'] * 1000:.0f} ms per bf16 iteration ({layout}); target >= 40% of the roofline | | | | | |")
    # This machine's speed drifts by up to a third within minutes (turbo, neighbours), so the same
    # iteration against a roofline measured earlier reads 37% to 55%. Pairs measured back to back:
    pairs = []
    for _ in range(5):
        peak = max(matmul_roofline(10) for _ in range(2))
        seconds = best_seconds(lambda: iteration(True), 3)
        pairs.append((train_flops / seconds / 1e9 / peak, seconds, peak))
    pairs.sort()
    ratio, seconds, peak = pairs[len(pairs) // 2]
    print(f"|  | {layout}: 5 pairs of (roofline, bf16 iteration) measured back to back: median "
          f"{100 * ratio:.0f}% ({seconds * 1000:.0f} ms against {peak:.0f} GFLOP/s), range "
          f"{100 * pairs[0][0]:.0f}-{100 * pairs[-1][0]:.0f}% | | | | | |")


if __name__ == "__main__":
    main()
