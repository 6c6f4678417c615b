"""One writer per run folder and per dataset: an advisory lock that dies with its process.

A writer (collect, train-model, train-agent, train-reward, train-value-reader, evaluate, eval-planner, and through
:func:`output_lock` eval-model, figures and plan) holds an exclusive ``flock`` on ``FOLDER/.gantree.lock``
for as long as it runs; a command whose output is one file (dream: a video and its .json) locks that file
(the .json) through :func:`file_lock`. The kernel drops the lock when the process ends, however it ends (SIGKILL
included), so a lock is never stale; the PID and command written into the file only name the holder in
the refusal message. Readers (info, report's reading of runs) never take it. Where ``fcntl`` is missing
(Windows) nothing is locked.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from .errors import GantreeError, UsageError
from .files import make_folder, write_error

LOCK_FILE = ".gantree.lock"

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None


class LockedError(GantreeError):
    """Another gantree process is writing the same run folder, dataset or output file (exit 1)."""


def folder_entries(folder: Path) -> list[Path]:
    """What ``folder`` holds besides its lock file (``[]`` when it does not exist)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return [p for p in folder.iterdir() if p.name != LOCK_FILE]


def describe_entries(entries: list[Path], shown: int = 3) -> str:
    """``a.txt, b/ and 2 more``: what a folder holds, for messages."""
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in entries)
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more


def _holder(path: Path) -> str:
    try:
        text = path.read_text().strip()
    except OSError:
        text = ""
    pid, _, command = text.partition(" ")
    if not pid.isdigit():
        return "another process"
    return f"PID {pid}" + (f", {command}" if command else "")


@contextlib.contextmanager
def run_lock(folder: str | Path, command: str) -> Iterator[Path | None]:
    """:func:`writer_lock` in the process that writes the run: under ``torchrun`` only rank 0 writes
    (and locks); the other ranks only compute."""
    if int(os.environ.get("RANK", "0")) != 0:
        yield None
        return
    with writer_lock(folder, command) as path:
        yield path


def refuse_if_held(folder: str | Path, name: str = LOCK_FILE, what: str | Path | None = None) -> None:
    """:class:`LockedError` when another process holds ``folder``'s writer lock; changes nothing (the lock file
    is opened read-only and left as it is)."""
    path = Path(folder) / name
    if fcntl is None or not path.is_file():
        return
    try:
        descriptor = os.open(path, os.O_RDONLY)
    except OSError:
        return  # unreadable: the writer's own lock reports it
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise LockedError(_held_message(what or folder, path)) from None
    finally:
        os.close(descriptor)  # releases the probe's lock


def _held_message(what: str | Path, path: Path) -> str:
    return f"{what} is being written by another gantree process ({_holder(path)}); wait for it to end or stop it"


@contextlib.contextmanager
def writer_lock(folder: str | Path, command: str, name: str = LOCK_FILE, what: str | Path | None = None) -> Iterator[Path]:
    """Hold the writer lock of ``folder`` (made if missing) for the ``with`` block: the lock file ``name``
    in it; ``what`` is what the refusal says is being written (default the folder).

    Raises :class:`LockedError` at once, naming the holder's PID, when another process holds it,
    and :class:`~gantree.files.WriteError` when the folder or its lock file cannot be made. When
    the block fails and the lock file or the folders were made for it, they are removed again, so a
    refused command leaves nothing behind.
    """
    folder = Path(folder)
    path = folder / name
    made = [parent for parent in (folder, *folder.parents) if not parent.exists()]  # innermost first
    make_folder(folder)
    try:
        made_file = not path.exists()
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        raise write_error(path, error) from None
    try:
        if fcntl is not None:
            try:
                fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise LockedError(_held_message(what or folder, path)) from None
            if not _still_named(descriptor, path):  # the holder whose block failed removed the file we opened: lock anew
                os.close(descriptor)
                descriptor = None
                with writer_lock(folder, command, name, what) as again:
                    yield again
                return
        with contextlib.suppress(OSError):  # a full disk: the lock holds, only its note is missing
            os.ftruncate(descriptor, 0)
            os.write(descriptor, f"{os.getpid()} {command}\n".encode())
        try:
            yield path
        except BaseException:
            if made_file:  # still ours: we hold the lock
                path.unlink(missing_ok=True)
                for parent in made:
                    if any(parent.iterdir()):
                        break
                    parent.rmdir()
            raise
    finally:
        if descriptor is not None:
            os.close(descriptor)  # releases the lock


@contextlib.contextmanager
def file_lock(path: str | Path, command: str, what: str | Path | None = None) -> Iterator[Path]:
    """:func:`writer_lock` for a command whose output is one file: the lock file is ``.NAME.gantree.lock``
    beside ``path``, held while the command runs and removed when it ends (a killed run leaves it, unlocked:
    harmless). Two runs writing one file are refused, the refusal naming ``what`` (default ``path``); runs
    writing other files of the same folder are not."""
    path = Path(path)
    with writer_lock(path.parent, command, name=f".{path.name}{LOCK_FILE}", what=what or path) as lock:
        try:
            yield lock
        finally:
            lock.unlink(missing_ok=True)  # still ours; a writer waiting on this file locks anew


@contextlib.contextmanager
def output_lock(folder: str | Path, command: str, outputs: tuple[str, ...], overwrite: bool,
                stale: tuple[str, ...] = ()) -> Iterator[Path]:
    """:func:`writer_lock` on a command's output folder, refusing (under the lock, so two runs cannot both
    pass) when it already holds one of ``outputs`` and ``overwrite`` is off. With ``overwrite`` the old
    ``outputs[-1]`` (the provenance file, written last) is removed first: a run that fails part-way leaves
    no record naming the old inputs beside new files; so are the ``stale`` outputs, those of ``outputs``
    this run will not write again (an earlier run's video beside a plan made without one)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"--out {folder} is a file, not a folder")
    with writer_lock(folder, command) as lock:
        present = [name for name in outputs if (folder / name).exists()]
        if present and not overwrite:
            raise UsageError(f"{folder} already holds {', '.join(present)}; pass --overwrite or choose another --out")
        if overwrite:
            for name in (outputs[-1], *stale):
                (folder / name).unlink(missing_ok=True)
        yield lock


def _still_named(descriptor: int, path: Path) -> bool:
    """Whether ``path`` still names the file open as ``descriptor`` (not unlinked or replaced since)."""
    try:
        return os.path.samestat(os.fstat(descriptor), os.stat(path))
    except OSError:
        return False
