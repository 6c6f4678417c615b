"""How far a depth-1 lookahead agrees with the DQN's own choice, over the emulator and over a model.

Plays one game with the DQN's greedy actions and, at each of the first N decisions, also runs the
depth-1 tree over the oracle (the real emulator) and over each ``--dynamics`` model from the same
history. Prints, per model: how often the lookahead's strict argmax picks the DQN's action, the
spread of the values between actions (lookahead vs Q(s, .)), the error of the model's lookahead
values against the oracle's (the part of the tree's signal that is model error), and for each tie
tolerance tau how often the tree would override the DQN, and how often such an override picks an
action the oracle's lookahead also rates above the DQN's; and the smallest tolerance whose
overrides are right at least ``--trust`` of the time (a way to calibrate ``--tie-tolerance`` for a
model on games other than the evaluation's: the evaluation uses game seeds 0-9).

    python benchmarks/lookahead.py [--agent pretrained/pong/dqn.pt] [--dynamics pretrained/pong/gan.pt]
                                   [--seed 3] [--decisions 600] [--trust 0.7]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import gantree
from gantree.agents import build_planner
from gantree.envs import AtariEnv

TOLERANCES = (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default="pretrained/pong/dqn.pt")
    parser.add_argument("--dynamics", nargs="*", default=[], help="dynamics checkpoints to compare with the oracle")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--decisions", type=int, default=600)
    parser.add_argument("--trust", type=float, default=0.7,
                        help="the share of right overrides a calibrated tie tolerance must reach")
    args = parser.parse_args()
    torch.set_num_threads(1)
    dqn = gantree.load_agent(args.agent)
    env = AtariEnv(dqn.settings)
    game = dqn.settings.game
    planners = {"oracle": build_planner(dqn.qnet, "tree", 1, "oracle", env, game, tie_tolerance=0.0)}
    for path in args.dynamics:
        planners[path] = build_planner(dqn.qnet, "tree", 1, path, None, game, tie_tolerance=0.0)
    kept_frames = max(p.frames_kept for p in planners.values())
    kept_actions = max(max(p.actions_kept for p in planners.values()), 1)
    observation, _ = env.reset(seed=args.seed)
    frames = np.repeat(observation[None], kept_frames, axis=0)
    actions = np.zeros(kept_actions, np.int64)  # NOOP before the first step, as the agents assume
    q_values, lookahead = [], {name: [] for name in planners}
    for _ in range(args.decisions):
        for name, planner in planners.items():
            plan = planner.plan(frames, actions[len(actions) - planner.actions_kept:] if planner.actions_kept else None)
            lookahead[name].append(plan.root_values.numpy())
        q_values.append(plan.root_q.numpy())
        action = int(plan.root_q.argmax())  # the DQN's action
        observation, _, terminated, truncated, _ = env.step(action)
        frames = np.concatenate([frames[1:], observation[None]])
        actions = np.concatenate([actions[1:], [action]])
        if terminated or truncated:
            break
    q = np.stack(q_values)
    greedy = q.argmax(1)
    rows = np.arange(len(q))
    oracle = np.stack(lookahead["oracle"])
    print(f"{len(q)} decisions of {args.agent} playing {game}, game seed {args.seed}; "
          f"Q(s, .) spread between actions {np.mean(q.max(1) - q.min(1)):.3f}")
    for name, values in lookahead.items():
        v = np.stack(values)
        print(f"\n== lookahead over {name}")
        print(f"strict argmax = the DQN's action: {np.mean(v.argmax(1) == greedy):.3f}; "
              f"= the oracle lookahead's argmax: {np.mean(v.argmax(1) == oracle.argmax(1)):.3f}")
        print(f"mean spread between actions: {np.mean(v.max(1) - v.min(1)):.3f}")
        if name == "oracle":
            # With an exact Q, r + gamma max Q(s'_a) = Q(s, a): their difference is the Q-network's
            # one-step inconsistency, and only its part that differs between actions can reorder them.
            residual = v - q
            relative = residual - residual.mean(1, keepdims=True)
            print(f"one-step inconsistency r + gamma max Q(s'_a) - Q(s, a): mean {residual.mean():+.3f}; its part "
                  f"that differs between actions: mean |.| {np.abs(relative).mean():.3f}, against a mean "
                  f"|Q(s, a) - mean_a Q(s, .)| of {np.abs(q - q.mean(1, keepdims=True)).mean():.3f}")
        else:
            error = v - oracle
            relative = (v - v[rows, greedy][:, None]) - (oracle - oracle[rows, greedy][:, None])
            print(f"value error vs the oracle: mean {error.mean():+.3f}, mean |error| {np.abs(error).mean():.3f}; "
                  f"error of the advantage over the DQN's action: mean |.| {np.abs(relative).mean():.3f}")
        trusted = None
        for tau in TOLERANCES:
            keep = v[rows, greedy] >= v.max(1) - tau
            picked = v.argmax(1)
            overrides = ~keep
            better = oracle[rows, picked] > oracle[rows, greedy]
            share = better[overrides].mean() if overrides.any() else float("nan")
            if trusted is None and name != "oracle" and share >= args.trust:
                trusted = tau
            print(f"tie tolerance {tau}: overrides the DQN in {overrides.mean():.3f} of decisions; "
                  f"the oracle agrees the override is better in {share:.2f} of them")
        if name != "oracle":
            print(f"smallest tie tolerance whose overrides the oracle agrees with in >= {args.trust:.0%} of them: "
                  f"{trusted if trusted is not None else 'none of ' + str(TOLERANCES)}")


if __name__ == "__main__":
    main()
