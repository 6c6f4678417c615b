"""Planner latency: ms per decision at depth 1, 2, 3 on Pong (6 actions), batched vs one node at a time.

Models: the shipped GAN (`pretrained/pong/gan.pt`) and the emulator oracle, with a Nature-DQN
Q-network at the leaves (random weights: latency does not depend on them). The batched search
sends all nodes of a depth through the model in one call and all leaves through the Q-network in
one call; the reference search expands one node at a time. Also the generator FLOPs per decision
and the GFLOP/s achieved by the batched search. Target: depth 2 <= 30 ms per decision.

    python benchmarks/planner.py [--gan pretrained/pong/gan.pt] [--decisions 10] [--repeats 5]

``--gan`` may be given several times (each row is named by the file's stem, ``gan`` for the shipped
cpu-preset GAN, ``gan-fast`` for the fast-preset one): ``--gan pretrained/pong/gan.pt --gan
pretrained/pong/gan-fast.pt`` times both in one run.

``--widths 64,128,64/32,64,32/16,32,16`` adds rows for an untrained generator of those hidden
widths per scale (coarse to fine; the shipped GAN's kernels and scales unless a scale says its own,
``32,32:5,3,5``): what a smaller model would cost before one is trained (latency does not depend
on the weights).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from gantree.envs import make_env
from gantree.models.fused_conv import flop_counter
from gantree.models.learned import GeneratorDynamics, load_dynamics
from gantree.models.multiscale import MultiScaleGenerator
from gantree.models.qnet import QNetConfig, QNetwork
from gantree.planning import TreePlanner, TreeSearchConfig
from gantree.planning.oracle import oracle_dynamics


def history(env, steps: int = 40, seed: int = 0):
    """A real Pong history: frames [T, 84, 84] and the actions taken, from a short random play."""
    rng = np.random.default_rng(seed)
    frames = [env.reset(seed=seed)[0]]
    actions = []
    for _ in range(steps):
        action = int(rng.integers(env.action_space.n))
        frames.append(env.step(action)[0])
        actions.append(action)
    return torch.from_numpy(np.stack(frames)), torch.tensor(actions)


def ms_per_decision(search, frames, actions, decisions: int) -> float:
    """Median wall time of ``decisions`` searches, after warm-up ones (the median: on a shared
    2-core machine a few decisions catch another process's time slice)."""
    for _ in range(3):
        search(frames, actions)
    times = []
    for _ in range(decisions):
        started = time.perf_counter()
        search(frames, actions)
        times.append(time.perf_counter() - started)
    return float(np.median(times)) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gan", type=Path, action="append", default=[],
                        help="a trained Pong dynamics checkpoint (repeatable); default pretrained/pong/gan.pt")
    parser.add_argument("--decisions", type=int, default=10)
    parser.add_argument("--widths", action="append", default=[],
                        help="hidden widths per scale of an untrained generator to time too, e.g. 64,128,64/32,64,32/16,32,16 "
                             "(a scale may add its kernels: 32,32:5,3,5)")
    parser.add_argument("--depths", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--repeats", type=int, default=1,
                        help="measure the batched search this many times (each a median of --decisions) and report "
                             "the median and the range: the machine's speed drifts by a third within minutes")
    parser.add_argument("--no-oracle", action="store_true")
    args = parser.parse_args()
    torch.manual_seed(0)
    env = make_env("pong")
    frames, actions = history(env)
    qnet = QNetwork(QNetConfig(num_actions=6)).eval()
    models = {path.stem: load_dynamics(path) for path in args.gan or [Path("pretrained/pong/gan.pt")]}
    shipped = load_dynamics("pretrained/pong/gan.pt").generator.cfg if args.widths else None
    for widths in args.widths:
        maps, kernels = [], []
        for k, scale in enumerate(widths.split("/")):
            hidden, _, sizes = scale.partition(":")  # "32,32:5,3,5": own kernels, else the shipped ones
            maps.append(tuple(int(w) for w in hidden.split(",")))
            kernels.append(tuple(int(x) for x in sizes.split(",")) if sizes else shipped.kernel_sizes[k])
        cfg = replace(shipped, feature_maps=tuple(maps), kernel_sizes=tuple(kernels))  # checks them
        models[f"untrained {widths}"] = GeneratorDynamics(MultiScaleGenerator(cfg), "gan", game="pong")
    if not args.no_oracle:
        models["oracle"] = oracle_dynamics(env)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; Pong, 6 actions; "
          f"median ms of {args.decisions} decisions each (one-at-a-time: of {max(1, args.decisions // 5)})")
    if args.repeats > 1:
        print(f"batched ms: median of {args.repeats} measurements (their range in brackets)")
    print("| model | depth | nodes | batched ms | one-at-a-time ms | speed-up | GFLOP per decision (G + Q) | GFLOP/s |")
    print("|---|---|---|---|---|---|---|---|")
    for name, model in models.items():
        for depth in args.depths:
            planner = TreePlanner(model, qnet.q_values, 6, TreeSearchConfig(depth=depth))
            runs = sorted(ms_per_decision(planner.plan, frames, actions, args.decisions) for _ in range(args.repeats))
            batched = float(np.median(runs))
            single = ms_per_decision(planner.reference_plan, frames, actions, max(1, args.decisions // 5))
            gflop = ""
            rate = ""
            if name != "oracle":
                counter = flop_counter()
                with counter:
                    planner.plan(frames, actions)
                gflop = f"{counter.get_total_flops() / 1e9:.2f}"
                rate = f"{counter.get_total_flops() / 1e9 / (batched / 1e3):.0f}"
            nodes = sum(6**k for k in range(1, depth + 1))
            spread = f" ({runs[0]:.1f}-{runs[-1]:.1f})" if len(runs) > 1 else ""
            print(f"| {name} | {depth} | {nodes} | {batched:.1f}{spread} | {single:.1f} | {single / batched:.1f}x | "
                  f"{gflop} | {rate} |")


if __name__ == "__main__":
    main()
