"""Does a dynamics model predict Breakout's ball launch? (Why a tree over it never presses FIRE.)

For a few game starts (ball not yet in play), compares the emulator's next frame after FIRE with
the model's: where the real ball appears, what the model puts there, and how far the model's
FIRE prediction differs from its NOOP prediction anywhere in the frame. The launch column changes
from game to game (hidden emulator state), so a deterministic model cannot know where the ball
will be; its mean prediction is a faint smear, and the Q-network sees no ball either way.

    python scripts/breakout_launch.py [--dynamics pretrained/breakout/gan.pt] [--agent pretrained/breakout/dqn.pt]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import gantree
from gantree.envs import AtariEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dynamics", default="pretrained/breakout/gan.pt")
    parser.add_argument("--agent", default="pretrained/breakout/dqn.pt", help="gives the env settings")
    parser.add_argument("--starts", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = AtariEnv(gantree.load_agent(args.agent).settings)
    meanings = env.settings.action_meanings
    fire, noop = meanings.index("FIRE"), meanings.index("NOOP")
    model = gantree.load_dynamics(args.dynamics)
    for start in range(args.starts):
        observation, _ = env.reset(seed=start)
        for _ in range(3 * start):  # vary the hidden state a little
            observation, *_ = env.step(noop)
        snapshot = env.clone_state()
        after_fire, *_ = env.step(fire)
        env.restore_state(snapshot)
        history = torch.from_numpy(np.stack([observation] * model.history))[None].repeat(2, 1, 1, 1)
        actions = torch.tensor([[noop] * (model.action_history - 1) + [noop],
                                [noop] * (model.action_history - 1) + [fire]])
        predicted = model.step(history, actions).next_frame.numpy().astype(int)
        ball = np.argwhere(after_fire != observation)
        columns = sorted({int(c) for c in ball[:, 1]})
        print(f"start {start}: real ball at row {int(ball[:, 0].min())}, columns {columns[0]}-{columns[-1]} "
              f"(true gray {after_fire[tuple(ball.T)].max()}); the model puts gray {predicted[1][tuple(ball.T)].max()} "
              f"there; its FIRE and NOOP predictions differ by at most {np.abs(predicted[1] - predicted[0]).max()} "
              "gray levels anywhere")


if __name__ == "__main__":
    main()
