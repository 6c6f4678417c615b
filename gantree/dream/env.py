"""A learned model as a Gymnasium env: the dream.

``dream_env(model)`` is an env whose observations are the model's own predictions: each ``step(action)``
feeds the last ``model.history`` frames and ``model.action_history`` actions (the new one last, the time
convention of :mod:`gantree.models.dynamics`) to ``model.step``, and its predicted next frame becomes the
observation. The reward and the game over are the model's reward head's where it has one (the sign of
the reward, and a predicted game over ends the episode); without one the reward is 0 and the dream never
ends by itself. Either way an episode is truncated after ``max_episode_steps`` agent steps.

Where a dream starts (``start``):

- ``None`` (default): a fresh real game. Each ``reset(seed=...)`` resets the real emulator
  (:func:`gantree.make_env` with the model's game and frame size) and plays ``history - 1`` NOOP agent
  steps, so the model starts from a real history of real frames and the actions that made them.
- a :class:`~gantree.data.episodes.Dataset` (or a dataset folder): a frame history of a recorded
  episode (:func:`start_from_dataset`; by default its first test-split episode, or its first episode
  where it has no test split, at its first full history).
- a live :class:`~gantree.envs.AtariEnv`: a snapshot of its current state (:func:`start_from_snapshot`;
  the env itself is left as it was).
- a :class:`DreamStart`: any frame and action history.

Every ``reset`` of a fixed start (all but ``None``) returns to the same history. The model, the start and
the seed fix the whole episode: the same seed and actions give the same observations.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ..envs import PROTOCOLS, AtariEnv, check_seed, make_env, resolve_game
from ..errors import GantreeError, UsageError
from ..games import FULL_ACTION_SET
from ..models.dynamics import Dynamics

NOOP = 0
"""The action index of NOOP in every game's action set (ALE lists it first)."""

MAX_EPISODE_STEPS = PROTOCOLS["paper"].max_episode_steps
"""Default episode cap of a dream, in agent steps: the real game's (27,000 = 108k frames)."""


@dataclass(frozen=True)
class DreamStart:
    """A history for a dream to start from.

    A model with history i and action history j takes the last i frames and the last j - 1 actions; a
    shorter history is padded as an agent's is at an episode start: the oldest frame repeated, NOOPs."""

    frames: np.ndarray
    """uint8 [n, *frame_shape], oldest first; the dream's first observation is ``frames[-1]``."""
    actions: np.ndarray
    """int64 [m]: the actions taken before the last frame, oldest first (``actions[-1]`` led to ``frames[-1]``)."""
    description: str = field(default="", compare=False)
    """Where the history is from, in words (e.g. the dataset episode and its frames), or empty."""

    def __post_init__(self):
        frames, actions = np.asarray(self.frames), np.asarray(self.actions)
        if frames.dtype != np.uint8 or frames.ndim not in (3, 4) or len(frames) == 0:
            raise UsageError(f"a dream start's frames must be uint8 [n >= 1, H, W] or [n, C, H, W], "
                             f"got {frames.dtype} {frames.shape}")
        if actions.ndim != 1 or (actions.size and actions.dtype.kind not in "iu"):
            raise UsageError(f"a dream start's actions must be integers [m], got {actions.dtype} {actions.shape}")
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "actions", actions.astype(np.int64))

    def history(self, frames: int, actions: int) -> tuple[np.ndarray, np.ndarray]:
        """The last ``frames`` frames and last ``actions`` actions, padded (see the class docstring)."""
        stack = self.frames[-frames:]
        if len(stack) < frames:
            stack = np.concatenate([np.repeat(stack[:1], frames - len(stack), axis=0), stack])
        past = self.actions[max(0, len(self.actions) - actions):] if actions else self.actions[:0]
        past = np.concatenate([np.full(actions - len(past), NOOP, np.int64), past])
        return stack.copy(), past


def context_frames(model: Dynamics) -> int:
    """The frames a dream start of ``model`` needs: its history i, or j where its action history is longer
    (a start of n frames holds the n - 1 actions between them, and the model takes j - 1 past actions)."""
    return max(model.history, model.action_history, 1)


