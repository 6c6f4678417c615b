"""Errors that name the problem in one line.

The CLI turns ``UsageError`` into exit code 2 and any other ``GantreeError`` into exit code 1,
printing only the message (no traceback).
"""


import numbers


class GantreeError(Exception):
    """A problem the user can fix; the message says what it is."""


class UsageError(GantreeError, ValueError):
    """Bad options or arguments: unknown game, impossible numbers, conflicting flags (exit 2)."""


class DatasetError(GantreeError):
    """A dataset on disk is missing, truncated, corrupt or does not match what was asked for."""


def check_number(name: str, value) -> float:
    """``value`` as a float when it is a real number (``bool`` and strings are not), or a one-line UsageError:
    a later comparison of a string would raise a bare TypeError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        shown = repr(value) if len(repr(value)) <= 20 else repr(value)[:17] + "..."
        raise UsageError(f"{name} must be a number, got {shown} ({type(value).__name__})")
    return float(value)


def require(checks, error: type[Exception] = UsageError) -> None:
    """Raise ``error`` with the message of the first ``(ok, message)`` pair whose ``ok`` is false."""
    for ok, message in checks:
        if not ok:
            raise error(message)


def first_line(error: BaseException, limit: int = 200) -> str:
    """The first non-empty line of ``error``'s message (cut to ``limit`` characters), or its type's
    name when the message is empty (torch raises some errors with none)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0][:limit] if lines else type(error).__name__
