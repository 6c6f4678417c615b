"""Checkpoints: written atomically, loaded with ``weights_only=True`` (a checkpoint cannot run code).

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts. Numpy RNG states are
stored as JSON strings so the safe unpickler accepts them.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import GantreeError, UsageError

CHECKPOINT_FORMAT = 1


class CheckpointError(GantreeError):
    """A checkpoint is missing, truncated, corrupt, or of another kind than expected."""


def save_checkpoint(state: dict[str, Any], path: Path, keep: int | None = None) -> Path:
    """Write ``state`` to ``path`` atomically; with ``keep``, delete all but the newest ``keep``
    files matching ``ckpt-*.pt`` beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)
    with open(tmp, "rb") as handle:
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    if keep:
        old = sorted(path.parent.glob("ckpt-*.pt"))[:-keep]
        for stale in old:
            stale.unlink()
    return path


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Load a checkpoint safely; ``kind`` (e.g. "dynamics") is checked against the stored one."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path}: truncated, corrupt or not a gantree checkpoint ({type(error).__name__}: "
                              f"{str(error).splitlines()[0][:200]})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a gantree checkpoint (format {state.get('format') if isinstance(state, dict) else '?'})")
    if kind is not None and state.get("kind") != kind:
        raise CheckpointError(f"{path}: is a {state.get('kind')!r} checkpoint, expected {kind!r}")
    return state


def latest_checkpoint(folder: Path) -> Path | None:
    files = sorted(Path(folder).glob("ckpt-*.pt"))
    return files[-1] if files else None


def rng_state(generator: np.random.Generator) -> dict[str, Any]:
    """Every RNG a training loop draws from, in a form the safe loader accepts."""
    return {
        "torch": torch.get_rng_state(),
        "numpy_generator": json.dumps(generator.bit_generator.state),
        "python": json.dumps(random.getstate()),
    }


def set_rng_state(state: dict[str, Any], generator: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    generator.bit_generator.state = json.loads(state["numpy_generator"])
    version, internal, gauss = json.loads(state["python"])
    random.setstate((version, tuple(internal), gauss))


def tensorboard_writer(out: Path):
    """A TensorBoard writer for a run folder's ``tensorboard/`` (tensorboard is a dependency)."""
    from torch.utils.tensorboard import SummaryWriter  # here: a second of imports, paid only by runs that log

    return SummaryWriter(str(Path(out) / "tensorboard"))


def check_device(device: str) -> None:
    """``--device`` must be auto, cpu or cuda, and cuda must be there when asked for."""
    if device not in ("auto", "cpu", "cuda"):
        raise UsageError(f"--device must be auto, cpu or cuda, got {device}")
    if device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda but no CUDA device is available")


def flush_denormals() -> None:
    """Treat denormal floats as zero on CPU, for the rest of the process.

    Adam's moment estimates of parameters whose gradient stays zero (dead ReLU units) decay by
    0.9 / 0.999 per step into the denormal range, where x86 float arithmetic is ~100x slower: on a
    Pong DQN run the fused Adam step grew from 2 ms to ~17 ms after ~40k gradient steps (measured
    with perf). Values below 1e-38 change no result that matters."""
    torch.set_flush_denormal(True)


class StopSignals:
    """SIGINT / SIGTERM become a request that a training loop checks between steps, so a stopped run
    first writes a checkpoint at a step boundary (a signal mid-step would catch the state half
    updated). A second SIGINT interrupts at once. Handlers are installed only in the main thread and
    restored on exit."""

    def __init__(self):
        self.signal: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignals:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for number in (signal.SIGINT, signal.SIGTERM):
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, number, frame) -> None:
        import signal

        if self.signal is not None and number == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = number

    def __exit__(self, *exc) -> None:
        import signal

        for number, handler in self._previous.items():
            signal.signal(number, handler)

    @property
    def requested(self) -> bool:
        return self.signal is not None

    @property
    def name(self) -> str:
        import signal

        return signal.Signals(self.signal).name if self.signal is not None else ""

