"""Writing files so that a kill, a full disk or a read-only folder never leaves half a file.

Every file gantree writes whole goes through :func:`atomic_write`: a temporary file beside the
target, fsync, rename. A failure removes the temporary file (a full disk keeps none of its own
leftovers), leaves the earlier file of that name untouched, and becomes a :class:`WriteError`
naming the path and the cause. Append-only logs (metrics.jsonl) go through :class:`LineLog`,
which cuts a line that could not be written whole back off, so the log stays whole lines.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from .errors import GantreeError, UsageError

ARCHIVE_READ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)
"""What reading a truncated or corrupt ``.npz`` (a zip archive) can raise, beside ``FileNotFoundError``."""


class WriteError(GantreeError):
    """A file could not be written: a full disk, a read-only folder, no permission (exit 1)."""


def describe_os_error(error: OSError, path: str | Path | None = None) -> str:
    """``PATH: cause`` in one line, e.g. ``runs/x/model.pt: No space left on device``."""
    where = path if path is not None else error.filename
    cause = error.strerror or str(error) or type(error).__name__
    if error.errno == errno.ENOSPC:
        cause += " (what was written before is intact: free space, then resume)"
    return f"{where}: {cause}" if where is not None else cause


def write_error(path: str | Path, error: OSError) -> WriteError:
    return WriteError(f"cannot write {describe_os_error(error, path)}")


def make_folder(folder: str | Path) -> Path:
    """``mkdir -p folder``; a :class:`UsageError` where a file has the name, else a :class:`WriteError` naming the
    folder and the cause."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"cannot make the folder {folder}: a file of that name is there")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise WriteError(f"cannot make the folder {describe_os_error(error, folder)}") from None
    return folder


def temporary_path(path: Path) -> Path:
    """The hidden name a file is written under before its rename (``.NAME.tmp-PID``)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


class _RecordingWriter:
    """A file handle that remembers the OSError of a failed write: torch.save reports a full disk
    as a RuntimeError about stream positions, and this lets us name the real cause."""

    def __init__(self, handle: IO[bytes]):
        self.handle = handle
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self.handle.write(data)
        except OSError as error:
            self.error = error
            raise

    def flush(self) -> None:
        self.handle.flush()

    def __getattr__(self, name: str) -> Any:  # tell, seek, fileno, ... as the handle's
        return getattr(self.handle, name)


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(handle)`` on a temporary file beside ``path``, then fsync and rename it to ``path`` and fsync
    the folder (so the rename itself survives a power cut).

    Raises :class:`WriteError` (naming ``path`` and the cause) when the folder cannot be made or the
    file cannot be written; the temporary file is removed and an earlier ``path`` is left as it was.
    """
    path = Path(path)
    tmp = temporary_path(path)
    recorder = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as handle:
            recorder = _RecordingWriter(handle)
            write(recorder)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as error:
        _remove(tmp)
        raise write_error(path, error) from None
    except BaseException as error:
        _remove(tmp)
        if recorder is not None and recorder.error is not None and isinstance(error, RuntimeError):
            raise write_error(path, recorder.error) from None
        raise
    _fsync_folder(path.parent)
    return path


def _fsync_folder(folder: Path) -> None:
    """Best effort: some file systems (and Windows) cannot open or fsync a folder; the file itself is synced."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return atomic_write(path, lambda handle: handle.write(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda handle: handle.write(text.encode()))


def read_json(path: str | Path) -> Any:
    """The parsed file, or None when it is absent, unreadable or not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def read_json_lines(path: str | Path) -> list[dict[str, Any]]:
    """The JSON-object lines of a log such as metrics.jsonl ([] when it is absent or unreadable); a line
    that does not parse is skipped (one cut short by a kill, or being written by a running job)."""
    try:
        lines = Path(path).read_text(errors="replace").splitlines()
    except OSError:
        return []
    records = []
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict):
            records.append(record)
    return records


def atomic_write_json(path: str | Path, value: Any, **options) -> Path:
    """``value`` as indented JSON plus a newline (``options`` go to :func:`json.dumps`)."""
    return atomic_write_text(path, json.dumps(value, indent=2, **options) + "\n")


def _remove(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:  # a read-only folder: nothing was written there either
        pass


class LineLog:
    """An append-only log of JSON lines (metrics.jsonl) that only ever holds whole lines.

    Each record is written unbuffered and at once; when the disk is full the bytes of the line
    that did get written are cut off again and a :class:`WriteError` is raised.
    """

    def __init__(self, path: str | Path, mode: str = "a"):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._handle = open(self.path, mode + "b", buffering=0)
        except OSError as error:
            raise write_error(self.path, error) from None

    def write(self, record: dict[str, Any]) -> None:
        data = (json.dumps(record) + "\n").encode()
        size = self._handle.seek(0, os.SEEK_END)
        try:
            view = memoryview(data)
            while view:  # a raw write may write part of the line and report how much
                view = view[self._handle.write(view):]
        except OSError as error:
            try:
                os.ftruncate(self._handle.fileno(), size)
            except OSError:
                pass
            raise write_error(self.path, error) from None

    def close(self) -> None:
        self._handle.close()


def drop_records_after(path: str | Path, key: str, last: int) -> None:
    """On resume: the records a stopped run wrote after its last checkpoint (``record[key] > last``)
    will be written again, and a line cut short by a kill is dropped."""
    path = Path(path)
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines(keepends=True):
        try:
            if json.loads(line).get(key, 0) <= last:
                kept.append(line if line.endswith("\n") else line + "\n")
        except (ValueError, AttributeError):  # a line cut short by the kill
            continue
    atomic_write_text(path, "".join(kept))


def keep_records(path: str | Path, count: int) -> None:
    """On resume: keep the first ``count`` whole records of ``path``, the ones a run had written when it
    saved the checkpoint it resumes from (those after it, even at the checkpoint's own step, are written again)."""
    path = Path(path)
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines(keepends=True):
        if len(kept) == count:
            break
        try:
            json.loads(line)
        except ValueError:  # a line cut short by a kill
            continue
        kept.append(line if line.endswith("\n") else line + "\n")
    atomic_write_text(path, "".join(kept))


def count_records(path: str | Path) -> int:
    """The whole JSON records in ``path`` (0 when it does not exist)."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return 0
    return sum(line.endswith("\n") for line in text.splitlines(keepends=True))


def file_digest(path: str | Path) -> str:
    """The first 16 hex digits of a file's SHA-1 (names a checkpoint's exact bytes in records)."""
    digest = hashlib.sha1()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]
