"""How far a depth-1 lookahead over the emulator agrees with the DQN's own choice.

Plays one game of Pong with the DQN's greedy actions and, at each of the first 600 decisions, also
runs the depth-1 tree over the oracle (the real emulator). Prints how often the lookahead's strict
argmax picks the DQN's action, the spread of the values between actions (lookahead vs Q(s, .)), and
how often a tie tolerance tau would still let the tree override the DQN.

    python benchmarks/lookahead.py [--agent pretrained/pong/dqn.pt] [--seed 3] [--decisions 600]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import gantree
from gantree.envs import AtariEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default="pretrained/pong/dqn.pt")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--decisions", type=int, default=600)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = AtariEnv(gantree.load_agent(args.agent).settings)
    tree = gantree.load_agent(args.agent, planner="tree", depth=1, dynamics="oracle", env=env, tie_tolerance=0.0)
    observation, _ = env.reset(seed=args.seed)
    tree.reset()
    q_values, lookahead = [], []
    for _ in range(args.decisions):
        plan = tree.plan(observation)
        q_values.append(plan.root_q.numpy())
        lookahead.append(plan.root_values.numpy())
        observation, _, terminated, truncated, _ = env.step(int(plan.root_q.argmax()))  # the DQN's action
        if terminated or truncated:
            break
    q, v = np.stack(q_values), np.stack(lookahead)
    greedy = q.argmax(1)
    print(f"{len(q)} decisions of {args.agent}, game seed {args.seed}")
    print(f"strict argmax of the lookahead = the DQN's action: {np.mean(v.argmax(1) == greedy):.3f}")
    print(f"mean spread between actions: Q(s, .) {np.mean(q.max(1) - q.min(1)):.3f}, "
          f"lookahead r + gamma max Q(s') {np.mean(v.max(1) - v.min(1)):.3f}")
    for tau in (0.0, 0.005, 0.01, 0.02, 0.05):
        keep = v[np.arange(len(v)), greedy] >= v.max(1) - tau
        print(f"tie tolerance {tau}: the tree overrides the DQN in {1 - keep.mean():.2f} of decisions")


if __name__ == "__main__":
    main()
