"""How the DQN and the tree over a model decide at Breakout's serve (the ball not yet launched).

    python scripts/serve_decisions.py --states STATES --dynamics pretrained/breakout/gan.pt [MORE ...] [--depth 1]

The serve states of a labelled state set (``gantree eval-planner``) are found by the oracle alone: those
where the depth-1 oracle tree values FIRE more than NOOP by over ``--margin`` (away from the serve the two
actions are the same in Breakout). On them it prints how often the DQN, the pure tree, the tree with ties within
0.02 and the blend w = 0.7 press FIRE, and their mean regret against the oracle tree at the same depth,
as ``eval-planner`` scores it (the same rule functions). Every state of the set is used (fit and test):
nothing is fitted here.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from gantree.agents import load_agent
from gantree.errors import UsageError
from gantree.planner_benchmark import BenchmarkedSearch, load_states, plan_states, rule_actions
from gantree.shipped import model_file

RULES = (("tree, strict", 1.0, 0.0), ("tree, ties 0.02", 1.0, 0.02), ("blend w 0.7", 0.7, 0.0))


def regret(oracle: np.ndarray, actions: np.ndarray) -> float:
    return float(np.mean(oracle.max(1) - oracle[np.arange(len(actions)), actions]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", required=True, help="a state set folder of Breakout")
    parser.add_argument("--dynamics", nargs="+", required=True, help="models to plan over (checkpoints or copy)")
    parser.add_argument("--depth", type=int, default=1)
    parser.add_argument("--margin", type=float, default=0.05, help="oracle value of FIRE minus NOOP's, at least")
    args = parser.parse_args()
    torch.set_num_threads(1)
    states = load_states(args.states)
    meanings = states.meta["action_meanings"]
    if "FIRE" not in meanings or "NOOP" not in meanings or args.depth not in states.oracle:
        raise SystemExit(f"error: {args.states} needs FIRE and NOOP actions and oracle labels at depth {args.depth}")
    fire, noop = meanings.index("FIRE"), meanings.index("NOOP")
    # Serves are found one step ahead (at depth 2 NOOP-then-FIRE launches too); the choices are scored at --depth.
    finder = 1 if 1 in states.oracle else args.depth
    oracle = states.oracle[finder]
    index = np.flatnonzero(oracle[:, fire] - oracle[:, noop] > args.margin)
    print(f"{args.states}: {len(index)} of {len(states)} states are serves (depth-{finder} oracle FIRE - NOOP > "
          f"{args.margin}); decisions scored by the depth-{args.depth} oracle tree")
    if not len(index):
        return
    serves = states.subset(index)
    agent_file = model_file(states.meta["config"]["agent"], "agent")
    qnet = load_agent(agent_file).qnet
    print(f"DQN alone: FIRE in {np.mean(serves.greedy == fire):.0%}, regret {regret(serves.oracle[args.depth], serves.greedy):.4f}")
    for model in args.dynamics:
        try:
            tree = plan_states(serves, qnet, BenchmarkedSearch(model, args.depth), agent_file, progress=False)
        except UsageError as error:
            raise SystemExit(f"error: {error}") from None
        for name, blend, tau in RULES:
            actions = rule_actions(serves, tree, blend, tau)
            print(f"{model} {name}: FIRE in {np.mean(actions == fire):.0%}, "
                  f"regret {regret(serves.oracle[args.depth], actions):.4f}")


if __name__ == "__main__":
    main()
