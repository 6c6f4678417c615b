"""Print an agent table from the evaluation.json files `gantree evaluate` wrote.

    python scripts/agents_table.py results/breakout/agents/dqn results/breakout/agents/tree-*

One row per folder, in the order given (folders without an evaluation.json are skipped): mean and
std of the raw scores, their standard error, games (cut and distinct counts), the share of planned
decisions in which the tree overrode the DQN's own action, and ms per decision.

With ``--pool OUT`` the folders are one agent's evaluations on different games (e.g. ``--seed 0
--episodes 6`` and ``--seed 6 --episodes 24``): their games are pooled into one row, written to
OUT/evaluation.json and OUT/evaluation.md (with the folders, commands and revisions it came from).
Folders played with other settings, or holding the same game twice, are refused; ``--ignore dynamics``
accepts one model file found at two paths.

With ``--name-folders`` each row's agent cell ends in its folder's name in brackets (parts of a pooled row and
the pool itself otherwise read alike).

With ``--write-md`` each folder's evaluation.md is written again from its evaluation.json (the row as the
current code renders it: files written before a column or label existed gain it; no number changes).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gantree.agent_evaluation import AGENT_TABLE_HEADER, agent_table_row, pool_evaluations
from gantree.errors import GantreeError, UsageError
from gantree.files import atomic_write_json, atomic_write_text
from gantree.locks import writer_lock


def _pool(out: Path, folders: list[str], ignore: tuple[str, ...]) -> str:
    """Write the pooled row of ``folders`` to ``out`` (refused where ``out`` holds an evaluation, finished
    or partial, or another writer); returns its table line."""
    for name in ("evaluation.json", "episodes.jsonl"):
        if (out / name).exists():
            raise UsageError(f"{out} already holds {name}; remove it or choose another folder")
    result = pool_evaluations(folders, ignore=ignore)  # checked before anything is written
    line = agent_table_row(result)
    out.mkdir(parents=True, exist_ok=True)
    with writer_lock(out, "agents_table --pool"):
        atomic_write_json(out / "evaluation.json", result)
        atomic_write_text(out / "evaluation.md", AGENT_TABLE_HEADER + line + "\n")
    return line


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", help="evaluation folders")
    parser.add_argument("--pool", type=Path, help="pool the folders' games into one row written here")
    parser.add_argument("--ignore", action="append", default=[],
                        help="with --pool: agent_path or dynamics, a file path allowed to differ in logs from before "
                             "the files' digests were recorded (repeatable)")
    parser.add_argument("--name-folders", action="store_true",
                        help="end each row's agent cell with its folder's name in brackets")
    parser.add_argument("--write-md", action="store_true",
                        help="write each folder's evaluation.md again from its evaluation.json")
    args = parser.parse_args(argv)
    if args.write_md and args.pool is not None:
        print("error: --write-md and --pool are two jobs; run them one at a time", file=sys.stderr)
        return 2
    if args.pool is not None:
        try:
            line = _pool(args.pool, args.folders, tuple(args.ignore))
        except GantreeError as error:  # a usage error or another writer
            print(f"error: {error}", file=sys.stderr)
            return 2
        print(AGENT_TABLE_HEADER + line)
        return 0
    folders = [Path(f) for f in args.folders if (Path(f) / "evaluation.json").is_file()]
    rows = [agent_table_row(json.loads((f / "evaluation.json").read_text())) for f in folders]
    if args.write_md:
        try:
            for folder, row in zip(folders, rows):
                with writer_lock(folder, "agents_table --write-md"):
                    atomic_write_text(folder / "evaluation.md", AGENT_TABLE_HEADER + row + "\n")
        except GantreeError as error:  # another writer (an evaluation still running there), or a full disk
            print(f"error: {error}", file=sys.stderr)
            return 2
    if not rows:
        print("no evaluation.json in the folders given", file=sys.stderr)
        return 1
    if args.name_folders:
        rows = [_name_folder(row, folder) for row, folder in zip(rows, folders)]
    print(AGENT_TABLE_HEADER + "\n".join(rows))
    return 0


def _name_folder(row: str, folder: Path) -> str:
    """``row`` (``| game | agent | ...``) with ``[folder name]`` at the end of its agent cell."""
    cells = row.split(" | ")
    cells[1] += f" [{folder.name}]"
    return " | ".join(cells)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
