"""The emulator oracle: the planner's tree expanded with the real game, not a learned model.

``OracleDynamics(env)`` plans on the live :class:`~gantree.envs.AtariEnv` the agent is playing.
Its tree nodes carry emulator snapshots (``env.clone_state()``) instead of predicted frames, and
expanding a node restores its snapshot and steps: the true next frame, the true raw reward and
the true game-over flag. The stepping is done on a private twin emulator (same settings), and
the live env is only ever snapshotted, so planning cannot change the game being played.

A snapshot holds the emulator, the env's RNG (sticky actions, no-ops) and the last applied action
(``AtariEnv`` applies sticky actions itself for this reason), so under both protocols an oracle
child is exactly what the live env would show after that action. The twin keeps planning from
ever stepping the live env at all.

It is an upper bound for what a learned model can give the planner, never a learned model: its
name is ``oracle`` and it has no ``step(frames, actions)``, so it cannot stand in for a
:class:`~gantree.models.dynamics.Dynamics` anywhere else.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from ..envs import AtariEnv
from ..errors import UsageError
from .tree import Expansion, Nodes, history_keys


class OracleDynamics:
    """The live env's emulator as a :class:`~gantree.planning.tree.TreeModel` (name ``oracle``)."""

    name = "oracle"
    history = 1
    """The emulator state holds all the past the game needs."""
    action_history = 0
    max_roots = 1
    """One live emulator is one root: planners plan one decision at a time over it."""

    def __init__(self, env: AtariEnv):
        if not isinstance(env, AtariEnv):
            raise UsageError(f"the oracle needs a gantree AtariEnv (make_env), got {type(env).__name__}")
        self.env = env
        self._twin = AtariEnv(env.settings, render_mode=None)  # it never renders: its snapshots skip the screen
        self.num_actions = env.settings.num_actions
        self.frame_shape = env.settings.frame_shape

    def __repr__(self) -> str:
        return f"OracleDynamics({self.env})"

    def root(self, frames: torch.Tensor, actions: torch.Tensor) -> Nodes:
        observation = self.env.observation
        if observation is None:
            raise UsageError("the oracle's env has not been reset: call env.reset() first")
        if not np.array_equal(frames[-1].cpu().numpy(), observation):
            raise UsageError(
                "the last frame of the history is not the live env's current observation: the oracle "
                "plans from the env's own state, so the history must end with the env's last observation"
            )
        return Nodes(frames[None], actions[None], [self.env.clone_state()])

    def expand(self, nodes: Nodes, actions: torch.Tensor) -> Expansion:
        twin = self._twin
        frames, rewards, dones, states = [], [], [], []
        for state, action in zip(nodes.states, actions.tolist(), strict=True):
            twin.restore_state(state)
            observation, reward, terminated, _, _ = twin.step(action)
            frames.append(observation)
            rewards.append(reward)
            dones.append(terminated)  # game over only: the time limit is not a game state
            states.append(twin.clone_state())
        next_frames = torch.from_numpy(np.stack(frames))
        return Expansion(
            nodes.extend(next_frames, actions, states),
            torch.tensor(rewards, dtype=torch.float32),
            torch.tensor(dones, dtype=torch.bool),
        )

    def keys(self, nodes: Nodes) -> list[bytes]:
        return history_keys(nodes, [_state_digest(state) for state in nodes.states])


def _state_digest(state: tuple) -> bytes:
    """A digest of everything in an env snapshot that can change what the next step gives."""
    ale_state, steps, _, raw, rng_state, last_action = state
    digest = hashlib.blake2b(ale_state.serialize(), digest_size=16)
    digest.update(f"{steps} {last_action}".encode())
    for buffer in raw:
        digest.update(buffer.tobytes())
    digest.update(repr(rng_state).encode())
    return digest.digest()


def oracle_dynamics(env: AtariEnv) -> OracleDynamics:
    """The emulator of a live env as the planner's model (``oracle``)."""
    return OracleDynamics(env)
