"""Print an agent table from the evaluation.json files `gantree evaluate` wrote.

    python scripts/agents_table.py results/breakout/agents/dqn results/breakout/agents/tree-*

One row per folder, in the order given (folders without an evaluation.json are skipped): mean and
std of the raw scores, their standard error, games (cut and distinct counts), the share of planned
decisions in which the tree overrode the DQN's own action, and ms per decision.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gantree.agent_evaluation import AGENT_TABLE_HEADER, agent_table_row


def main(folders: list[str]) -> int:
    rows = [agent_table_row(json.loads((Path(f) / "evaluation.json").read_text()))
            for f in folders if (Path(f) / "evaluation.json").is_file()]
    if not rows:
        print("no evaluation.json in the folders given", file=sys.stderr)
        return 1
    print(AGENT_TABLE_HEADER + "\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
