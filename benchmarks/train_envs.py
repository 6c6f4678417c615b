"""Agent steps/s of train-agent with the tree planner over a learned model acting, one environment
against N side by side (``--envs N``: one planner call, so one model call per depth, for all N roots),
against the DQN alone, all in the same run.

Every row trains from scratch on Pong for ``--agent-steps`` agent steps, learning (a gradient step
every 4 agent steps, batch 32) from ``--learning-starts`` on, no evaluation games, precision as
train-agent's default (bf16 only where the device computes it natively). The goal (issue 14): the
tree over the learned model at depth 1 trains at >= 100 agent steps/s on the project's 2-core machine
and at >= 0.6x the DQN alone.

    python benchmarks/train_envs.py [--agent-steps 4000] [--learning-starts 1000] [--envs 1 8 16] \
        [--dynamics pretrained/pong/gan.pt] [--depth 1]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def rate(agent_steps: int, learning_starts: int, envs: int, planner: str, dynamics: str, depth: int) -> float:
    """Agent steps/s of one train-agent run, start-up (model loading, env creation) excluded."""
    from gantree.training.dqn import DQNTrainer, TrainAgentConfig
    from gantree.training.run import run_folder, run_training

    with tempfile.TemporaryDirectory() as folder:
        cfg = TrainAgentConfig(out=Path(folder) / "run", game="pong", agent_steps=agent_steps, envs=envs,
                               learning_starts_agent_steps=learning_starts, buffer_agent_steps=agent_steps + 100,
                               batch_size=32, train_every_agent_steps=4, eval_episodes=0, noop_max=0,
                               planner=planner, dynamics=dynamics, depth=depth, progress=False, tensorboard=False)
        with run_folder(cfg.out, "train-agent", False) as checkpoint:
            trainer = DQNTrainer(cfg)
            started = time.perf_counter()
            summary = run_training(trainer, trainer.run_spec(), checkpoint)
        seconds = time.perf_counter() - started
        assert summary["agent_steps"] == agent_steps
        return agent_steps / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent-steps", type=int, default=4000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 8, 16])
    parser.add_argument("--dynamics", default="pretrained/pong/gan.pt")
    parser.add_argument("--depth", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    import torch

    from gantree.precision import native_bf16

    print(f"{args.agent_steps} agent steps of Pong per row, learning from agent step {args.learning_starts}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, bf16 {'native' if native_bf16('cpu') else 'off (emulated here)'}")
    rows = []
    dqn = rate(args.agent_steps, args.learning_starts, 1, "none", "copy", 1)
    rows.append({"agent": "DQN alone", "envs": 1, "agent_steps_per_second": dqn})
    print(f"DQN alone, --envs 1: {dqn:6.1f} agent steps/s (the baseline)")
    for envs in args.envs:
        tree = rate(args.agent_steps, args.learning_starts, envs, "tree", args.dynamics, args.depth)
        rows.append({"agent": f"DQN + tree d={args.depth} over {args.dynamics}", "envs": envs,
                     "agent_steps_per_second": tree, "ratio_to_dqn": tree / dqn})
        print(f"DQN + tree d={args.depth} over {args.dynamics}, --envs {envs:3d}: {tree:6.1f} agent steps/s = "
              f"{tree / dqn:.2f}x the DQN alone (goal: >= 100 and >= 0.6x)")
    most = max(args.envs)
    dqn_most = rate(args.agent_steps, args.learning_starts, most, "none", "copy", 1)
    rows.append({"agent": "DQN alone", "envs": most, "agent_steps_per_second": dqn_most, "ratio_to_dqn": dqn_most / dqn})
    print(f"DQN alone, --envs {most}: {dqn_most:6.1f} agent steps/s = {dqn_most / dqn:.2f}x --envs 1")
    if args.json:
        args.json.write_text(json.dumps({"agent_steps": args.agent_steps, "learning_starts": args.learning_starts,
                                         "threads": torch.get_num_threads(), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
