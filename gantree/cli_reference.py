"""The CLI reference, generated from the CLI itself so that it cannot drift from it.

``python -m gantree.cli_reference > docs/cli.md`` (``make docs``) writes it; a test fails when the
committed docs/cli.md differs from what this prints.
"""

from __future__ import annotations

import contextlib
import io
import os

WIDTH = 100
"""Columns the help is rendered at (fixed, so the file does not depend on the terminal)."""


def help_text(argv: list[str]) -> str:
    """What ``gantree ARGV --help`` prints, rendered at ``WIDTH`` columns, trailing spaces removed."""
    from .cli import parse

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured), contextlib.suppress(SystemExit):
            parse([*argv, "--help"])
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns
    return "\n".join(line.rstrip() for line in captured.getvalue().splitlines()).strip("\n")


def cli_reference() -> str:
    """docs/cli.md: ``gantree --help`` and every subcommand's ``--help``."""
    from .cli import SUBCOMMANDS

    parts = [
        "# gantree command-line reference",
        "",
        "Generated from the CLI by `python -m gantree.cli_reference > docs/cli.md` (`make docs`); "
        "a test checks that it matches. Exit codes: 0 success, 2 usage error (one line), 1 other errors.",
        "",
        "```text",
        help_text([]),
        "```",
    ]
    for name in SUBCOMMANDS:
        parts += ["", f"## gantree {name}", "", "```text", help_text([name]), "```"]
    return "\n".join(parts) + "\n"


if __name__ == "__main__":
    print(cli_reference(), end="")
