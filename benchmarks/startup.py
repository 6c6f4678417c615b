"""Start-up time of the `gantree` command: `--help`, `games` and `info DATASET`, against a bare
interpreter and `python -c "import tyro"` (the parser gantree is built on), in the same run.

Each command is a fresh process (`python -m gantree.cli`, what the `gantree` script runs), timed from start to exit, the median of --repeats runs. Wall
time on a shared machine moves with its load, so the ratios to the two baselines measured
alongside are the comparable numbers. The project's goal: each command under 1 s (before any
work of its own: `games` prints from a recorded table, `info` reads one small dataset).

    python benchmarks/startup.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent


def seconds(argv: list[str], repeats: int) -> float:
    """Median wall seconds of running ``argv`` as a fresh process (output discarded)."""
    env = {**os.environ, "PYTHONPATH": f"{REPOSITORY}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    subprocess.run(argv, capture_output=True, env=env, check=True)  # warm the file cache and .pyc files
    runs = []
    for _ in range(repeats):
        started = time.perf_counter()
        subprocess.run(argv, capture_output=True, env=env, check=True)
        runs.append(time.perf_counter() - started)
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="runs per command (the median is shown)")
    args = parser.parse_args()
    python = sys.executable
    data = Path(tempfile.mkdtemp()) / "data"
    try:
        gantree = [python, "-m", "gantree.cli"]
        subprocess.run([*gantree, "collect", "--game", "pong", "--steps", "300", "--envs", "1", "--out", str(data),
                        "--no-progress"], capture_output=True, check=True, cwd=REPOSITORY)
        bare = seconds([python, "-c", "pass"], args.repeats)
        tyro = seconds([python, "-c", "import tyro"], args.repeats)
        print(f"median of {args.repeats} runs, {len(os.sched_getaffinity(0))} cores, Python {sys.version.split()[0]}")
        for name, took in [("python -c pass", bare), ('python -c "import tyro"', tyro)]:
            print(f"{name:<26} {took:6.3f} s")
        for name, argv in [("gantree --help", ["--help"]), ("gantree games", ["games"]),
                           ("gantree info DATASET", ["info", str(data)])]:
            took = seconds([*gantree, *argv], args.repeats)
            print(f"{name:<26} {took:6.3f} s  = {took / tyro:4.1f}x import tyro, {took / bare:5.1f}x bare "
                  f"(goal: under 1 s)")
    finally:
        shutil.rmtree(data.parent)


if __name__ == "__main__":
    main()
