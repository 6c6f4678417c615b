"""Where a result came from: the git revision of the code that made it."""

from __future__ import annotations

import functools
import shlex
import subprocess
import sys
from pathlib import Path


@functools.cache
def git_revision() -> str:
    """The short commit of this checkout, ``-dirty`` when a tracked file differs, or ``unknown``: as at the
    first call in this process (a long command asks at its start, so a commit made while it runs is not
    recorded as the code it ran)."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=Path(__file__).parent, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def command_line() -> str | None:
    """The ``gantree ...`` command line this process runs, shell-quoted; ``None`` when it is not the
    gantree CLI (the Python API, tests, a script)."""
    program = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path()
    module = program.name in ("__main__.py", "cli.py") and program.parent.name == "gantree"  # python -m gantree(.cli)
    if program.name != "gantree" and not module:
        return None
    return shlex.join(["gantree", *sys.argv[1:]])
