"""Atari environments: the game registry, the two named protocols, preprocessing, clone/restore.

``make_env(game, protocol="paper")`` returns a Gymnasium env built directly on ale-py's emulator.
One ``step`` is one *agent step* = ``frameskip`` emulator *frames* with the action repeated; the
observation is the pixel-wise max over the last two raw frames of the step (removes Atari
flicker), resized to ``frame_size`` with area interpolation, gray (``[H, W]``) or RGB
(``[3, H, W]``, channels first). Observations are single frames: stacking is the consumer's job.

``env.clone_state()`` / ``env.restore_state(state)`` snapshot the whole env (emulator, its RNG
for sticky actions, the step counter, the last observation and the screen ``render()`` shows), so
restoring and replaying the same actions gives byte-identical observations. The emulator oracle of
the planner builds on it.

Importing this module registers ``gantree/<Game>-v0`` with Gymnasium for every game
(:func:`register_gym_ids`), so ``gymnasium.make("gantree/Pong-v0", protocol="machado")`` works.
"""

from __future__ import annotations

import numbers
import operator
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from .errors import GantreeError, UsageError
from .games import action_meanings, all_games, gym_name, import_ale, resolve_game, rom_path

# The game registry lives in gantree.games (no numpy, no gymnasium: `gantree games` starts fast);
# its functions are part of this module's API too.
__all__ = ["NATIVE_HEIGHT", "NATIVE_WIDTH", "PROTOCOLS", "AtariEnv", "EnvSettings", "Protocol", "action_meanings",
           "all_games", "env_settings", "gym_id", "make_env", "parse_frame_size", "register_gym_ids",
           "resolve_frame_size", "resolve_game", "resolve_protocol"]

NATIVE_HEIGHT, NATIVE_WIDTH = 210, 160


@dataclass(frozen=True)
class Protocol:
    """An evaluation protocol: how the emulator is driven. Recorded with every dataset and run."""

    name: str
    """Protocol name, ``paper`` or ``machado``."""
    frameskip: int
    """Emulator frames per agent step (the action is repeated that many times)."""
    repeat_action_probability: float
    """Sticky actions: probability that the emulator repeats the previous action each frame."""
    max_episode_steps: int
    """Episode time limit in agent steps (truncation, not termination)."""
    description: str


PROTOCOLS: dict[str, Protocol] = {
    "paper": Protocol(
        name="paper",
        frameskip=4,
        repeat_action_probability=0.0,
        max_episode_steps=27_000,
        description="frameskip 4, no sticky actions (like gym's old *Deterministic-v3 ids, "
        "the seed paper's setting); full games, 27k agent steps (108k frames) at most",
    ),
    "machado": Protocol(
        name="machado",
        frameskip=4,
        repeat_action_probability=0.25,
        max_episode_steps=27_000,
        description="frameskip 4, sticky actions 0.25, full games with no end-of-life "
        "termination, 27k agent steps (108k frames) at most (Machado et al. 2018)",
    ),
}


def resolve_protocol(protocol: str | Protocol) -> Protocol:
    if isinstance(protocol, Protocol):
        return protocol
    if protocol not in PROTOCOLS:
        raise UsageError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[protocol]


def resolve_frame_size(frame_size: int | tuple[int, int] | str | None) -> tuple[int, int]:
    """``84`` -> (84, 84); ``(105, 80)`` -> itself; ``None`` or ``"full"`` -> native (210, 160)."""
    if frame_size is None or frame_size == "full":
        return NATIVE_HEIGHT, NATIVE_WIDTH
    if isinstance(frame_size, str):
        frame_size = parse_frame_size(frame_size)  # "84", "105x80" ("full" is handled above)
        if frame_size == "full":
            return NATIVE_HEIGHT, NATIVE_WIDTH
    def whole(value) -> bool:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)

    if whole(frame_size):
        frame_size = (frame_size, frame_size)
    if not isinstance(frame_size, tuple | list) or len(frame_size) != 2 or not all(map(whole, frame_size)):
        raise UsageError(f"frame size {frame_size!r}: give an integer N, a pair (height, width) of integers, "
                         "'HxW' or 'full'")
    height, width = (int(v) for v in frame_size)
    if not (8 <= height <= NATIVE_HEIGHT and 8 <= width <= NATIVE_WIDTH):
        raise UsageError(
            f"frame size {height}x{width} is out of range: 8..{NATIVE_HEIGHT} by 8..{NATIVE_WIDTH}"
        )
    return height, width


