"""Rollout collection into a dataset folder, episodes in parallel worker processes.

Determinism: episode ``k`` of a collection with seed ``s`` is played by an env reset with a seed
derived from ``(s, k)`` and a policy whose RNG is derived from ``(s, k)`` too, so its content does
not depend on how many worker processes ran or in what order they finished. Episodes are written
in index order; the episode that crosses the requested number of agent steps is cut there
(``truncated=True``), and episodes played past it are dropped. Hence the same seed and options
give byte-identical datasets for any ``--envs``, and a killed collection resumed with
``--resume`` gives the same dataset as an uninterrupted one.

Why processes and not envpool: our own ALE loop runs ~3,300 agent steps/s per core here, as
fast as envpool's per core, and keeping one code path (:mod:`gantree.envs`) for collection,
agents and the oracle means a dataset's frames are exactly what an agent sees later.
``benchmarks/collect.py`` measures the result.
"""

from __future__ import annotations

import concurrent.futures as futures
import multiprocessing
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .. import __version__
from ..envs import AtariEnv, EnvSettings, check_seed
from ..errors import UsageError
from ..files import atomic_write_bytes, make_folder
from ..locks import folder_entries, writer_lock
from ..processes import die_with_parent
from ..progress import progress_bar
from .episodes import (
    EPISODES_DIR,
    FORMAT_VERSION,
    PAIR_KEYS,
    SIBLING_KEYS,
    Episode,
    encode_episode,
    episode_path,
    list_episode_files,
    read_episode_summary,
    read_meta,
    write_meta,
)


class Policy(Protocol):
    """What collection needs from a policy. Must be picklable (it runs in worker processes)."""

    def describe(self) -> dict[str, Any]:
        """A JSON-able description stored in the dataset meta (name and parameters)."""
        ...

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode; ``rng`` is this episode's own generator."""
        ...

    def act(self, observation: np.ndarray, rng: np.random.Generator) -> int:
        """The action to take on seeing ``observation`` (the env's newest frame)."""
        ...


@dataclass
class RandomPolicy:
    """Uniformly random actions, the paper's data (Algorithm 1, line 1)."""

    num_actions: int

    def describe(self) -> dict[str, Any]:
        return {"name": "random"}

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def act(self, observation: np.ndarray, rng: np.random.Generator) -> int:
        return int(rng.integers(self.num_actions))


def episode_seed(seed: int, index: int) -> tuple[int, np.random.Generator]:
    """The env seed and the policy RNG of episode ``index`` of a collection seeded ``seed``."""
    sequence = np.random.SeedSequence([seed, index])
    env_seq, policy_seq = sequence.spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(policy_seq)


def play_episode(env, policy: Policy, seed: int, index: int, counterfactual: bool = False,
                 pairs: int = 0) -> Episode:
    """Play episode ``index`` to its end (game over or the protocol's time limit); with ``counterfactual``,
    before each step also every action's next frame, reward and game over from the same snapshot, and with
    ``pairs`` that many two-step action pairs off the taken path (:func:`pair_outcomes`)."""
    env_seed, rng = episode_seed(seed, index)
    pair_rng = np.random.default_rng(np.random.SeedSequence([seed, index, 2]))  # the policy's draws stay as they were
    observation, _ = env.reset(seed=env_seed)
    policy.reset(rng)
    frames, actions, rewards = [observation], [], []
    siblings: list[tuple[np.ndarray, list[float], list[bool]]] = []
    pair_records: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    terminated = truncated = False
    while not (terminated or truncated):
        action = policy.act(observation, rng)
        if counterfactual:
            siblings.append(sibling_outcomes(env))
        if pairs:
            pair_records.append(pair_outcomes(env, action, pairs, pair_rng))
        observation, reward, terminated, truncated, _ = env.step(action)
        frames.append(observation)
        actions.append(action)
        rewards.append(reward)
    counterfactuals: dict[str, np.ndarray] = {}
    if counterfactual:
        counterfactuals.update(
            sibling_frames=np.stack([f for f, _, _ in siblings]),
            sibling_rewards=np.asarray([r for _, r, _ in siblings], np.float32).reshape(len(siblings), -1),
            sibling_dones=np.asarray([d for _, _, d in siblings], bool).reshape(len(siblings), -1))
    if pairs:
        counterfactuals.update(pair_actions=np.stack([a for a, _, _ in pair_records]),
                               pair_frames=np.stack([f for _, f, _ in pair_records]),
                               pair_dones=np.stack([d for _, _, d in pair_records]))
    episode = Episode(frames=np.stack(frames), actions=np.asarray(actions, np.int64),
                      rewards=np.asarray(rewards, np.float32), terminated=terminated, truncated=truncated,
                      **counterfactuals)
    return episode


