"""Agents: a trained Q-network, alone or with a planner over a dynamics model.

``load_agent(path, planner=None | "tree" | "mcts", depth=1, dynamics=...)`` gives an :class:`Agent` any
Gymnasium loop can drive::

    env = gantree.make_env("pong")
    agent = gantree.load_agent("runs/pong-dqn/model.pt", planner="tree", dynamics="copy")
    observation, info = env.reset(seed=0)
    agent.reset()
    while True:
        observation, reward, terminated, truncated, info = env.step(agent.act(observation))
        if terminated or truncated:
            break

The agent keeps its own frame and action history: ``act(observation)`` / ``plan(observation)``
take the env's newest observation (one frame, as the env returns it), append it, decide, and
remember the action they return as the one taken. ``reset()`` starts a new episode: the first
observation after it fills the whole frame history (the Q-network's stack repeats it, as the replay
buffer's stacks do at an episode start) and the past actions are NOOP (action 0).

Without a planner, ``plan`` returns the DQN's greedy action with ``root_values`` = the Q-values.
Planners come by name from :data:`gantree.planning.registry.PLANNERS`: with ``planner="tree"``, the
:class:`~gantree.planning.tree.TreePlanner` expands every action to ``depth`` with the dynamics model and
scores leaves with the Q-network (Algorithm 1 of the paper); with ``planner="mcts"``, the
:class:`~gantree.planning.mcts.MCTSPlanner` runs ``simulations=N`` pUCT simulations to at most ``depth``
steps (``load_agent(..., planner="mcts", dynamics="oracle", env=env, simulations=64)``). Options of a
planner's own (``simulations``, ``c_puct``, ``temperature``, ...) are keyword arguments of
:func:`load_agent` and :func:`build_planner`.

:class:`AgentBatch` is N such agents deciding together, one per environment: the planner searches all
their roots in one call (playing games with them: :mod:`gantree.playing`; training: ``train-agent --envs``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoints import CheckpointError, load_checkpoint
from .devices import resolve_device
from .envs import AtariEnv, EnvSettings, check_seed
from .errors import UsageError, check_number
from .files import file_digest
from .models.dynamics import Dynamics
from .models.qnet import QNetConfig, QNetwork
from .planning.greedy import GreedyPlanner
from .planning.planner import Plan, Planner, PlannerRequest
from .planning.registry import PLANNERS, planner_entry
from .planning.rule import PLANNING_DEFAULTS, check_depth, describe_rule, planning_settings
from .shipped import resolve_model_path, shipped_path

__all__ = ["PLANNERS", "PLANNING_DEFAULTS", "Agent", "AgentBatch", "History", "build_planner", "load_agent",
           "planning_settings", "resolve_dynamics", "trained_gamma"]


class History:
    """One game's recent frames and actions, as a planner's root needs them.

    ``observe(observation)`` appends the env's newest frame (the first after ``reset`` fills the whole
    history: the Q-network's stack repeats it, as the replay buffer's stacks do at an episode start);
    ``taken(action)`` appends the action taken on it; past actions start as NOOP (action 0).
    """

    def __init__(self, frames_kept: int, actions_kept: int, frame_shape: tuple[int, ...]):
        self.frame_shape = tuple(frame_shape)
        self.frames = np.zeros((frames_kept, *self.frame_shape), np.uint8)
        """uint8 [frames_kept, ...]: the newest frames, oldest first."""
        self.actions = np.zeros(actions_kept, np.int64)
        """int64 [actions_kept]: the newest actions taken, oldest first."""
        self.started = False

    def reset(self) -> None:
        """A new episode: the next observation fills the whole frame history."""
        self.started = False
        self.actions[:] = 0

    def observe(self, observation) -> None:
        observation = np.asarray(observation)
        if observation.shape != self.frame_shape or observation.dtype != np.uint8:
            raise UsageError(f"the agent takes the env's uint8 observations {self.frame_shape}, got "
                             f"{observation.dtype} {observation.shape}")
        if not self.started:
            self.frames[:] = observation
            self.started = True
        else:
            self.frames[:-1] = self.frames[1:]
            self.frames[-1] = observation

    def taken(self, action: int) -> None:
        if len(self.actions):
            self.actions[:-1] = self.actions[1:]
            self.actions[-1] = action

    def state(self) -> dict[str, Any]:
        return {"frames": torch.from_numpy(self.frames.copy()), "actions": torch.from_numpy(self.actions.copy()),
                "started": self.started}

    def load_state(self, state: dict[str, Any]) -> None:
        self.frames[:] = state["frames"].numpy()
        self.actions[:] = state["actions"].numpy()
        self.started = bool(state["started"])


def _explores(rng: np.random.Generator, epsilon: float, num_actions: int) -> int | None:
    """With probability ``epsilon`` a uniformly random action (two draws of ``rng``), else ``None``."""
    if epsilon > 0.0 and rng.random() < epsilon:
        return int(rng.integers(num_actions))
    return None


class Agent:
    """A Q-network agent, optionally planning (see the module docstring).

    Args:
        qnet: the Q-network.
        planner: a :class:`~gantree.planning.planner.Planner` whose ``q_values`` is this net's, or ``None``
            for the greedy DQN (then ``planner`` is the registry's ``none``, the DQN alone).
        epsilon: probability that ``act`` takes a uniformly random action instead (0 by default, so
            ``act(obs) == plan(obs).action``; evaluation protocols use ~0.001).
        rng: the generator of those random actions.
        settings: the env settings the net was trained on (for checks and records), if known.
    """

    def __init__(self, qnet: QNetwork, planner: Planner | None = None, epsilon: float = 0.0,
                 rng: np.random.Generator | None = None, settings: EnvSettings | None = None):
        if not 0.0 <= check_number("epsilon", epsilon) <= 1.0:
            raise UsageError(f"epsilon must be in [0, 1], got {epsilon}")
        self.qnet = qnet
        self.planner = planner or GreedyPlanner(qnet.q_values, qnet.cfg.num_actions, qnet.cfg.history)
        self.epsilon = float(epsilon)
        self.rng = rng if rng is not None else np.random.default_rng()
        self.settings = settings
        self.num_actions = qnet.cfg.num_actions
        self.frame_shape = qnet.cfg.frame_shape
        self.history = History(max(self.planner.frames_kept, qnet.cfg.history), self.planner.actions_kept,
                               self.frame_shape)
        self.last_plan: Plan | None = None
        """The plan behind the last action ``act`` or ``plan`` returned (``None`` after a random one)."""

    def __repr__(self) -> str:
        if self.planner.model is not None:
            settings = self.planner.settings()
            what = (f"{self.planner.describe()} over {self.planner.model.name}, "
                    f"{describe_rule(settings['blend'], settings['tie_tolerance'])}")
        else:
            what = "greedy"
        game = f" {self.settings.game}" if self.settings else ""
        return f"<gantree Agent{game} {what}, epsilon {self.epsilon}>"

    @property
    def model_name(self) -> str:
        """``none`` without a planner, else the planner model's name (``copy``, ``oracle``, ``gan``...)."""
        return self.planner.model.name if self.planner.model is not None else "none"

    def reset(self) -> None:
        """Start a new episode: the next observation fills the whole frame history."""
        self.history.reset()

    def plan(self, observation) -> Plan:
        """Append ``observation``, search (or take the greedy action), record the plan's action."""
        self.history.observe(observation)
        plan = self.planner.plan(self.history.frames, self.history.actions)
        self.history.taken(plan.action)
        self.last_plan = plan
        return plan

    def act(self, observation) -> int:
        """The action for the env's newest ``observation``: ``plan(observation).action``, or with
        probability ``epsilon`` a uniformly random action (then no search is run)."""
        action = _explores(self.rng, self.epsilon, self.num_actions)
        if action is None:
            return self.plan(observation).action
        self.history.observe(observation)
        self.history.taken(action)
        self.last_plan = None
        return action

    # --- state (for exact resume of training) -------------------------------------------------
    def state(self) -> dict[str, Any]:
        return self.history.state()

    def load_state(self, state: dict[str, Any]) -> None:
        self.history.load_state(state)


class AgentBatch:
    """N agents sharing one Q-network that decide together, one per environment: ``act(observations)``
    plans every root that does not explore in ONE planner call (a learned model expands the trees of all
    of them at once: one model call per depth). A planner over a live emulator (``max_roots`` 1: the
    oracle) plans one root: give one planner per environment then.

    Each agent keeps its own history and its own generator of random actions, drawn as
    :class:`Agent` draws them, so agent ``i`` with ``rngs[i]`` decides as an :class:`Agent` with that
    generator would (up to the float rounding batch sizes bring to a network).

    Args:
        agent: the agent whose Q-network, planner, settings and epsilon all N share.
        count: N, the environments.
        planners: one planner per environment (each over its own emulator) instead of ``agent.planner``.
        rngs: the N generators of random actions (default: N drawn from ``agent.rng``).
    """

    def __init__(self, agent: Agent, count: int, planners: list[Planner] | None = None,
                 rngs: list[np.random.Generator] | None = None):
        if count < 1:
            raise UsageError(f"an agent batch needs at least one environment, got {count}")
        shared_roots = getattr(agent.planner.model, "max_roots", None)
        if planners is None and count > 1 and shared_roots is not None and shared_roots < count:
            raise UsageError(f"the {agent.model_name} model plans {shared_roots} root(s) at a time: give one "
                             f"planner per environment for {count} environments")
        if planners is not None and len(planners) != count:
            raise UsageError(f"{len(planners)} planners for {count} environments")
        if rngs is not None and len(rngs) != count:
            raise UsageError(f"{len(rngs)} generators for {count} environments")
        self.agent = agent
        self.count = int(count)
        self.planners = planners
        self.epsilon = agent.epsilon
        self.rngs = list(rngs) if rngs is not None else [np.random.default_rng([int(agent.rng.integers(2**31)), i])
                                                         for i in range(count)]
        """Generator i draws agent i's random actions (replace them to make decisions reproducible)."""
        kept = agent.history.frames.shape[0], agent.history.actions.shape[0]
        self.histories = [History(*kept, agent.frame_shape) for _ in range(count)]
        self.last_plans: list[Plan | None] = [None] * count
        """The plan behind each agent's last action (``None`` after a random one)."""

    @property
    def planner(self) -> Planner:
        return self.agent.planner

    def reset(self, index: int) -> None:
        """Agent ``index`` starts a new episode."""
        self.histories[index].reset()

    def act(self, observations, indices: list[int] | None = None) -> list[int]:
        """The actions of agents ``indices`` (default: all, in order) for their envs' newest observations
        (one per index): random ones with probability ``epsilon`` each, the others planned together."""
        indices = list(range(self.count)) if indices is None else list(indices)
        if len(observations) != len(indices):
            raise UsageError(f"{len(observations)} observations for {len(indices)} agents")
        actions: dict[int, int] = {}
        planned = []
        for index, observation in zip(indices, observations, strict=True):
            self.histories[index].observe(observation)
            action = _explores(self.rngs[index], self.epsilon, self.agent.num_actions)
            if action is None:
                planned.append(index)
            else:
                actions[index] = action
                self.last_plans[index] = None
        for index, plan in zip(planned, self._plan(planned), strict=True):
            actions[index] = plan.action
            self.last_plans[index] = plan
        for index in indices:
            self.histories[index].taken(actions[index])
        return [actions[index] for index in indices]

    def _plan(self, indices: list[int]) -> list[Plan]:
        if not indices:
            return []
        if self.planners is not None:  # one emulator per planner: one root each
            return [self.planners[i].plan(self.histories[i].frames, self.histories[i].actions) for i in indices]
        frames = np.stack([self.histories[i].frames for i in indices])
        actions = np.stack([self.histories[i].actions for i in indices])
        return self.planner.plan_batch(frames, actions)

    def state(self) -> list[dict[str, Any]]:
        return [history.state() for history in self.histories]

    def load_state(self, states: list[dict[str, Any]]) -> None:
        if len(states) != self.count:
            raise UsageError(f"{len(states)} saved agent histories for {self.count} environments")
        for history, state in zip(self.histories, states, strict=True):
            history.load_state(state)


# ---------------------------------------------------------------------------------------------
# Building planners and loading agents
# ---------------------------------------------------------------------------------------------


def _check_env(env, qnet_cfg: QNetConfig, game: str | None, what: str) -> None:
    if not isinstance(env, AtariEnv):
        raise UsageError(f"{what} needs a gantree AtariEnv (gantree.make_env), got {type(env).__name__}")
    s = env.settings
    if tuple(s.frame_shape) != tuple(qnet_cfg.frame_shape) or s.num_actions != qnet_cfg.num_actions:
        raise UsageError(f"{what}: the env gives frames {s.frame_shape} with {s.num_actions} actions, the agent "
                         f"takes frames {qnet_cfg.frame_shape} with {qnet_cfg.num_actions} actions")
    if game is not None and s.game != game:
        raise UsageError(f"{what}: the env plays {s.game}, the agent was trained on {game}")


def check_value_reader(dynamics, agent_file: str | Path) -> None:
    """A model's value reader holds the values of the agent it was distilled from: planning with another
    agent (checked by the agent file's digest) is refused."""
    info = getattr(dynamics, "value_reader_info", None)
    if getattr(dynamics, "value_reader", None) is None or not info:
        return
    if file_digest(agent_file) != info.get("agent_sha1"):
        raise UsageError(f"the {getattr(dynamics, 'name', 'model')} model's value reader was distilled from "
                         f"{info.get('agent')} (sha1 {info.get('agent_sha1')}), not from {agent_file}: plan with "
                         "that agent, or over the model without a reader")


def resolve_dynamics(dynamics, env=None, qnet_cfg: QNetConfig | None = None, game: str | None = None,
                     planner: str = "tree", device: str | torch.device = "cpu"):
    """``"copy"``, ``"oracle"`` (on ``env``), a checkpoint path or shipped model name (loaded on
    ``device``), or a Dynamics / TreeModel object -> the model of planner ``planner``, checked against
    the agent's frames, actions and game."""
    from .models.dynamics import copy_dynamics

    if dynamics is None:
        raise UsageError(f"planner {planner!r} needs dynamics: 'copy', 'oracle' (with env=), a dynamics checkpoint "
                         "path, or a Dynamics object")
    if isinstance(dynamics, str | Path):
        name = str(dynamics)
        if name == "copy":
            model = copy_dynamics()
        elif name == "oracle":
            if env is None:
                raise UsageError("dynamics 'oracle' plans on the live emulator: pass the env the agent plays in "
                                 "(load_agent(..., env=env))")
            from .planning.oracle import oracle_dynamics

            if qnet_cfg is not None:
                _check_env(env, qnet_cfg, game, "dynamics 'oracle'")
            model = oracle_dynamics(env)
        elif Path(name).exists() or shipped_path(name, "dynamics") is not None:
            from .models.learned import load_dynamics

            model = load_dynamics(name, device=device)
        else:
            raise UsageError(f"unknown dynamics {name!r}: not 'copy', 'oracle', an existing checkpoint path or a "
                             "shipped model (pong/gan, breakout/planning, ...)")
    else:
        model = dynamics
        if not (isinstance(model, Dynamics) or all(hasattr(model, n) for n in ("root", "expand", "keys"))):
            raise UsageError(f"dynamics {type(model).__name__} is neither a Dynamics (history, action_history, "
                             "step) nor a TreeModel")
    name = getattr(model, "name", type(model).__name__)
    model_game = getattr(model, "game", None)  # checked first: another game's model differs in everything else too
    if game is not None and model_game is not None and model_game != game:
        raise UsageError(f"the {name} dynamics was trained on {model_game}, the agent on {game}")
    if qnet_cfg is not None:
        shape = getattr(model, "frame_shape", None)
        if shape is not None and tuple(shape) != tuple(qnet_cfg.frame_shape):
            raise UsageError(f"the {name} dynamics works on frames {tuple(shape)}, the agent on frames "
                             f"{tuple(qnet_cfg.frame_shape)}")
        actions = getattr(model, "num_actions", None)
        if actions is not None and actions != qnet_cfg.num_actions:
            raise UsageError(f"the {name} dynamics has {actions} actions, the agent {qnet_cfg.num_actions}")
    return model


def build_planner(qnet: QNetwork, planner: str | None, depth: int | None = None, dynamics=None, env=None,
                  game: str | None = None, gamma: float = 0.99, tie_tolerance: float | None = None,
                  blend: float | None = None, **options) -> Planner:
    """The planner named ``planner`` (``None``/``"none"``: the DQN alone; a name of
    :data:`~gantree.planning.registry.PLANNERS`) over ``dynamics`` for ``qnet``. Depth, tie tolerance and
    blend left ``None`` come from the model's checkpoint or :data:`PLANNING_DEFAULTS` (MCTS: depth from
    its own default); ``options`` are the planner's own (``simulations=64``), ``None`` ones left out."""
    entry = planner_entry(planner)
    if depth is not None:
        check_depth(depth)
    model = None
    if entry.needs_model:
        model = resolve_dynamics(dynamics, env, qnet.cfg, game, planner)
    elif dynamics is not None:
        raise UsageError(f"dynamics {dynamics!r} given without a planner: pass planner='tree' or 'mcts'")
    options = {k: v for k, v in options.items() if v is not None}
    for name in entry.model_options:  # options naming further models: resolved and checked as dynamics is
        if name in options:
            if isinstance(options[name], str | Path) or not options[name]:
                raise UsageError(f"planner {planner!r}: {name} must be a list of one or more models")
            options[name] = [resolve_dynamics(m, env, qnet.cfg, game, planner) for m in options[name]]
    request = PlannerRequest(qnet.q_values, qnet.cfg.num_actions, qnet.cfg.history, model, depth, tie_tolerance,
                             blend, gamma, options)
    return entry.build(request)


def qnet_from_state(state: dict[str, Any], path: Path | str = "checkpoint") -> QNetwork:
    try:
        qnet = QNetwork(QNetConfig(**state["qnet"]["config"]))
        qnet.load_state_dict(state["weights"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: mismatched or incomplete agent checkpoint "
                              f"({str(error).splitlines()[0][:200]})") from None
    return qnet.eval()


def trained_gamma(state: dict[str, Any], default: float = 0.99) -> float:
    """The discount an agent checkpoint was trained with (its train config's ``gamma``), else ``default``."""
    try:
        gamma = json.loads(state["train_config"])["gamma"]
    except (KeyError, TypeError, ValueError):
        return default
    # gamma 0 trains a one-step agent, but a planner's discount must be positive: such an agent plans at default.
    return float(gamma) if isinstance(gamma, int | float) and 0.0 < gamma <= 1.0 else default


def load_agent(path: str | Path, planner: str | None = None, depth: int | None = None, dynamics=None, env=None,
               epsilon: float = 0.0, seed: int | None = None, tie_tolerance: float | None = None,
               blend: float | None = None, device: str | torch.device = "auto", gamma: float | None = None,
               **options) -> Agent:
    """An :class:`Agent` from an agent checkpoint (a run folder, its ``model.pt`` or a ``ckpt-*.pt``).

    Args:
        planner: ``None`` (greedy DQN), ``"tree"``, ``"mcts"`` (any name of ``gantree.planning.PLANNERS``).
        depth: tree depth d >= 1 (default: the dynamics checkpoint's planning default, else 1); MCTS's
            maximum depth (default: ``MCTSConfig.max_depth``).
        dynamics: with a planner: ``"copy"`` (copy-last-frame), ``"oracle"`` (the live
            emulator of ``env``), a dynamics checkpoint path, or any Dynamics / TreeModel object.
        env: the env the agent will play in; required for the oracle, and checked against the
            agent (game, frame shape, actions) whenever given.
        epsilon: probability of a random action in ``act``.
        seed: seeds the generator of those random actions.
        tie_tolerance: tau, root scores within this of the best are ties, which go to the DQN's greedy
            action (default: the checkpoint's, else :data:`~gantree.planning.rule.DEFAULT_TIE_TOLERANCE`; 0 is the paper's strict argmax).
        blend: w, the weight of the tree's values against the DQN's own Q in each first action's score
            (default: the checkpoint's, else 1, the tree alone; see ``TreeSearchConfig.blend``).
        device: where the Q-network and a learned model loaded from a path run: ``auto`` (a CUDA GPU when
            present, else the CPU), ``cpu`` or ``cuda``.
        gamma: the planner's discount per agent step (default: the one the agent was trained with, from its
            checkpoint's train config; 0.99 where it records none): it weighs path rewards and the gamma^d of
            the leaves, so a decision rule fitted for this agent is applied at the discount it was fitted at.
        options: the planner's own, e.g. ``simulations=64`` for MCTS (see ``MCTSConfig``).
    """
    if "game" in options:  # build_planner's own argument, filled in from the checkpoint
        raise UsageError("load_agent takes the game from the agent checkpoint; pass env=... to check it against one")
    device = resolve_device(device)
    path = resolve_model_path(path, "agent")
    if path.is_dir():
        path = path / "model.pt"
    state = load_checkpoint(path, kind="agent")
    qnet = qnet_from_state(state, path).to(device)
    settings = None
    if "env" in state:
        env_state = dict(state["env"])
        env_state["action_meanings"] = tuple(env_state["action_meanings"])
        settings = EnvSettings(**env_state)
    game = settings.game if settings else None
    if env is not None:
        _check_env(env, qnet.cfg, game, "load_agent")
    entry = planner_entry(planner)
    if entry.needs_model:  # a checkpoint is loaded on the agent's device
        dynamics = resolve_dynamics(dynamics, env, qnet.cfg, game, planner, device=device)
        check_value_reader(dynamics, path)
    for name in entry.model_options:  # further models (a consensus' members): on the agent's device too
        if isinstance(options.get(name), list | tuple) and options[name]:
            options[name] = [resolve_dynamics(m, env, qnet.cfg, game, planner, device=device) for m in options[name]]
            for member in options[name]:
                check_value_reader(member, path)
    if gamma is not None and not entry.needs_model:
        raise UsageError("the DQN alone (planner none) plans nothing to discount: gamma is a planner's option")
    if gamma is None:
        gamma = trained_gamma(state)
    search = build_planner(qnet, planner, depth, dynamics, env, game, gamma=gamma, tie_tolerance=tie_tolerance,
                           blend=blend, **options)
    rng = np.random.default_rng(None if seed is None else check_seed(seed))
    return Agent(qnet, search, epsilon=epsilon, rng=rng, settings=settings)
