"""The run machinery of the trainers: run folders, RNG states, TensorBoard, devices, stop signals.

The checkpoint files themselves are :mod:`gantree.checkpoints` (re-exported here)."""

from __future__ import annotations

import json
import random
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..checkpoints import (  # noqa: F401  (re-exported: the trainers' one import for checkpoints)
    CHECKPOINT_FORMAT,
    REQUIRED_FIELDS,
    CheckpointError,
    checkpoint_game,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from ..cpu_memory import flush_denormals  # noqa: F401  (re-exported)
from ..devices import check_device  # noqa: F401  (re-exported)
from ..errors import UsageError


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


def tensorboard_writer(out: Path, resumed_at: int | None = None):
    """A TensorBoard writer for a run folder's ``tensorboard/`` (tensorboard is a dependency). A run
    resumed from the checkpoint at step ``resumed_at`` hides the points its earlier process wrote at later
    steps (TensorBoard's purge step); points at that step itself stay (those before the checkpoint are
    among them), so one made again there shows beside the first."""
    from torch.utils.tensorboard import SummaryWriter  # here: a second of imports, paid only by runs that log

    return SummaryWriter(str(Path(out) / "tensorboard"), purge_step=None if resumed_at is None else resumed_at + 1)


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



def check_dataset_episodes(state: dict[str, Any], episodes: int, out: str | Path, data: str | Path) -> None:
    """Refuse to resume a run whose dataset folder now holds another number of episodes than it trained on
    (a ``collect --resume`` in between: other windows and splits). Checkpoints without the count pass."""
    saved = (state.get("dataset") or {}).get("episodes")
    if saved is not None and saved != episodes:
        raise UsageError(f"cannot resume {out}: its dataset {data} now holds {episodes} episodes, the run trained "
                         f"on {saved} (its windows and splits differ); train into another --out, with "
                         f"--init-from {out} to start from its weights")


class OneNetworkState:
    """``state()`` / ``load_state()`` of a trainer that fits one network with one optimizer: the network's
    weights under ``network_key``, the optimizer, the iteration count, the batch RNG, the last record and the
    number of episodes its dataset held (``dataset_episodes``, checked on resume).

    The trainer sets ``state_kind`` and ``network_key`` and has ``cfg`` (with ``data`` and ``out``), ``optimizer``,
    ``iteration``, ``rng``, ``last``, ``dataset_episodes`` and :meth:`network` (the module being fitted)."""

    state_kind: str
    network_key: str
    dataset_episodes: int

    def network(self) -> torch.nn.Module:
        raise NotImplementedError

    def state(self) -> dict[str, Any]:
        return {"kind": self.state_kind, "train_config": json.dumps(asdict(self.cfg), default=str),
                self.network_key: {k: v.detach().cpu() for k, v in self.network().state_dict().items()},
                "optimizer": self.optimizer.state_dict(), "iteration": self.iteration,
                "rng": rng_state(self.rng), "last": json.dumps(self.last),
                "dataset": {"episodes": self.dataset_episodes}, "gantree_version": __version__}

    def check_resume(self, state: dict[str, Any]) -> None:
        check_dataset_episodes(state, self.dataset_episodes, self.cfg.out, self.cfg.data)

    def load_state(self, state: dict[str, Any]) -> None:
        self.network().load_state_dict(state[self.network_key])
        self.optimizer.load_state_dict(state["optimizer"])
        self.iteration = int(state["iteration"])
        set_rng_state(state["rng"], self.rng)
        self.last = json.loads(state["last"])


def with_run_precision(cfg, checkpoint: Path | None):
    """``cfg`` resuming from ``checkpoint`` with ``bf16`` left to its default: the run's own precision (its
    config.json), not the one this machine would pick, so a run moved to another kind of CPU trains on as it
    began. An explicit ``bf16``, or a new run, is kept as it is."""
    from dataclasses import replace

    if checkpoint is None or getattr(cfg, "bf16", True) is not None:
        return cfg
    try:
        saved = json.loads((Path(cfg.out) / "config.json").read_text()).get("bf16")
    except (OSError, ValueError, AttributeError):
        return cfg
    return replace(cfg, bf16=saved) if isinstance(saved, bool) else cfg
