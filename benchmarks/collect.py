"""Agent steps/s of `gantree collect` against a plain single Gymnasium env loop, in the same run.

Both: random policy, Pong, paper protocol (frameskip 4, no sticky actions), max over the last two
raw frames, 84x84 gray with area interpolation. The baseline is gymnasium's own ALE env
(`ALE/Pong-v5`, frameskip=1) under `gymnasium.wrappers.AtariPreprocessing`, stepping only; gantree
also compresses and writes every episode. Optionally (if installed) envpool, for reference.

Measured twice: in this process (stepping only, start-up left out), and as a user runs each, start-up
included: `gantree collect ...` as a command against a Python script of the plain loop, each timed
from launch to exit.

    python benchmarks/collect.py [--steps 36000] [--envs 0]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def gymnasium_loop(steps: int) -> float:
    import ale_py
    import gymnasium as gym

    gym.register_envs(ale_py)
    env = gym.make("ALE/Pong-v5", frameskip=1, repeat_action_probability=0.0, full_action_space=False)
    env = gym.wrappers.AtariPreprocessing(env, noop_max=0, frame_skip=4, screen_size=84, grayscale_obs=True)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    started = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(6)))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - started)


def gantree_collect(steps: int, envs: int) -> float:
    from gantree.data.collect import CollectOptions, RandomPolicy, collect, default_envs
    from gantree.envs import env_settings

    settings = env_settings("pong")
    out = Path(tempfile.mkdtemp()) / "data"
    try:
        started = time.perf_counter()
        collect(settings, out, steps, RandomPolicy(settings.num_actions),
                CollectOptions(seed=0, envs=envs or default_envs(), progress=False))
        return steps / (time.perf_counter() - started)
    finally:
        shutil.rmtree(out.parent)


PLAIN_LOOP = """
import sys
import ale_py, gymnasium as gym, numpy as np
gym.register_envs(ale_py)
env = gym.make("ALE/Pong-v5", frameskip=1, repeat_action_probability=0.0, full_action_space=False)
env = gym.wrappers.AtariPreprocessing(env, noop_max=0, frame_skip=4, screen_size=84, grayscale_obs=True)
rng = np.random.default_rng(0)
env.reset(seed=0)
for _ in range(int(sys.argv[1])):
    _, _, terminated, truncated, _ = env.step(int(rng.integers(6)))
    if terminated or truncated:
        env.reset()
"""


def whole_commands(steps: int, envs: int) -> tuple[float, float]:
    """Agent steps/s of the plain loop's script and of the ``gantree collect`` command, each timed from
    launch to exit (interpreter start, imports, worker start-up and the writes included)."""
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", PLAIN_LOOP, str(steps)], check=True)
    plain = steps / (time.perf_counter() - started)
    out = Path(tempfile.mkdtemp()) / "data"
    try:
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "gantree.cli", "collect", "--game", "pong", "--steps", str(steps),
                        "--policy", "random", "--envs", str(envs), "--no-progress", "--out", str(out)],
                       check=True, stdout=subprocess.DEVNULL)
        ours = steps / (time.perf_counter() - started)
    finally:
        shutil.rmtree(out.parent)
    return plain, ours


def envpool_loop(steps: int, envs: int) -> float | None:
    try:
        import envpool
    except ImportError:
        return None
    pool = envpool.make("Pong-v5", env_type="gymnasium", num_envs=envs, batch_size=envs, frame_skip=4,
                        repeat_action_probability=0.0, stack_num=1, gray_scale=True, img_height=84, img_width=84,
                        episodic_life=False, reward_clip=False, noop_max=1, seed=0, num_threads=envs)
    pool.reset()
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    for _ in range(steps // envs):
        pool.step(rng.integers(0, 6, envs))
    return (steps // envs) * envs / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=36_000, help="agent steps per measurement")
    parser.add_argument("--envs", type=int, default=0, help="gantree worker processes (0 = one per core)")
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    baseline = gymnasium_loop(args.steps)
    ours = gantree_collect(args.steps, args.envs)
    print(f"machine: {cores} cores; {args.steps} agent steps of random Pong, 84x84 gray, paper protocol")
    print(f"gymnasium single env loop (AtariPreprocessing): {baseline:8.0f} agent steps/s")
    print(f"gantree collect (envs={args.envs or cores}, writes the dataset): {ours:8.0f} agent steps/s")
    print(f"ratio gantree / gymnasium: {ours / baseline:.2f}x (goal >= 1.3)")
    plain, command = whole_commands(args.steps, args.envs or cores)
    print(f"as commands, start-up included: plain loop script {plain:8.0f} agent steps/s, "
          f"gantree collect {command:8.0f} agent steps/s: {command / plain:.2f}x (goal >= 1.3)")
    pool = envpool_loop(args.steps, args.envs or cores)
    if pool is not None:
        print(f"envpool for reference (envs={args.envs or cores}, stepping only): {pool:8.0f} agent steps/s")


if __name__ == "__main__":
    main()
