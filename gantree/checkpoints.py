"""Checkpoint files: written atomically, loaded with ``weights_only=True`` (a checkpoint cannot run code).

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts. Numpy RNG states are
stored as JSON strings so the safe unpickler accepts them. Below the models and the agents, which
load checkpoints; the run machinery around them is :mod:`gantree.training.checkpoint`.
"""

from __future__ import annotations

import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from .errors import GantreeError, first_line
from .files import atomic_write, write_error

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
            try:
                stale.unlink(missing_ok=True)  # another process may have pruned it already
            except OSError as error:
                raise write_error(stale, error) from None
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
        found = str(state.get("kind"))[:40]
        raise CheckpointError(f"{path}: {'an' if found[:1] in 'aeiou' else 'a'} {found} checkpoint, expected "
                              f"{'an' if kind[:1] in 'aeiou' else 'a'} {kind} one")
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

        from .envs import EnvSettings

        known = {f.name for f in fields(EnvSettings)}
        if not isinstance(state["env"], dict) or set(state["env"]) != known:
            problems.append("env settings unreadable")
    return ", ".join(problems)


def checkpoint_game(state: dict[str, Any]) -> str | None:
    """The game a loaded checkpoint records (a dynamics model's dataset, an agent's env), or None where the file
    records none (older or foreign files: callers then skip the game check)."""
    section = state.get("env" if state.get("kind") == "agent" else "dataset")
    game = section.get("game") if isinstance(section, dict) else None
    return game if isinstance(game, str) else None


def checkpoint_file(path: str | Path) -> Path:
    """A checkpoint path as given, or a run folder's ``model.pt``."""
    path = Path(path)
    return path / "model.pt" if path.is_dir() else path


def latest_checkpoint(folder: Path) -> Path | None:
    files = sorted(Path(folder).glob("ckpt-*.pt"))
    return files[-1] if files else None