def start_from_env(env: AtariEnv, history: int, policy=None) -> DreamStart:
    """Play ``history - 1`` agent steps of ``env`` from where it is (NOOPs, or ``policy(observation)``'s
    actions) and return those frames, the env's current observation first, as a start. ``env`` is left
    after them, where the dream begins (so a real game can go on beside the dream)."""
    if not isinstance(env, AtariEnv) or env.observation is None:
        raise UsageError("a dream starts from a gantree AtariEnv (gantree.make_env) that has been reset")
    frames, actions = [env.observation.copy()], []
    for _ in range(history - 1):
        action = NOOP if policy is None else int(policy(frames[-1]))
        observation, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            raise UsageError(f"the real game ended within the {history} frames a dream starts from")
        frames.append(observation.copy())
        actions.append(action)
    return DreamStart(np.stack(frames), np.asarray(actions, np.int64))


def real_game(model, game: str, protocol: str = "paper", noop_max: int = 0,
              action_meanings: tuple[str, ...] | None = None, num_actions: int | None = None,
              who: str = "the model") -> AtariEnv:
    """The real ``game`` to play beside a dream of ``model``: at the model's frame size, with the action set
    whose indices the model (or agent) was trained on, so that an action index presses the same buttons in
    both. ``action_meanings``: that set's names where recorded (a dynamics checkpoint's dataset, an agent's
    env settings); the full 18-action set or, by default, the game's minimal set. ``num_actions`` (default
    the model's): the action count ``who`` takes; another count than the set's is a one-line UsageError."""
    shape = getattr(model, "frame_shape", None)
    full = action_meanings is not None and tuple(action_meanings) == FULL_ACTION_SET
    real = make_env(game, protocol, frame_size=shape[-2:] if shape else 84,
                    grayscale=shape is None or len(shape) == 2, full_action_space=full, noop_max=noop_max)
    names = real.settings.action_meanings
    if action_meanings is not None and tuple(action_meanings) != names:
        raise UsageError(f"{who} was trained on the actions {list(action_meanings)}: neither {real.settings.game}'s "
                         f"minimal set {list(names)} nor the full 18")
    if num_actions is None:
        num_actions = getattr(model, "num_actions", None)
    if num_actions is not None and num_actions != len(names):
        kind = "full" if full else "minimal"
        raise UsageError(f"{who} takes {num_actions} actions, {real.settings.game}'s {kind} action set has "
                         f"{len(names)}: its action indices would press other buttons")
    return real


def start_from_snapshot(env: AtariEnv, history: int, state: tuple | None = None) -> DreamStart:
    """A start from a live env's snapshot (``state`` from ``env.clone_state()``; default: its state now):
    :func:`start_from_env` played on it, then ``env`` is restored to the state it was in."""
    if not isinstance(env, AtariEnv) or env.observation is None:
        raise UsageError("a dream starts from a gantree AtariEnv (gantree.make_env) that has been reset")
    before = env.clone_state()
    try:
        if state is not None:
            env.restore_state(state)
        return start_from_env(env, history)
    finally:
        env.restore_state(before)


def start_from_dataset(dataset, history: int, episode: int | None = None,
                       agent_step: int | None = None) -> DreamStart:
    """A start from a recorded episode: its frames up to ``agent_step`` (the frame index; default
    ``history - 1``, the first full history, or the episode's last frame when it is shorter) and the
    actions between them. ``dataset``: a Dataset or a dataset folder; ``episode``: its position in the
    dataset (default: the first test-split episode, or episode 0 where the dataset has no test split, as
    one of one or two episodes has none). The start's ``description`` says which episode it took."""
    from ..data.episodes import Dataset, open_dataset

    if not isinstance(dataset, Dataset):
        dataset = open_dataset(dataset)
    if len(dataset) == 0:
        raise UsageError(f"{dataset.root}: the dataset has no episodes to start a dream from")
    note = ""
    if episode is None:
        tests = dataset.episode_indices("test")
        episode, note = (tests[0], ", the first of the test split") if tests else (0, "; the dataset has no test split")
    if not 0 <= episode < len(dataset):
        raise UsageError(f"episode {episode} is out of range: the dataset has {len(dataset)} episodes")
    recorded = dataset.episode(episode)
    step = min(history - 1, recorded.steps) if agent_step is None else agent_step
    if not 0 <= step <= recorded.steps:
        raise UsageError(f"agent step {step} is out of range: episode {episode} has frames 0..{recorded.steps}")
    first = max(0, step - history + 1)
    return DreamStart(recorded.frames[first:step + 1], recorded.actions[first:step],
                      description=f"{dataset.root} episode {episode}{note}: frames {first}..{step}")