def sibling_outcomes(env) -> tuple[np.ndarray, list[float], list[bool]]:
    """Every action's next frame [A, *frame], raw reward and game over (terminated) from ``env``'s present
    state, which is left as it was: snapshot (emulator RNG included), then restore and step each action."""
    snapshot = env.clone_state()
    frames, rewards, dones = [], [], []
    for action in range(env.action_space.n):
        env.restore_state(snapshot)
        frame, reward, terminated, _, _ = env.step(action)
        frames.append(frame)
        rewards.append(float(reward))
        dones.append(bool(terminated))
    env.restore_state(snapshot)
    return np.stack(frames), rewards, dones


def pair_outcomes(env, taken: int, pairs: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pairs`` action pairs (a1, a2), a1 uniform over the actions other than ``taken`` and a2 uniform
    over all, each played from ``env``'s present state (left as it was): actions int64 [K, 2], the frame
    after both [K, *frame] (after a1 alone where a1 ended the game; ``sibling_dones[a1]`` says so) and
    whether the game ended within the two steps bool [K]."""
    num_actions = env.action_space.n
    first = (taken + rng.integers(1, num_actions, size=pairs)) % num_actions if num_actions > 1 \
        else np.zeros(pairs, np.int64)
    chosen = np.stack([first, rng.integers(0, num_actions, size=pairs)], axis=1).astype(np.int64)
    snapshot = env.clone_state()
    frames, dones = [], []
    for a1, a2 in chosen:
        env.restore_state(snapshot)
        frame, _, terminated, _, _ = env.step(int(a1))
        if not terminated:
            frame, _, terminated, _, _ = env.step(int(a2))
        frames.append(frame)
        dones.append(bool(terminated))
    env.restore_state(snapshot)
    return chosen, np.stack(frames), np.asarray(dones, bool)


# Worker processes hold one env and one policy each, built once by the initializer.
_WORKER: dict[str, Any] = {}


def _init_worker(settings: EnvSettings, policy: Policy, counterfactual: bool, pairs: int) -> None:
    die_with_parent()
    _WORKER["env"] = AtariEnv(settings)
    _WORKER["policy"] = policy
    _WORKER["counterfactual"] = counterfactual
    _WORKER["pairs"] = pairs


def _worker_episode(seed: int, index: int) -> tuple[int, bytes, int]:
    episode = play_episode(_WORKER["env"], _WORKER["policy"], seed, index, _WORKER["counterfactual"], _WORKER["pairs"])
    return index, encode_episode(episode), episode.steps


def _cut(data: bytes, steps: int) -> bytes:
    """Cut an encoded episode to its first ``steps`` agent steps (marked truncated)."""
    import io

    with np.load(io.BytesIO(data)) as arrays:
        siblings = {key: arrays[key][:steps] for key in (*SIBLING_KEYS, *PAIR_KEYS) if key in arrays.files}
        return encode_episode(Episode(arrays["frames"][: steps + 1], arrays["actions"][:steps],
                                      arrays["rewards"][:steps], terminated=False, truncated=True, **siblings))


# Meta fields that define a dataset: resuming with any of them different is refused.
IDENTITY_FIELDS = (
    "game", "protocol", "frameskip", "repeat_action_probability", "max_episode_steps",
    "frame_shape", "grayscale", "full_action_space", "noop_max", "action_meanings", "policy", "seed",
    "counterfactual", "counterfactual_pairs",
)
IDENTITY_DEFAULTS = {"counterfactual": False, "counterfactual_pairs": 0}
"""What a field missing from an older dataset's meta means."""


def field_of(meta: dict[str, Any], key: str) -> Any:
    """An identity field of a dataset meta, with its default where an older meta lacks it."""
    return meta.get(key, IDENTITY_DEFAULTS.get(key))


def same_field(old: dict[str, Any], new: dict[str, Any], key: str) -> bool:
    """Whether two dataset metas agree on the identity field ``key``. An agent policy is matched by its
    checkpoint's digest where both record one (not by the path it was named by), else by that path."""
    a, b = field_of(old, key), field_of(new, key)
    if key != "policy" or not (isinstance(a, dict) and isinstance(b, dict)):
        return a == b
    ignored = "agent" if "agent_sha1" in a and "agent_sha1" in b else "agent_sha1"  # else: a pre-digest dataset
    return {k: v for k, v in a.items() if k != ignored} == {k: v for k, v in b.items() if k != ignored}


def dataset_meta(settings: EnvSettings, policy: Policy, seed: int, target_steps: int,
                 counterfactual: bool = False, pairs: int = 0) -> dict[str, Any]:
    meta = settings.to_dict()
    meta.update(
        frame_shape=list(settings.frame_shape),
        channels=1 if settings.grayscale else 3,
        policy=policy.describe(),
        seed=seed,
        counterfactual=counterfactual,
        counterfactual_pairs=pairs,
        target_steps=target_steps,
        format_version=FORMAT_VERSION,
        gantree_version=__version__,
    )
    return meta


@dataclass
class CollectResult:
    """What :func:`collect` did."""

    out: Path
    episodes_written: int
    steps_written: int
    total_episodes: int
    total_steps: int
    seconds: float
    sibling_steps_written: int = 0
    """Extra emulator agent steps spent on sibling frames (``counterfactual``): (actions + 2 x pairs) x steps
    written."""
    already_complete: bool = False
    messages: list[str] = field(default_factory=list)

    @property
    def steps_per_second(self) -> float:
        return self.steps_written / self.seconds if self.seconds > 0 else float("nan")


def _check_existing(out: Path, meta: dict[str, Any], resume: bool) -> tuple[int, int]:
    """Validate an existing ``out`` for resuming; returns (episodes, steps) already there. A dataset collected
    before agent digests were recorded keeps its policy as recorded (``meta`` takes it): the file at that path
    now cannot vouch for the episodes already there."""
    if not out.exists() or (out.is_dir() and not folder_entries(out)):
        if resume:
            raise UsageError(f"--resume given but {out} holds no dataset to resume")
        return 0, 0
    if not out.is_dir():
        raise UsageError(f"{out} exists and is not a folder")
    if not (out / "meta.json").exists():
        raise UsageError(f"{out} exists and is not a gantree dataset; refusing to write into it")
    if not resume:
        raise UsageError(f"{out} already holds a dataset; pass --resume to add to it, or choose another --out")
    old = read_meta(out)
    differ = [k for k in IDENTITY_FIELDS if not same_field(old, meta, k)]
    if differ:
        detail = ", ".join(f"{k}: {field_of(old, k)!r} vs {field_of(meta, k)!r}" for k in differ)
        raise UsageError(f"cannot resume {out}: its dataset differs ({detail})")
    before, now = old.get("policy"), meta.get("policy")
    if isinstance(before, dict) and isinstance(now, dict) and "agent_sha1" in now and "agent_sha1" not in before:
        meta["policy"] = before
    files = list_episode_files(out)
    expected = [episode_path(out, i).name for i in range(len(files))]
    if [p.name for p in files] != expected:
        raise UsageError(f"cannot resume {out}: episode files are not numbered 0..{len(files) - 1}")
    steps = sum(read_episode_summary(p)["steps"] for p in files)
    return len(files), steps


@dataclass(frozen=True)
class CollectOptions:
    """How :func:`collect` plays and writes, beside what it plays (settings, policy) and how much."""

    seed: int = 0
    """Base seed: episode ``i`` plays on seeds derived from (seed, i), whatever ``envs`` is."""
    envs: int = 1
    """Episodes played at once, one worker process each (1: in this process)."""
    resume: bool = False
    """Add to an existing dataset whose meta matches (else an existing one is refused)."""
    progress: bool = True
    """A progress bar on stderr."""
    counterfactual: bool = False
    """Also store every action's next frame from each visited state (1 + actions emulator steps per step)."""
    pairs: int = 0
    """Two-step action pairs off the taken path per step (needs ``counterfactual``; 2 emulator steps each)."""


def _checked_seed(seed) -> int:
    try:
        return check_seed(seed)
    except UsageError as error:
        raise UsageError(f"--{error}") from None  # "--seed must be a non-negative integer, got -1"


def collect(settings: EnvSettings, out: str | Path, steps: int, policy: Policy | None = None,
            options: CollectOptions | None = None) -> CollectResult:
    """Collect episodes until the dataset at ``out`` holds ``steps`` agent steps (``policy``: uniform
    random when not given; ``options``: :class:`CollectOptions`' defaults when not given).

    Refuses (``UsageError``) to touch an existing dataset unless ``options.resume`` is set and its meta
    matches. See the module docstring for the determinism guarantees.
    """
    options = options or CollectOptions()
    envs, pairs, counterfactual = options.envs, options.pairs, options.counterfactual
    if steps < 1:
        raise UsageError(f"--steps must be positive, got {steps}")
    if steps > 100_000_000:
        raise UsageError(f"--steps {steps} is absurd (more than 100M agent steps)")
    if not 1 <= envs <= 256:
        raise UsageError(f"--envs must be in 1..256, got {envs}")
    _checked_seed(options.seed)
    if pairs and not counterfactual:
        raise UsageError("--counterfactual-pairs needs --counterfactual (a pair's first frame is a sibling frame)")
    if not 0 <= pairs <= 64:
        raise UsageError(f"--counterfactual-pairs must be in 0..64, got {pairs}")
    policy = policy if policy is not None else RandomPolicy(settings.num_actions)
    out = Path(out)
    meta = dataset_meta(settings, policy, options.seed, steps, counterfactual, pairs)
    _check_existing(out, meta, options.resume)  # a refusal touches nothing, not even a lock file
    with writer_lock(out, "collect"):
        # Checked again under the lock: another writer may have changed the dataset in between.
        done = _check_existing(out, meta, options.resume)
        return _collect_locked(settings, out, steps, policy, options, meta, done)


def _collect_locked(settings: EnvSettings, out: Path, steps: int, policy: Policy, options: CollectOptions,
                    meta: dict[str, Any], done: tuple[int, int]) -> CollectResult:
    """:func:`collect` under the writer lock, from ``done`` = (episodes, agent steps) already written."""
    episodes_done, steps_done = done
    seed, envs, counterfactual, pairs = options.seed, options.envs, options.counterfactual, options.pairs
    started = time.perf_counter()
    result = CollectResult(out, 0, 0, episodes_done, steps_done, 0.0)
    if steps_done >= steps:
        result.already_complete = True
        result.messages.append(f"{out} already holds {steps_done} >= {steps} agent steps; nothing to do")
        return result

    make_folder(out / EPISODES_DIR)
    for stale in (out / EPISODES_DIR).glob(".*.tmp-*"):  # left by a killed writer: never whole
        stale.unlink()  # the lock is ours: no other writer is filling it
    meta["target_steps"] = steps
    write_meta(out, meta)

    bar = None
    if options.progress:
        bar = progress_bar(steps, f"collect {settings.game}", "step", initial=steps_done, smoothing=0.1)

    def commit(index: int, data: bytes, length: int) -> bool:
        """Write episode ``index``; returns True when the target is reached."""
        nonlocal steps_done
        remaining = steps - steps_done
        if length > remaining:
            data, length = _cut(data, remaining), remaining
        atomic_write_bytes(episode_path(out, index), data)
        steps_done += length
        result.episodes_written += 1
        result.steps_written += length
        result.sibling_steps_written += length * (settings.num_actions + 2 * pairs) if counterfactual else 0
        if bar is not None:
            bar.update(length)
            bar.set_postfix(episodes=index + 1, refresh=False)
        return steps_done >= steps

    try:
        if envs == 1:
            env = AtariEnv(settings)
            index = episodes_done
            while True:
                episode = play_episode(env, policy, seed, index, counterfactual, pairs)
                if commit(index, encode_episode(episode), episode.steps):
                    break
                index += 1
        else:
            _collect_parallel(settings, policy, seed, envs, episodes_done, commit, (counterfactual, pairs))
    finally:
        if bar is not None:
            bar.close()
    result.total_episodes = episodes_done + result.episodes_written
    result.total_steps = steps_done
    result.seconds = time.perf_counter() - started
    return result


def _collect_parallel(settings, policy, seed, envs, first_index, commit, extras: tuple[bool, int]) -> None:
    """Episodes from ``envs`` worker processes, committed in index order; ``extras``: (counterfactual, pairs)."""
    context = multiprocessing.get_context("spawn")  # safe whatever the parent has imported
    with futures.ProcessPoolExecutor(envs, mp_context=context, initializer=_init_worker,
                                     initargs=(settings, policy, *extras)) as pool:
        pending: dict[int, futures.Future] = {}
        next_index = first_index
        write_index = first_index
        try:
            while True:
                # Keep every worker busy, plus one episode queued, so none waits on the writer.
                while len(pending) < envs + 1:
                    pending[next_index] = pool.submit(_worker_episode, seed, next_index)
                    next_index += 1
                index, data, length = pending.pop(write_index).result()
                if commit(index, data, length):
                    break
                write_index += 1
        finally:
            for future in pending.values():
                future.cancel()


def default_envs() -> int:
    """Worker processes to use by default: one per core."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)

