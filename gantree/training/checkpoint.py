"""Checkpoints: written atomically, loaded with ``weights_only=True`` (a checkpoint cannot run code).

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts. Numpy RNG states are
stored as JSON strings so the safe unpickler accepts them.
"""

from __future__ import annotations

import json
import pickle
import random
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import GantreeError, UsageError, first_line
from ..files import atomic_write

CHECKPOINT_FORMAT = 1


class CheckpointError(GantreeError):
    """A checkpoint is missing, truncated, corrupt, or of another kind than expected."""


def save_checkpoint(state: dict[str, Any], path: Path, keep: int | None = None) -> Path:
    """Write ``state`` to ``path`` atomically; with ``keep``, delete all but the newest ``keep``
    files matching ``ckpt-*.pt`` beside it."""
    path = Path(path)
    atomic_write(path, lambda handle: torch.save({"format": CHECKPOINT_FORMAT, **state}, handle))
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
        if path.stat().st_size == 0:
            raise CheckpointError(f"{path}: empty file (0 bytes), not a checkpoint")
        if not zipfile.is_zipfile(path):  # torch.save has written zip archives since torch 1.6
            raise CheckpointError(f"{path}: truncated, or not a checkpoint (no complete PyTorch zip archive)")
        with warnings.catch_warnings():  # torch warns about the pickle protocol of foreign files
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except CheckpointError:
        raise
    except pickle.UnpicklingError as error:
        if "weights only" not in str(error).lower():
            raise CheckpointError(f"{path}: truncated, corrupt or not a gantree checkpoint ({first_line(error)})") from None
        # torch's own message suggests weights_only=False: never right for a file from elsewhere.
        raise CheckpointError(f"{path}: refused: it holds Python objects that are not tensors, numbers or strings "
                              f"(not a gantree checkpoint; loading it could run code)") from None
    except Exception as error:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path}: truncated, corrupt or not a gantree checkpoint ({type(error).__name__}: "
                              f"{first_line(error)})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = f"format {str(state.get('format'))[:20]}" if isinstance(state, dict) else f"a {type(state).__name__}"
        raise CheckpointError(f"{path}: not a gantree checkpoint ({found})")
    if kind is not None and state.get("kind") != kind:
        raise CheckpointError(f"{path}: is a {str(state.get('kind'))[:40]!r} checkpoint, expected {kind!r}")
    missing = _malformed_fields(state)
    if missing:
        raise CheckpointError(f"{path}: incomplete {state.get('kind')} checkpoint ({missing})")
    return state


# What every loader of a kind reads (a forged or foreign file must fail here, in one line).
REQUIRED_FIELDS = {
    "agent": {"qnet": dict, "weights": dict},
    "dynamics": {"model": dict, "generator": dict},
}


def _malformed_fields(state: dict[str, Any]) -> str:
    """A description of the required fields that are missing or of the wrong type ("" if none)."""
    problems = [f"{name} {'missing' if name not in state else 'not a ' + kind.__name__}"
                for name, kind in REQUIRED_FIELDS.get(state.get("kind"), {}).items()
                if not isinstance(state.get(name), kind)]
    if state.get("kind") == "agent" and "env" in state:
        from dataclasses import fields

        from ..envs import EnvSettings

        known = {f.name for f in fields(EnvSettings)}
        if not isinstance(state["env"], dict) or set(state["env"]) != known:
            problems.append("env settings unreadable")
    return ", ".join(problems)


def check_run_folder(out: str | Path, resume: bool) -> Path | None:
    """Refuse to touch an existing run unless resuming, and never write into a folder of other
    files; returns the checkpoint to resume from (None for a new run)."""
    from ..locks import describe_entries, folder_entries

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder")
    entries = folder_entries(out)
    is_run = (out / "config.json").exists()
    if resume:
        if not is_run:
            held = f" (it holds {describe_entries(entries)})" if entries else ""
            raise UsageError(f"--resume given but {out} holds no run to resume{held}")
        checkpoint = latest_checkpoint(out / "checkpoints")
        if checkpoint is None:
            raise UsageError(f"--resume: {out} has no checkpoint yet; start it again without --resume in a new folder")
        return checkpoint
    if is_run:
        raise UsageError(f"{out} already holds a run; pass --resume to continue it, or choose another --out")
    if entries:
        raise UsageError(f"{out} is not empty and holds no gantree run (it holds {describe_entries(entries)}); "
                         f"choose another --out")
    return None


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

