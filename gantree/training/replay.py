"""The DQN replay buffer: every frame stored once, stacks rebuilt by index.

Storing 4-frame stacks (twice, as observation and next observation) is what made cleanrl's 1M-step
buffer cost ~26 GiB. Here a ring of ``capacity`` *slots* holds one uint8 frame each, plus what
happened after it:

    slot s:  frames[s]        the observation x_t (uint8, one frame)
             actions[s]       a_t, taken on seeing x_t (uint8)
             rewards[s]       r_t, the RAW reward of that step (float32; clipping is the learner's job)
             dones[s]         the step ended the episode *for training targets* (game over, and
                              with end-of-life-as-terminal also a lost life) (bool)
             starts[s]        x_t is the first frame of an episode (bool)
             valid[s]         a_t, r_t, done_t are filled in and x_{t+1} is slot s + 1 (bool)

The next observation of slot ``s`` is slot ``s + 1``. When an episode ends (game over or the time
limit) its last observation still gets a slot of its own, with ``valid`` False: a truncated
episode's last transition then bootstraps from its true next frame, and no stack ever reaches into
the next episode. That costs one slot per episode (under 0.1% of a buffer for Atari episodes).

**Capacity** is in slots, i.e. agent steps (plus those per-episode last frames). **Memory** per slot
is ``frame bytes + 1 + 4 + 1 + 1 + 1``: 84x84 gray frames take 7,056 + 8 = **7,064 bytes per agent
step**, so a 1M-step buffer holds 7.06 GB (6.58 GiB), allocated lazily by the OS as it fills.

**Stacks.** The stack of slot ``s`` is slots ``s-3, s-2, s-1, s`` (history 4), oldest first. At an
episode start there is no earlier frame of the same episode, so the stack *repeats the episode's
first frame* in the missing positions (``[x_0, x_0, x_0, x_0]``, ``[x_0, x_0, x_0, x_1]``...). That
is what the agents see at an episode start too (:mod:`gantree.agents`), so training and acting
inputs agree; zero-padding (Dopamine's choice) would show the net frames that never occur. A stack
never mixes episodes. The next stack of ``s`` is the stack of ``s + 1``.

**Sampling** is uniform over valid transitions whose whole stack is still in the ring (once the
ring has wrapped, the ``history - 1`` oldest slots are skipped: their older frames are already
overwritten). Draws that hit an invalid slot are redrawn, so the result is a deterministic function
of the numpy generator.

**n-step returns** (:meth:`sample_n_step`): from slot ``s`` the path runs over up to ``n`` steps and
stops after a training-terminal step (``done``), at the end of an episode (its last frame is not
valid) or at the newest frame. It returns the raw rewards of the steps taken, how many were taken
(``m``), the stack after them (that of ``s + m``) and whether the path ended in a terminal step;
the learner computes ``sum_k gamma^k r_{s+k} + gamma^m max_a Q(x_{s+m})``. ``n = 1`` is
:meth:`sample`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..errors import UsageError

_SLOT_EXTRA_BYTES = 1 + 4 + 1 + 1 + 1  # action uint8, reward float32, done, start, valid


def replay_bytes_per_step(frame_shape: tuple[int, ...]) -> int:
    """Bytes one agent step takes in a :class:`ReplayBuffer` (one frame + 8 bytes)."""
    return int(np.prod(frame_shape)) + _SLOT_EXTRA_BYTES


class ReplayBuffer:
    """A ring of single frames with their transitions (see the module docstring).

    Args:
        capacity: slots, one frame each: the agent steps kept, less one slot per episode held (each
            episode's last observation takes a slot of its own, ``valid`` False: module docstring).
        frame_shape: one frame, ``(H, W)`` gray or ``(C, H, W)`` RGB.
        history: frames per stack.
        num_actions: for checking actions (stored as uint8, so at most 255).

    Writing: ``start_episode(x_0)``, then ``add(a_t, r_t, done_t, x_{t+1})`` for each step, with
    ``episode_end=True`` on the step that ends the episode (game over or time limit).
    """

    def __init__(self, capacity: int, frame_shape: tuple[int, ...], history: int = 4, num_actions: int = 255):
        if capacity < history + 2:
            raise UsageError(f"the replay buffer needs at least {history + 2} agent steps, got {capacity}")
        if not 1 <= num_actions <= 255:
            raise UsageError(f"the replay buffer stores actions as uint8: 1..255 actions, got {num_actions}")
        self.capacity = int(capacity)
        self.frame_shape = tuple(int(v) for v in frame_shape)
        self.history = int(history)
        self.num_actions = int(num_actions)
        # np.zeros maps zero pages: memory is only committed as slots are written.
        self.frames = np.zeros((self.capacity, *self.frame_shape), np.uint8)
        self.actions = np.zeros(self.capacity, np.uint8)
        self.rewards = np.zeros(self.capacity, np.float32)
        self.dones = np.zeros(self.capacity, bool)
        self.starts = np.zeros(self.capacity, bool)
        self.valid = np.zeros(self.capacity, bool)
        self.written = 0
        """Slots written since the buffer was made (a global position; slot = position % capacity)."""
        self._open = False  # an episode is being written (its newest slot waits for its action)

    # --- size -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        """Slots held (frames stored), at most ``capacity``."""
        return min(self.written, self.capacity)

    @property
    def transitions(self) -> int:
        """Valid transitions held (what ``sample`` draws from)."""
        return int(self.valid[: len(self)].sum())

    @property
    def bytes_per_step(self) -> int:
        return replay_bytes_per_step(self.frame_shape)

    @property
    def nbytes(self) -> int:
        """Bytes the full buffer takes (what ``capacity`` slots will commit once written)."""
        return self.capacity * self.bytes_per_step

    # --- writing --------------------------------------------------------------------------------
    def _write_frame(self, frame: np.ndarray, start: bool) -> None:
        frame = np.asarray(frame)
        if frame.shape != self.frame_shape or frame.dtype != np.uint8:
            raise UsageError(f"replay frames must be uint8 {self.frame_shape}, got {frame.dtype} {frame.shape}")
        slot = self.written % self.capacity
        self.frames[slot] = frame
        self.starts[slot] = start
        self.valid[slot] = False
        self.dones[slot] = False
        self.rewards[slot] = 0.0
        self.actions[slot] = 0
        self.written += 1

    def start_episode(self, frame: np.ndarray) -> None:
        """Store an episode's first observation (after ``env.reset()``)."""
        self._write_frame(frame, start=True)
        self._open = True

    def add(self, action: int, reward: float, done: bool, next_frame: np.ndarray, episode_end: bool = False) -> None:
        """Record the step taken on the newest frame, and store the observation it led to.

        ``done``: terminal for training targets (no bootstrap). ``episode_end``: the env's episode is
        over (terminated or truncated); the next write must be ``start_episode``."""
        if not self._open:
            raise UsageError("ReplayBuffer.add before start_episode (or after the episode's end)")
        if not 0 <= action < self.num_actions:
            raise UsageError(f"action {action} is out of range 0..{self.num_actions - 1}")
        slot = (self.written - 1) % self.capacity
        self.actions[slot] = action
        self.rewards[slot] = reward
        self.dones[slot] = done
        self._write_frame(next_frame, start=False)
        self.valid[slot] = True  # after the write: slot + 1 now holds x_{t+1}
        self._open = not episode_end

    # --- reading --------------------------------------------------------------------------------
    def _stack_positions(self, positions: np.ndarray, length: int) -> np.ndarray:
        """Global positions [N, length] of the stacks ending at ``positions`` [N], oldest first,
        repeating the episode's first frame where the episode has no earlier one."""
        offsets = np.arange(1 - length, 1)
        stack = positions[:, None] + offsets
        # Walk from the newest back: a frame before an episode start becomes that start frame.
        for k in range(length - 2, -1, -1):
            newer = stack[:, k + 1]
            at_start = self.starts[newer % self.capacity]
            stack[:, k] = np.where(at_start, newer, stack[:, k])
        return stack

    def recent(self, length: int | None = None) -> np.ndarray:
        """The stack ending at the newest frame, uint8 [length, *frame] (what the agent acts on)."""
        if self.written == 0:
            raise UsageError("the replay buffer is empty")
        length = length or self.history
        positions = self._stack_positions(np.array([self.written - 1]), length)[0]
        return self.frames[positions % self.capacity]

    def valid_range(self) -> tuple[int, int]:
        """[low, high) global positions ``sample`` draws from."""
        wrapped = self.written > self.capacity
        low = self.written - self.capacity + self.history - 1 if wrapped else 0
        return low, self.written - 1  # the newest frame has no next frame yet

    def sample_positions(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Global positions of ``batch_size`` uniformly drawn valid transitions (with replacement)."""
        low, high = self.valid_range()
        if self.transitions == 0 or high <= low:
            raise UsageError("the replay buffer holds no complete transition yet")
        positions = rng.integers(low, high, size=batch_size)
        for _ in range(1000):
            bad = ~self.valid[positions % self.capacity]
            if not bad.any():
                return positions
            positions[bad] = rng.integers(low, high, size=int(bad.sum()))
        raise UsageError("the replay buffer holds too few valid transitions to sample from")

    def sample(self, batch_size: int, rng: np.random.Generator):
        """``batch_size`` random transitions as tensors:

        obs uint8 [B, history, *frame], actions int64 [B], rewards float32 [B] (raw),
        next_obs uint8 [B, history, *frame], dones bool [B] (terminal for targets)."""
        positions = self.sample_positions(batch_size, rng)
        return self.batch(positions)

    def batch(self, positions: np.ndarray):
        """The transitions at global ``positions`` (see :meth:`sample`)."""
        positions = np.asarray(positions, dtype=np.int64)
        # The next stack of s is the stack of s + 1, and s + 1 is never an episode start, so it is
        # the stack of s shifted by one. Two gathers (not one of history + 1 frames, sliced) give
        # contiguous tensors, which convert to floats 2.5x faster.
        stack = self._stack_positions(positions, self.history)
        next_stack = np.concatenate([stack[:, 1:], positions[:, None] + 1], axis=1)
        slots = positions % self.capacity
        return (
            torch.from_numpy(self.frames[stack % self.capacity]),
            torch.from_numpy(self.actions[slots].astype(np.int64)),
            torch.from_numpy(self.rewards[slots]),
            torch.from_numpy(self.frames[next_stack % self.capacity]),
            torch.from_numpy(self.dones[slots]),
        )

    def sample_n_step(self, batch_size: int, n_step: int, rng: np.random.Generator):
        """``batch_size`` random n-step transitions: obs uint8 [B, history, *frame], actions int64
        [B], rewards float32 [B, n_step] (raw, zero after the path's end), steps int64 [B] (1..n_step),
        next_obs uint8 [B, history, *frame] (the stack ``steps`` agent steps later), dones bool [B]
        (the path ended in a training-terminal step: no bootstrap). Draws the same positions as
        :meth:`sample` for the same generator."""
        return self.batch_n_step(self.sample_positions(batch_size, rng), n_step)

    def batch_n_step(self, positions: np.ndarray, n_step: int):
        """The n-step transitions starting at global ``positions`` (see :meth:`sample_n_step`)."""
        if n_step < 1:
            raise UsageError(f"n-step returns need n >= 1, got {n_step}")
        positions = np.asarray(positions, dtype=np.int64)
        count = len(positions)
        rewards = np.zeros((count, n_step), np.float32)
        dones = np.zeros(count, bool)
        last = positions.copy()  # the path's last transition; its next frame is the bootstrap frame
        alive = np.ones(count, bool)
        for k in range(n_step):
            position = positions + k
            slot = position % self.capacity
            # Slot p's transition exists once p's action is recorded (p < newest) and it is valid.
            taken = alive & (position < self.written - 1) & self.valid[slot]
            rewards[taken, k] = self.rewards[slot[taken]]
            last[taken] = position[taken]
            terminal = taken & self.dones[slot]
            dones |= terminal
            alive = taken & ~terminal
        stack = self._stack_positions(positions, self.history)
        next_stack = self._stack_positions(last + 1, self.history)
        slots = positions % self.capacity
        return (
            torch.from_numpy(self.frames[stack % self.capacity]),
            torch.from_numpy(self.actions[slots].astype(np.int64)),
            torch.from_numpy(rewards),
            torch.from_numpy(last - positions + 1),
            torch.from_numpy(self.frames[next_stack % self.capacity]),
            torch.from_numpy(dones),
        )

    # --- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The buffer as tensors (the safe checkpoint loader accepts them); only written slots."""
        held = len(self)
        # A full ring is shared, not copied (1M steps are 7 GB); a partial one is copied, because
        # torch.save writes a tensor's whole storage and a view of the first slots would write it all.
        arrays = {name: torch.from_numpy(getattr(self, name) if held == self.capacity else getattr(self, name)[:held].copy())
                  for name in ("frames", "actions", "rewards", "dones", "starts", "valid")}
        return {"capacity": self.capacity, "frame_shape": list(self.frame_shape), "history": self.history,
                "num_actions": self.num_actions, "written": self.written, "open": self._open, **arrays}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if (state["capacity"], tuple(state["frame_shape"]), state["history"]) != (
                self.capacity, self.frame_shape, self.history):
            raise UsageError(
                f"the saved replay buffer holds {state['capacity']} x {tuple(state['frame_shape'])} "
                f"(history {state['history']}), this one {self.capacity} x {self.frame_shape} (history {self.history})"
            )
        held = min(int(state["written"]), self.capacity)
        for name in ("frames", "actions", "rewards", "dones", "starts", "valid"):
            array = getattr(self, name)
            array[:held] = state[name].numpy()
            array[held:] = 0
        self.written = int(state["written"])
        self._open = bool(state["open"])


class ReplayBuffers:
    """One :class:`ReplayBuffer` per training environment (``train-agent --envs N``), sampled as one.

    Each environment's episodes go to its own ring of ``capacity // N`` slots (``capacity % N`` go unused), so stacks and n-step
    paths never cross environments. A batch takes from ring ``i`` a share drawn multinomially in
    proportion to the valid transitions it holds, i.e. uniformly over all of them; with one ring it is
    exactly that ring's :meth:`ReplayBuffer.sample_n_step` (the same draws).
    """

    def __init__(self, count: int, capacity: int, frame_shape: tuple[int, ...], history: int = 4,
                 num_actions: int = 255):
        if count < 1:
            raise UsageError(f"replay needs at least one environment, got {count}")
        self.rings = [ReplayBuffer(capacity // count, frame_shape, history, num_actions) for _ in range(count)]

    def __len__(self) -> int:
        return sum(len(ring) for ring in self.rings)

    def __getitem__(self, index: int) -> ReplayBuffer:
        return self.rings[index]

    @property
    def transitions(self) -> int:
        return sum(ring.transitions for ring in self.rings)

    def sample_n_step(self, batch_size: int, n_step: int, rng: np.random.Generator):
        """``batch_size`` n-step transitions from all rings (see :meth:`ReplayBuffer.sample_n_step`)."""
        if len(self.rings) == 1:
            return self.rings[0].sample_n_step(batch_size, n_step, rng)
        held = np.array([ring.transitions for ring in self.rings], dtype=np.float64)
        if held.sum() == 0:
            raise UsageError("the replay buffer holds no complete transition yet")
        counts = rng.multinomial(batch_size, held / held.sum())
        parts = [ring.sample_n_step(int(count), n_step, rng) for ring, count in zip(self.rings, counts, strict=True)
                 if count]
        return tuple(torch.cat(tensors) for tensors in zip(*parts, strict=True))

    def state_dict(self) -> dict[str, Any] | list[dict[str, Any]]:
        """One ring's state as :meth:`ReplayBuffer.state_dict` gives it; several rings' as a list."""
        states = [ring.state_dict() for ring in self.rings]
        return states[0] if len(states) == 1 else states

    def load_state_dict(self, state: dict[str, Any] | list[dict[str, Any]]) -> None:
        states = [state] if isinstance(state, dict) else list(state)
        if len(states) != len(self.rings):
            raise UsageError(f"the saved replay has {len(states)} rings (--envs), this run {len(self.rings)}")
        for ring, saved in zip(self.rings, states, strict=True):
            ring.load_state_dict(saved)
