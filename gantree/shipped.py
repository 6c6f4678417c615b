"""The models shipped inside the package (``gantree/pretrained/<game>/<name>.pt``), by name from anywhere.

An agent is named by its game (``pong`` -> ``pong/dqn.pt``), a dynamics model by game and name
(``pong/gan``, ``breakout/planning``); the files travel in the wheel as package data, so the names
resolve whatever the working directory and with no download. ``pretrained/README.md`` says how each
file was trained.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from .checkpoints import CheckpointError, checkpoint_file
from .files import file_digest

SHIPPED = Path(__file__).resolve().parent / "pretrained"
"""The folder of the shipped models."""


def shipped_models() -> dict[str, Path]:
    """Every shipped model by name (``pong/dqn``, ``pong/gan``, ...) -> its file."""
    return {f"{path.parent.name}/{path.stem}": path for path in sorted(SHIPPED.glob("*/*.pt"))}


def shipped_path(name: str | Path, kind: Literal["agent", "dynamics"]) -> Path | None:
    """The file of shipped model ``name`` (``pong`` or ``pong/dqn`` for an agent, ``pong/gan`` for a
    dynamics model), or ``None`` when ``name`` names no shipped model (it may be a path)."""
    text = str(name).strip("/")
    if text.endswith(".pt") or not text or text.count("/") > 1:
        return None
    if kind == "agent" and "/" not in text:
        text = f"{text}/dqn"
    return shipped_models().get(text)


def resolve_model_path(path: str | Path, kind: Literal["agent", "dynamics"]) -> Path:
    """``path`` where it exists, else the shipped model it names, else a one-line CheckpointError."""
    given = Path(path)
    if given.exists():
        return given
    shipped = shipped_path(path, kind)
    if shipped is not None:
        return shipped
    names = ", ".join(n for n in shipped_models() if (n.endswith("/dqn") if kind == "agent" else not n.endswith("/dqn")))
    raise CheckpointError(f"{path}: no such checkpoint, nor a shipped {kind} (shipped: {names})")


def model_file(path: str | Path, kind: Literal["agent", "dynamics"]) -> Path:
    """The checkpoint file that ``path`` (a file, a run folder or a shipped name) loads."""
    return checkpoint_file(resolve_model_path(path, kind))  # a run folder: its model.pt


def model_file_digest(path: str | Path, kind: Literal["agent", "dynamics"]) -> str:
    """The file digest of the checkpoint that ``path`` loads: what a run or a cache is matched by."""
    return file_digest(model_file(path, kind))