class DreamEnv(gym.Env):
    """A dynamics model as a Gymnasium env (see the module docstring); built by :func:`dream_env`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, model: Dynamics, start: DreamStart | None = None, real: AtariEnv | None = None,
                 num_actions: int | None = None, max_episode_steps: int = MAX_EPISODE_STEPS,
                 render_mode: str | None = "rgb_array"):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise UsageError(f"render_mode {render_mode!r}: a dream renders rgb_array or None")
        if (start is None) == (real is None):
            raise UsageError("a dream starts from a DreamStart or from a real env, one of them")
        if not (isinstance(max_episode_steps, int) and max_episode_steps >= 1):
            raise UsageError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
        self.model, self.start, self.real = model, start, real
        self.render_mode, self.max_episode_steps = render_mode, max_episode_steps
        shape = tuple(start.frames.shape[1:]) if start is not None else real.settings.frame_shape
        if num_actions is None:
            num_actions = real.settings.num_actions if real is not None else getattr(model, "num_actions", None)
        if num_actions is None:
            raise UsageError("the dream's number of actions is unknown: the model does not say; pass num_actions")
        self.action_space = gym.spaces.Discrete(int(num_actions))
        self.observation_space = gym.spaces.Box(0, 255, shape, np.uint8)
        if real is not None:
            self.metadata = {**self.metadata, "render_fps": 60 / real.settings.frameskip}
        self._frames = np.zeros((model.history, *shape), np.uint8)
        self._past = np.zeros(max(model.action_history - 1, 0), np.int64)
        self._steps = 0
        self._observation: np.ndarray | None = None

    def __str__(self) -> str:
        return f"<gantree DreamEnv over {getattr(self.model, 'name', type(self.model).__name__)} " \
               f"frames={self.observation_space.shape}>"

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Back to the start (a new real game with ``seed`` when the dream starts from one)."""
        if seed is not None:
            seed = check_seed(seed)  # numpy integers too, which Gymnasium's reset refuses
        super().reset(seed=seed)
        start = self.start
        if self.real is not None:
            self.real.reset(seed=seed)
            start = start_from_env(self.real, context_frames(self.model))
        self._frames, self._past = start.history(self.model.history, len(self._past))
        self._steps = 0
        self._observation = self._frames[-1].copy()
        return self._observation.copy(), self._info()

    def step(self, action):
        """One agent step of the model. Returns (predicted frame, reward, terminated, truncated, info)."""
        if self._observation is None:
            raise RuntimeError("call reset() before step()")
        try:
            if isinstance(action, bool | np.bool_):
                raise TypeError  # True is 1 to operator.index, but not an action (AtariEnv.step refuses it too)
            action = operator.index(action)
        except TypeError:
            raise UsageError(f"action must be an integer in 0..{self.action_space.n - 1}, got {action!r} "
                             f"({type(action).__name__})") from None
        if not 0 <= action < self.action_space.n:
            raise UsageError(f"action {action} is out of range 0..{self.action_space.n - 1}")
        actions = np.append(self._past, action)[len(self._past) + 1 - self.model.action_history:]
        prediction = self.model.step(torch.from_numpy(self._frames[None]), torch.from_numpy(actions[None]))
        frame = prediction.next_frame[0].cpu().numpy()
        if frame.dtype != np.uint8 or frame.shape != self.observation_space.shape:
            raise GantreeError(f"the model predicted a {frame.dtype} frame {frame.shape}, the dream needs uint8 "
                               f"{self.observation_space.shape}")
        self._frames = np.concatenate([self._frames[1:], frame[None]])
        if len(self._past):
            self._past = np.append(self._past[1:], action)
        self._steps += 1
        self._observation = frame
        reward = 0.0 if prediction.reward is None else float(prediction.reward[0])
        terminated = False if prediction.done is None else bool(prediction.done[0])
        truncated = not terminated and self._steps >= self.max_episode_steps
        return frame.copy(), reward, terminated, truncated, self._info()

    def _info(self) -> dict[str, Any]:
        return {"agent_steps": self._steps}

    def render(self) -> np.ndarray | None:
        """The current dreamt frame as RGB [H, W, 3] (gray repeated), in render mode rgb_array; else None."""
        if self.render_mode != "rgb_array" or self._observation is None:
            return None
        return as_rgb(self._observation)

    @property
    def observation(self) -> np.ndarray | None:
        """The last observation returned by reset/step."""
        return self._observation


