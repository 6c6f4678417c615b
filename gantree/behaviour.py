"""Behaviour policies of ``gantree collect``: uniformly random, or a trained agent's epsilon-greedy play.

Above :mod:`gantree.agents` in the package's layers (collection itself, :mod:`gantree.data.collect`, knows
only the :class:`~gantree.data.collect.Policy` protocol), so the data layer never imports an agent.
"""

from __future__ import annotations

import multiprocessing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .data.collect import Policy, RandomPolicy
from .envs import EnvSettings
from .errors import UsageError
from .shipped import model_file_digest


@dataclass
class AgentPolicy:
    """A trained agent's epsilon-greedy actions: data from the states an agent visits (the seed
    paper trained its GAN on the DQN's own experience; random play in Pong rarely returns the ball).

    Each episode the agent takes, with probability ``epsilon`` per step, a uniformly random action
    from the episode's generator, else its greedy action (or its tree plan, if it was loaded with
    one: not here), so the dataset is a function of (agent, epsilon, seed) like a random one. The
    agent is loaded lazily in each worker process (one thread: workers run side by side).
    """

    agent: str
    """Agent checkpoint: a run folder, its model.pt or a ckpt-*.pt."""
    epsilon: float
    """Probability of a random action at each agent step."""
    _agent: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if not 0.0 <= self.epsilon <= 1.0:
            raise UsageError(f"--epsilon must be in [0, 1], got {self.epsilon}")

    def __getstate__(self):
        return {"agent": self.agent, "epsilon": self.epsilon, "_agent": None}

    def describe(self) -> dict[str, Any]:
        # The checkpoint's digest is what a resume matches: the same agent by another path string is accepted,
        # another agent retrained at the same path refused.
        return {"name": "agent", "agent": self.agent, "epsilon": self.epsilon,
                "agent_sha1": model_file_digest(self.agent, "agent")}

    def load(self):
        if self._agent is None:
            import torch  # here, not above: a random collection starts without loading torch

            from .agents import load_agent

            if multiprocessing.parent_process() is not None:  # a worker: one thread, workers run side by side
                torch.set_num_threads(1)
            self._agent = load_agent(self.agent, epsilon=self.epsilon)
        return self._agent

    def check(self, settings: EnvSettings) -> None:
        """Refuse an agent trained on another game, frame size or action set than ``settings``."""
        agent = self.load()
        if agent.settings is not None and agent.settings.game != settings.game:
            raise UsageError(f"--agent {self.agent} plays {agent.settings.game}, the collection {settings.game}")
        if tuple(agent.frame_shape) != tuple(settings.frame_shape) or agent.num_actions != settings.num_actions:
            raise UsageError(f"--agent {self.agent} takes frames {agent.frame_shape} with {agent.num_actions} actions; "
                             f"the collection makes frames {settings.frame_shape} with {settings.num_actions}")

    def reset(self, rng: np.random.Generator) -> None:
        agent = self.load()
        agent.reset()
        agent.rng = rng  # the episode's generator draws the agent's random actions

    def act(self, observation: np.ndarray, rng: np.random.Generator) -> int:
        return self.load().act(observation)


def make_policy(name: str, settings: EnvSettings, agent: str | Path | None = None, epsilon: float = 0.1) -> Policy:
    """The behaviour policy ``name`` (``random`` or ``agent``) for ``settings``, checked."""
    if name == "random":
        if agent is not None:
            raise UsageError("--agent is only for --policy agent")
        return RandomPolicy(settings.num_actions)
    if name == "agent":
        if agent is None:
            raise UsageError("--policy agent needs --agent CHECKPOINT (a trained agent run or model.pt)")
        policy = AgentPolicy(str(agent), float(epsilon))
        policy.check(settings)
        return policy
    raise UsageError(f"unknown policy {name!r}; choose random or agent")
