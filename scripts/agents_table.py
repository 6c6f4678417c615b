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
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gantree.agent_evaluation import AGENT_TABLE_HEADER, agent_table_row, pool_evaluations
from gantree.errors import UsageError
from gantree.files import atomic_write_json, atomic_write_text


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", help="evaluation folders")
    parser.add_argument("--pool", type=Path, help="pool the folders' games into one row written here")
    parser.add_argument("--ignore", action="append", default=[],
                        help="with --pool: a game-log setting allowed to differ (repeatable)")
    args = parser.parse_args(argv)
    if args.pool is not None:
        try:
            if (args.pool / "evaluation.json").exists():
                raise UsageError(f"{args.pool} already holds evaluation.json; remove it or choose another folder")
            result = pool_evaluations(args.folders, ignore=tuple(args.ignore))
        except UsageError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        line = agent_table_row(result)
        args.pool.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.pool / "evaluation.json", result)
        atomic_write_text(args.pool / "evaluation.md", AGENT_TABLE_HEADER + line + "\n")
        print(AGENT_TABLE_HEADER + line)
        return 0
    rows = [agent_table_row(json.loads((Path(f) / "evaluation.json").read_text()))
            for f in args.folders if (Path(f) / "evaluation.json").is_file()]
    if not rows:
        print("no evaluation.json in the folders given", file=sys.stderr)
        return 1
    print(AGENT_TABLE_HEADER + "\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
