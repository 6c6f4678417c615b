"""Summarise the finished games of a partial `gantree evaluate` beside a DQN row's games of the same numbers.

    python scripts/partial_games.py results/breakout/agents/tree-planning-d1 [--dqn results/breakout/agents/dqn-30]

Prints one line per finished game (score, length, cut at the cap or not, override rate) and the mean of
both rows over those games. Game k of every evaluation with the same --seed starts from the same env seed,
so the two rows' games k are played from the same start.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def finished_games(folder: Path) -> dict[int, dict]:
    lines = (folder / "episodes.jsonl").read_text().splitlines()[1:]
    games = {}
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:
            continue  # a line cut short by a kill
        games[int(record["episode"])] = record
    return games


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("row", type=Path)
    parser.add_argument("--dqn", type=Path, default=None, help="a finished DQN row (evaluation.json) to compare with")
    args = parser.parse_args()
    games = finished_games(args.row)
    dqn = json.loads((args.dqn / "evaluation.json").read_text())["scores"] if args.dqn else None
    print(f"{args.row}: {len(games)} finished games")
    for k in sorted(games):
        r = games[k]
        rate = r["overrides"] / r["planned_decisions"] if r.get("planned_decisions") else float("nan")
        beside = f"; DQN {dqn[k]:.0f}" if dqn is not None else ""
        print(f"game {k}: {r['score']:.0f} in {r['length']} agent steps{' (cut)' if r['truncated'] else ''}, "
              f"overrides {100 * rate:.1f}%{beside}")
    if games:
        scores = [games[k]["score"] for k in sorted(games)]
        line = f"mean {np.mean(scores):.1f} over games {sorted(games)}"
        if dqn is not None:
            line += f"; the DQN on the same games {np.mean([dqn[k] for k in sorted(games)]):.1f}"
        distinct = len({games[k]["game_sha1"] for k in games})
        print(line + f"; {distinct} distinct")


if __name__ == "__main__":
    main()