def parse_frame_size(text: str) -> int | tuple[int, int] | str:
    """A command-line frame size: ``84`` -> 84, ``105x80`` -> (105, 80), ``full`` -> ``"full"``."""
    text = str(text).strip().lower()
    if text == "full":
        return text
    try:
        if "x" in text:
            height, width = text.split("x")
            return int(height), int(width)
        return int(text)
    except ValueError:
        raise UsageError(f"--frame-size {text!r}: use N, HxW or full") from None


def _make_ale(game: str, display: bool = False):
    ale_py = import_ale()
    ale = ale_py.ALEInterface()
    ale.setInt("frame_skip", 1)  # frameskip is done here so that we can max-pool the last two
    # Sticky actions are applied by AtariEnv itself, with its own RNG and last action, because
    # ALE's snapshots do not hold the last action it would repeat (restore would not replay).
    ale.setFloat("repeat_action_probability", 0.0)
    ale.setInt("max_num_frames_per_episode", 0)  # the time limit is ours, in agent steps
    ale.setBool("display_screen", display)  # render_mode "human": ALE's own window, at 60 frames/s
    return ale, rom_path(game)


# ---------------------------------------------------------------------------------------------
# The environment
# ---------------------------------------------------------------------------------------------


def _resize(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if frame.shape[:2] == size:
        return frame
    import cv2

    return cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class EnvSettings:
    """Everything that determines what an env produces; stored in dataset meta and run configs."""

    game: str
    protocol: str
    frameskip: int
    repeat_action_probability: float
    max_episode_steps: int
    frame_height: int
    frame_width: int
    grayscale: bool
    full_action_space: bool
    noop_max: int
    action_meanings: tuple[str, ...]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """Shape of one observation: ``(H, W)`` gray or ``(3, H, W)`` RGB."""
        hw = (self.frame_height, self.frame_width)
        return hw if self.grayscale else (3, *hw)

    @property
    def num_actions(self) -> int:
        return len(self.action_meanings)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["action_meanings"] = list(self.action_meanings)
        return out


class AtariEnv(gym.Env):
    """A preprocessed Atari game as a Gymnasium env (see the module docstring).

    Built by :func:`make_env`; ``settings`` (an :class:`EnvSettings`) says exactly how.
    ``render_mode``: ``"rgb_array"`` (``render()`` returns the full-size RGB screen), ``"human"``
    (ALE shows every emulator frame in its own window, at the game's 60 frames/s; ``render()``
    returns None) or None.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 15}

    def __init__(self, settings: EnvSettings, render_mode: str | None = "rgb_array"):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise UsageError(f"render_mode {render_mode!r}: choose rgb_array, human or None")
        self.settings = spec = settings
        self.render_mode = render_mode
        # One rendered frame per agent step: the game's 60 frames/s over the frameskip.
        self.metadata = {**self.metadata, "render_fps": 60 / spec.frameskip}
        self._ale, self._rom = _make_ale(spec.game, display=render_mode == "human")
        self._ale.loadROM(self._rom)
        actions = self._ale.getLegalActionSet() if spec.full_action_space else self._ale.getMinimalActionSet()
        self._actions = list(actions)
        if tuple(a.name for a in self._actions) != tuple(spec.action_meanings):
            raise GantreeError(f"{spec.game}: the emulator's actions {[a.name for a in self._actions]} are not "
                               f"the settings' {list(spec.action_meanings)}")
        self.action_space = gym.spaces.Discrete(len(self._actions))
        self.observation_space = gym.spaces.Box(0, 255, spec.frame_shape, np.uint8)
        self._size = (spec.frame_height, spec.frame_width)
        h, w = self._ale.getScreenDims()
        channels = () if spec.grayscale else (3,)
        # Two raw-frame buffers, filled in place by the emulator, for the max over the last two.
        self._raw = [np.zeros((h, w, *channels), np.uint8) for _ in range(2)]
        # np_random (Gymnasium's attribute) draws the sticky actions and the no-op starts.
        self._np_random = np.random.default_rng()
        self._last_action = self._actions[0]  # what a sticky frame repeats (NOOP after reset)
        self._steps = 0
        self._observation: np.ndarray | None = None
        # The RGB screen of a gray env's current state where ALE's own screen is not it (after
        # restore_state: ALE snapshots hold no screen); None: ALE's screen is. An RGB env's is _raw[1].
        self._screen: np.ndarray | None = None

    def __str__(self) -> str:
        s = self.settings
        return f"<gantree AtariEnv {s.game} protocol={s.protocol} frames={s.frame_shape}>"

    # -----------------------------------------------------------------------------------------
    def _grab(self, buffer: np.ndarray) -> None:
        if self.settings.grayscale:
            self._ale.getScreenGrayscale(buffer)
        else:
            self._ale.getScreenRGB(buffer)

    def _make_observation(self) -> np.ndarray:
        frame = np.maximum(self._raw[0], self._raw[1])
        frame = _resize(frame, self._size)
        if not self.settings.grayscale:
            frame = np.ascontiguousarray(frame.transpose(2, 0, 1))
        return frame

    def _info(self) -> dict[str, Any]:
        return {
            "lives": self._ale.lives(),
            "episode_frame_number": self._ale.getEpisodeFrameNumber(),
            "frame_number": self._ale.getFrameNumber(),
            "agent_steps": self._steps,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start a new game. ``seed`` reseeds the emulator (sticky actions) and the no-op starts."""
        if seed is not None:
            seed = check_seed(seed)  # numpy integers too, which Gymnasium's reset refuses
        super().reset(seed=seed)
        if seed is not None:
            # The generator is derived from the seed as recorded datasets and runs derive it
            # (a SeedSequence spawn), not as Gymnasium derives its own, so their seeds replay.
            seq = np.random.SeedSequence(seed)
            self._np_random = np.random.default_rng(seq.spawn(1)[0])
            self._ale.setInt("random_seed", int(seq.generate_state(1)[0] % (2**31 - 1)))
            self._ale.loadROM(self._rom)  # ALE applies a new seed only on ROM load
        self._ale.reset_game()
        noops = int(self._np_random.integers(0, self.settings.noop_max + 1)) if self.settings.noop_max else 0
        for _ in range(noops):
            self._ale.act(self._actions[0])
            if self._ale.game_over():
                self._ale.reset_game()
        self._grab(self._raw[0])
        self._raw[1][...] = self._raw[0]
        self._last_action = self._actions[0]
        self._steps = 0
        self._screen = None
        self._observation = self._make_observation()
        return self._observation, self._info()

    def step(self, action: int):
        """One agent step: ``frameskip`` frames. Returns (obs, raw reward, terminated, truncated, info)."""
        if self._observation is None:
            raise RuntimeError("call reset() before step()")
        try:
            # an index, not a truth value (True would press action 1): Python, numpy and torch bools refused
            if isinstance(action, (bool, np.bool_)) or str(getattr(action, "dtype", "")) in ("bool", "torch.bool"):
                raise TypeError
            action = operator.index(action)  # ints, numpy and torch integers; never a float
        except TypeError:
            raise UsageError(f"action must be an integer in 0..{len(self._actions) - 1}, got {action!r} "
                             f"({type(action).__name__})") from None
        if not 0 <= action < len(self._actions):
            raise UsageError(f"action {action} is out of range 0..{len(self._actions) - 1}")
        ale_action = self._actions[action]
        reward = 0.0
        skip = self.settings.frameskip
        sticky = self.settings.repeat_action_probability
        for frame in range(skip):
            # Machado et al.'s sticky actions, per frame: with probability p repeat the previous action.
            if sticky > 0 and self._np_random.random() < sticky:
                applied = self._last_action
            else:
                applied = ale_action
            self._last_action = applied
            reward += self._ale.act(applied)
            if frame >= skip - 2:
                self._grab(self._raw[frame - (skip - 2)])
            if self._ale.game_over():
                if frame < skip - 1:  # ended early: the last screen is both buffers
                    self._grab(self._raw[0])
                    self._raw[1][...] = self._raw[0]
                break
        self._steps += 1
        self._screen = None
        terminated = bool(self._ale.game_over())
        truncated = not terminated and self._steps >= self.settings.max_episode_steps
        self._observation = self._make_observation()
        return self._observation, float(reward), terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        """The current full-size RGB screen, [210, 160, 3] (after ``restore_state``, the restored state's),
        in render mode rgb_array; else None (in human mode ALE draws each frame as it is emulated)."""
        if self.render_mode != "rgb_array":
            return None
        if self._observation is not None and not self.settings.grayscale:
            return self._raw[1].copy()  # the last screen of the step (or of the reset)
        if self._screen is not None:
            return self._screen.copy()
        return self._ale.getScreenRGB()

    def close(self) -> None:
        pass

    # Emulator snapshots ----------------------------------------------------------------------
    def clone_state(self) -> tuple:
        """A snapshot of the whole env (emulator, RNG of sticky actions and no-ops, the last applied
        action, step counter, observation, screen); ``restore_state`` brings it back exactly.

        Its fourth entry is the list of the two raw screens the observation was pooled from, and in a
        gray env rendering rgb_array a third: the RGB screen ``render()`` shows (an RGB env's is the second
        raw screen)."""
        if self._observation is None:
            raise RuntimeError("call reset() before clone_state()")
        screens = [r.copy() for r in self._raw]
        if self.settings.grayscale and self.render_mode == "rgb_array":  # only a rendering env pays for it
            if self._screen is None:
                self._screen = self._ale.getScreenRGB()  # kept: the next clone of this state reuses it
            screens.append(self._screen.copy())
        return (
            self._ale.cloneState(include_rng=True),
            self._steps,
            self._observation.copy(),
            screens,
            self._np_random.bit_generator.state,
            self._last_action,
        )

    def restore_state(self, state: tuple) -> None:
        """Bring back a snapshot taken by :meth:`clone_state` (of an env with the same settings). A gray
        env's snapshot of the two raw screens alone (no RGB screen) restores all but that screen:
        ``render()`` shows ALE's last emulated one until the next step."""
        if not (isinstance(state, tuple) and len(state) == 6 and isinstance(state[2], np.ndarray)
                and state[2].shape == self.settings.frame_shape and isinstance(state[3], list | tuple)
                and len(state[3]) in (2, 3)):
            what = f"a {type(state).__name__}" if state is not None else "None"
            raise UsageError(f"restore_state needs a snapshot from clone_state() of an env with these settings, "
                             f"got {what}")
        ale_state, steps, observation, raw, rng_state, last_action = state
        self._ale.restoreState(ale_state)
        self._steps = steps
        self._observation = observation.copy()
        for buffer, saved in zip(self._raw, raw[:2]):
            buffer[...] = saved
        self._screen = np.array(raw[2], np.uint8) if self.settings.grayscale and len(raw) == 3 else None
        self._np_random.bit_generator.state = rng_state
        self._last_action = last_action

    def same_outcome(self, action: int, other: int) -> bool:
        """Whether ``action`` and ``other`` are twins here, such as Pong's FIRE and NOOP: one agent step with
        each, then one with NOOP (action 0), give the same screens and rewards and end the game alike, and the
        same emulator RAM after the NOOP (right after the step a byte may still latch the button). Both draw the
        same sticky frames; the env is left as it was."""
        if action == other:
            return True
        state = self.clone_state()
        outcomes = []
        try:
            for candidate in (action, other):
                self.restore_state(state)
                outcome = []
                for step_action in (candidate, 0):
                    _, reward, terminated, _, _ = self.step(step_action)
                    outcome += [np.stack(self._raw).tobytes(), reward, terminated]
                    if terminated:
                        break
                outcomes.append((*outcome, self._ale.getRAM().tobytes()))
        finally:
            self.restore_state(state)
        return outcomes[0] == outcomes[1]

    @property
    def observation(self) -> np.ndarray | None:
        """The last observation returned by reset/step."""
        return self._observation

    def raw_screens(self) -> np.ndarray:
        """uint8 [2, 210, 160] (gray) or [2, 210, 160, 3] (RGB): copies of the two full-size emulator screens
        the last observation was pooled from (its frame is their pixel-wise maximum, resized)."""
        if self._observation is None:
            raise RuntimeError("call reset() before raw_screens()")
        return np.stack(self._raw)

    @property
    def lives(self) -> int:
        return self._ale.lives()


def env_settings(
    game: str,
    protocol: str | Protocol = "paper",
    frame_size: int | tuple[int, int] | str | None = 84,
    grayscale: bool = True,
    full_action_space: bool = False,
    noop_max: int = 0,
) -> EnvSettings:
    """Resolve and validate env options into an :class:`EnvSettings` (raises ``UsageError``)."""
    game = resolve_game(game)
    proto = resolve_protocol(protocol)
    height, width = resolve_frame_size(frame_size)
    if not isinstance(noop_max, numbers.Integral) or isinstance(noop_max, bool) or not 0 <= noop_max <= 1000:
        raise UsageError(f"noop_max must be an integer in 0..1000, got {noop_max!r}")
    return EnvSettings(
        game=game,
        protocol=proto.name,
        frameskip=proto.frameskip,
        repeat_action_probability=proto.repeat_action_probability,
        max_episode_steps=proto.max_episode_steps,
        frame_height=height,
        frame_width=width,
        grayscale=bool(grayscale),
        full_action_space=bool(full_action_space),
        noop_max=int(noop_max),
        action_meanings=action_meanings(game, full_action_space),
    )


def make_env(
    game: str,
    protocol: str | Protocol = "paper",
    seed: int | None = None,
    frame_size: int | tuple[int, int] | str | None = 84,
    grayscale: bool = True,
    full_action_space: bool = False,
    noop_max: int = 0,
    render_mode: str | None = "rgb_array",
) -> AtariEnv:
    """A preprocessed Atari env (Gymnasium API). See the module docstring.

    Args:
        game: short name (``pong``, ``ms_pacman``) or any ALE id (``ALE/Pong-v5``, ``MsPacman``).
        protocol: ``paper`` (frameskip 4, no sticky actions) or ``machado`` (sticky actions 0.25).
        seed: if given, the env is reset once with it so the first ``reset()`` is reproducible.
        frame_size: 84 (default), an (H, W) pair, or ``None``/``"full"`` for native 210x160.
        grayscale: gray ``[H, W]`` observations, else RGB ``[3, H, W]``.
        full_action_space: all 18 actions instead of the game's minimal set.
        noop_max: up to this many random no-op frames at each reset (0 = none; 30 is usual
            for evaluation under the paper protocol, whose emulator is otherwise deterministic).
        render_mode: ``"rgb_array"`` (``render()`` returns the RGB screen), ``"human"`` (ALE's
            window) or None.
    """
    if seed is not None:
        seed = check_seed(seed)  # before the emulator is built
    spec = env_settings(game, protocol, frame_size, grayscale, full_action_space, noop_max)
    env = AtariEnv(spec, render_mode=render_mode)
    if seed is not None:
        env.reset(seed=seed)
    return env


def check_seed(seed) -> int:
    """A seed must be a non-negative integer (numpy's SeedSequence takes no others)."""
    if isinstance(seed, bool):
        raise UsageError(f"seed must be a non-negative integer, got {seed!r}")
    try:
        value = operator.index(seed)
    except TypeError:
        raise UsageError(f"seed must be a non-negative integer, got {seed!r} ({type(seed).__name__})") from None
    if value < 0:
        raise UsageError(f"seed must be a non-negative integer, got {value}")
    return value


# ---------------------------------------------------------------------------------------------
# Gymnasium ids
# ---------------------------------------------------------------------------------------------


def gym_id(game: str) -> str:
    """The Gymnasium id of a game: ``pong`` -> ``gantree/Pong-v0``, ``ms_pacman`` -> ``gantree/MsPacman-v0``."""
    return f"gantree/{gym_name(resolve_game(game))}-v0"


def register_gym_ids() -> None:
    """Register ``gantree/<Game>-v0`` for every game, so ``gymnasium.make("gantree/Pong-v0",
    protocol="machado", ...)`` builds ``make_env("pong", protocol="machado", ...)``. Importing
    this module does it; ``gymnasium.make("gantree.envs:gantree/Pong-v0")`` imports it first."""
    for game in all_games():
        env_id = f"gantree/{gym_name(game)}-v0"
        if env_id not in gym.registry:
            # No max_episode_steps: the protocol's time limit is the env's own (``truncated``).
            gym.register(env_id, entry_point="gantree.envs:make_env", kwargs={"game": game})


register_gym_ids()
