"""Agent steps/s of gantree's DQN training on Pong, and of Stable-Baselines3's DQN when installed.

Both: Nature DQN on 4x84x84 frames, batch 32, a gradient step every 4 agent steps, Adam, the same
learning-starts and buffer size, in the same run. SB3 is a benchmark-only dependency
(`pip install stable-baselines3`); without it only gantree's rate is printed.

Also the parts of gantree's loop on their own, to say what rate is possible at all: ms per gradient
step (batch 32, from a filled buffer, no env) and ms per acting step (env step + Q-network forward +
replay add, no learning). One gradient step per 4 agent steps, so the loop can run at most at
1 / (act + grad / 4) agent steps/s done one after the other, and at 1 / max(act, grad / 4) with acting
and learning perfectly overlapped on separate cores. And the FLOPs of one gradient step (counted by
torch.utils.flop_counter) against a bf16 matrix product measured in the same run: how fast a
gradient step could be at that roofline, and so what any rate needs.

    python benchmarks/dqn.py [--agent-steps 6000] [--learning-starts 1000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from model import flops, matmul_roofline  # benchmarks/model.py: the same roofline and FLOP count


def gantree_rate(agent_steps: int, learning_starts: int, bf16: bool) -> float:
    from gantree.training.dqn import TrainAgentConfig, train_agent

    with tempfile.TemporaryDirectory() as folder:
        cfg = TrainAgentConfig(out=Path(folder) / "run", game="pong", agent_steps=agent_steps,
                               learning_starts_agent_steps=learning_starts, buffer_agent_steps=agent_steps,
                               train_every_agent_steps=4, batch_size=32, eval_episodes=0, noop_max=0,
                               bf16=bf16, progress=False, tensorboard=False)
        started = time.perf_counter()
        train_agent(cfg)
        return agent_steps / (time.perf_counter() - started)


def gantree_parts(bf16: bool, steps: int = 2000, gradient_steps: int = 300) -> tuple[float, float, int]:
    """(ms per acting step, ms per gradient step, FLOPs per gradient step) of gantree's DQN trainer
    on Pong, measured apart."""
    from gantree.training.dqn import DQNTrainer, TrainAgentConfig

    with tempfile.TemporaryDirectory() as folder:
        cfg = TrainAgentConfig(out=Path(folder) / "run", game="pong", agent_steps=10**9,
                               learning_starts_agent_steps=10**9, buffer_agent_steps=steps + 10, batch_size=32,
                               eval_episodes=0, noop_max=0, bf16=bf16, progress=False, tensorboard=False,
                               epsilon_start=0.0, epsilon_end=0.0)  # greedy: every step runs the Q-network
        trainer = DQNTrainer(cfg)
        trainer.start()
        for _ in range(100):  # warm-up
            trainer.agent_step()
        started = time.perf_counter()
        for _ in range(steps):
            trainer.agent_step()
        act_ms = (time.perf_counter() - started) / steps * 1e3
        for _ in range(10):
            trainer.train_step()
        started = time.perf_counter()
        for _ in range(gradient_steps):
            trainer.train_step()
        grad_ms = (time.perf_counter() - started) / gradient_steps * 1e3
        return act_ms, grad_ms, flops(trainer.train_step)


def sb3_rate(agent_steps: int, learning_starts: int) -> float | None:
    try:
        import ale_py
        import gymnasium as gym
        from stable_baselines3 import DQN
        from stable_baselines3.common.atari_wrappers import AtariWrapper
        from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack
    except ImportError:
        return None
    gym.register_envs(ale_py)

    def make():
        env = gym.make("ALE/Pong-v5", frameskip=1, repeat_action_probability=0.0)
        return AtariWrapper(env, frame_skip=4, noop_max=0, terminal_on_life_loss=False)

    env = VecFrameStack(DummyVecEnv([make]), 4)
    model = DQN("CnnPolicy", env, buffer_size=agent_steps, learning_starts=learning_starts, batch_size=32,
                train_freq=4, gradient_steps=1, optimize_memory_usage=False, verbose=0, seed=0, device="cpu")
    started = time.perf_counter()
    model.learn(agent_steps)
    return agent_steps / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent-steps", type=int, default=6000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    args = parser.parse_args()
    import torch

    print(f"{args.agent_steps} agent steps of Pong, learning from agent step {args.learning_starts}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    ours_fp32 = gantree_rate(args.agent_steps, args.learning_starts, bf16=False)
    ours_bf16 = gantree_rate(args.agent_steps, args.learning_starts, bf16=True)
    print(f"gantree DQN fp32: {ours_fp32:6.0f} agent steps/s")
    print(f"gantree DQN bf16: {ours_bf16:6.0f} agent steps/s")
    theirs = sb3_rate(args.agent_steps, args.learning_starts)
    if theirs is None:
        print("stable-baselines3 not installed: pip install stable-baselines3 to measure it in the same run")
    else:
        print(f"SB3 DQN (fp32):   {theirs:6.0f} agent steps/s")
        print(f"ratio gantree bf16 / SB3: {ours_bf16 / theirs:.2f}x (target >= 5)")
    act_ms, grad_ms, grad_flops = gantree_parts(bf16=True)
    serial, overlapped = 1e3 / (act_ms + grad_ms / 4), 1e3 / max(act_ms, grad_ms / 4)
    print(f"gantree bf16 parts: {act_ms:.2f} ms per acting step, {grad_ms:.2f} ms per gradient step "
          f"(1 per 4 agent steps)")
    print(f"  at most {serial:.0f} agent steps/s one after the other, {overlapped:.0f} with acting and "
          f"learning perfectly overlapped")
    roofline = matmul_roofline(20)
    achieved = grad_flops / (grad_ms / 1e3) / 1e9
    peak_ms = grad_flops / (roofline * 1e9) * 1e3
    print(f"  a gradient step is {grad_flops / 1e9:.2f} GFLOP: {achieved:.0f} GFLOP/s = {100 * achieved / roofline:.0f}% of "
          f"the bf16 matmul roofline measured now ({roofline:.0f} GFLOP/s, {torch.get_num_threads()} threads); "
          f"at the roofline it would take {peak_ms:.2f} ms")
    print(f"  with gradient steps at the roofline: at most {1e3 / (act_ms + peak_ms / 4):.0f} agent steps/s one "
          f"after the other; overlapped, learning on one core (half the roofline), at most "
          f"{1e3 / max(act_ms, 2 * peak_ms / 4):.0f}")
    if theirs is not None:
        target = 5 * theirs
        print(f"  5x SB3 = {target:.0f} agent steps/s: "
              f"{'within' if overlapped >= target else 'beyond'} the overlapped bound of these parts; it needs "
              f"acting <= {1e3 / target:.2f} ms per step on one core and a gradient step <= {4e3 / target:.1f} ms on the "
              f"other, {100 * grad_flops / (4 / target) / (roofline / 2 * 1e9):.0f}% of one core's share of the roofline")


if __name__ == "__main__":
    main()