def as_rgb(frame: np.ndarray) -> np.ndarray:
    """uint8 gray [H, W] or RGB [3, H, W] -> RGB [H, W, 3]."""
    if frame.ndim == 2:
        return np.repeat(frame[:, :, None], 3, axis=2)
    return np.ascontiguousarray(frame.transpose(1, 2, 0))


def dream_env(model, start=None, game: str | None = None, protocol: str = "paper", noop_max: int = 0,
              max_episode_steps: int = MAX_EPISODE_STEPS, render_mode: str | None = "rgb_array",
              num_actions: int | None = None) -> DreamEnv:
    """A Gymnasium env inside ``model`` (see the module docstring).

    Args:
        model: a Dynamics (``gantree.load_dynamics(...)``, ``gantree.copy_dynamics()``, your own) or a
            dynamics checkpoint path.
        start: ``None`` (a reset of the real game), a Dataset or dataset folder, a live AtariEnv, or a
            :class:`DreamStart`.
        game: the real game of a ``None`` start (default: the model's own; the copy model has none).
        protocol, noop_max: of that real game (``noop_max`` random no-op frames at each reset vary it).
        max_episode_steps: truncate an episode after this many agent steps.
        render_mode: ``"rgb_array"`` (``render()`` returns the dreamt frame as RGB) or None.
        num_actions: the dream's action count where neither the model nor the start says (a DreamStart for
            a model without ``num_actions``, such as ``copy_dynamics()``).
    """
    if isinstance(model, str | Path):
        from ..models.learned import load_dynamics

        model = load_dynamics(model)
    if not isinstance(model, Dynamics):
        raise UsageError(f"a dream needs a Dynamics model (history, action_history, step), got {type(model).__name__}")
    shape = getattr(model, "frame_shape", None)
    model_actions = getattr(model, "num_actions", None)
    if num_actions is not None and model_actions is not None and num_actions != model_actions:
        raise UsageError(f"num_actions {num_actions}: the model takes {model_actions} actions")
    if start is None:
        model_game = getattr(model, "game", None)
        if game is not None and model_game is not None and resolve_game(game) != model_game:
            raise UsageError(f"the model dreams {model_game}, not {game}")
        game = game or model_game
        if game is None:
            raise UsageError("the model does not say which game it dreams: pass game= (or a start)")
        real = make_env(game, protocol, frame_size=shape[-2:] if shape else 84,
                        grayscale=shape is None or len(shape) == 2, noop_max=noop_max)
        if num_actions is not None and num_actions != real.settings.num_actions:
            raise UsageError(f"num_actions {num_actions}: {real.settings.game} has {real.settings.num_actions} actions")
        return DreamEnv(model, real=real, num_actions=model_actions,
                        max_episode_steps=max_episode_steps, render_mode=render_mode)
    start, resolved, start_game = _resolve_start(model, start)
    if num_actions is not None and resolved is not None and num_actions != resolved:
        raise UsageError(f"num_actions {num_actions}: the start's game has {resolved} actions")
    num_actions = num_actions if num_actions is not None else resolved
    model_game = getattr(model, "game", None)
    if model_game is not None and start_game is not None and start_game != model_game:
        raise UsageError(f"the model dreams {model_game}, the start is from {start_game}")
    if shape is not None and tuple(start.frames.shape[1:]) != tuple(shape):
        raise UsageError(f"the start's frames are {tuple(start.frames.shape[1:])}, the model's {tuple(shape)}")
    return DreamEnv(model, start=start, num_actions=num_actions, max_episode_steps=max_episode_steps,
                    render_mode=render_mode)


def _resolve_start(model: Dynamics, start) -> tuple[DreamStart, int | None, str | None]:
    """A fixed start as a DreamStart, with the number of actions (the model's, else the start's) and the
    start's game where it knows it."""
    from ..data.episodes import Dataset, open_dataset

    num_actions = getattr(model, "num_actions", None)
    if isinstance(start, AtariEnv):
        return start_from_snapshot(start, context_frames(model)), num_actions or start.settings.num_actions, start.settings.game
    if isinstance(start, str | Path):
        start = open_dataset(start)
    if isinstance(start, Dataset):
        return start_from_dataset(start, context_frames(model)), num_actions or start.num_actions, start.game
    if isinstance(start, DreamStart):
        return start, num_actions, None
    raise UsageError(f"a dream starts from None, a Dataset or its folder, a live AtariEnv or a DreamStart, "
                     f"got {type(start).__name__}")
