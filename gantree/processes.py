"""Worker processes that end with their parent, however the parent ends.

A pool's workers are normally stopped by their parent; a parent killed with SIGKILL stops nothing,
and its spawn workers were re-parented to init and kept playing for minutes. Each worker calls
:func:`die_with_parent` first: on Linux the kernel then sends it SIGKILL when the parent dies
(``prctl(PR_SET_PDEATHSIG)``), and everywhere a daemon thread polls the parent's PID and ends the
worker within a second of it changing (the fallback where prctl is missing). The pool's resource
tracker ends by itself once the parent and the workers, which hold its pipe, are gone.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1
WATCH_SECONDS = 0.5

_installed_for: int | None = None


def is_spawned_worker() -> bool:
    """Whether this interpreter is a worker started by multiprocessing's spawn or forkserver
    (their command line ends with ``--multiprocessing-fork``)."""
    return sys.argv[-1:] == ["--multiprocessing-fork"]


def _set_parent_death_signal() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(WATCH_SECONDS)
        if os.getppid() != parent:
            os._exit(1)  # the parent is gone: nothing is waiting for this worker's results


def die_with_parent(parent: int | None = None) -> None:
    """Make this process end when its parent process ``parent`` ends (call it first thing in a worker).

    ``parent`` defaults to the PID multiprocessing recorded for this worker's parent, else the
    current parent. The death signal is tied to the parent *thread* that started the worker;
    gantree's pools start their workers from the main thread, whose end is the process's end.
    """
    global _installed_for
    if parent is None:
        import multiprocessing

        recorded = multiprocessing.parent_process()
        parent = recorded.pid if recorded is not None and recorded.pid else os.getppid()
    if _installed_for == parent:
        return
    _installed_for = parent
    _set_parent_death_signal()
    if os.getppid() != parent:  # the parent died before the death signal was set
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="gantree-parent-watch", daemon=True).start()
