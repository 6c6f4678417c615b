"""Summarise the finished games of a partial `gantree evaluate` beside a DQN row's games of the same numbers.

    python scripts/partial_games.py results/breakout/agents/tree-planning-d1 [--dqn results/breakout/agents/dqn-30]

Prints one line per finished game (score, length, cut at the cap or not, override rate) and the mean of
both rows over those games. The games are paired by env seed (game k of an evaluation with ``--seed S`` resets
with env seed S + k; a pooled DQN row lists its games' env seeds), so the two rows' games are played from the
same start; a game the DQN row did not play is an error naming its env seed.
"""

from __future__ import annotations

import argparse
import json
import sys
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


def row_seed(folder: Path) -> int:
    """The ``--seed`` of a (partial) evaluation: its game log's settings line."""
    head = json.loads((folder / "episodes.jsonl").read_text().splitlines()[0])
    return int(head["settings"].get("seed", 0))


def dqn_scores_by_seed(folder: Path) -> dict[int, float]:
    """A finished DQN row's scores by env seed (a pooled row's ``games`` are its env seeds)."""
    data = json.loads((folder / "evaluation.json").read_text())
    seeds = data.get("games") or [int(data.get("seed", 0)) + k for k in range(len(data["scores"]))]
    return dict(zip(seeds, data["scores"], strict=True))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("row", type=Path)
    parser.add_argument("--dqn", type=Path, default=None, help="a finished DQN row (evaluation.json) to compare with")
    args = parser.parse_args(argv)
    games = finished_games(args.row)
    seed = row_seed(args.row)
    dqn = dqn_scores_by_seed(args.dqn) if args.dqn else None
    missing = [seed + k for k in sorted(games) if dqn is not None and seed + k not in dqn]
    if missing:
        print(f"error: {args.dqn} holds no game of env seed {missing[0]} (game {missing[0] - seed} of {args.row})",
              file=sys.stderr)
        return 2
    print(f"{args.row}: {len(games)} finished games")
    for k in sorted(games):
        r = games[k]
        rate = r["overrides"] / r["planned_decisions"] if r.get("planned_decisions") else float("nan")
        beside = f"; DQN {dqn[seed + k]:.0f}" if dqn is not None else ""
        print(f"game {k}: {r['score']:.0f} in {r['length']} agent steps{' (cut)' if r['truncated'] else ''}, "
              f"overrides {100 * rate:.1f}%{beside}")
    if games:
        scores = [games[k]["score"] for k in sorted(games)]
        line = f"mean {np.mean(scores):.1f} over games {sorted(games)}"
        if dqn is not None:
            line += f"; the DQN on the same env seeds {np.mean([dqn[seed + k] for k in sorted(games)]):.1f}"
        distinct = len({games[k]["game_sha1"] for k in games})
        print(line + f"; {distinct} distinct")
    return 0


if __name__ == "__main__":
    sys.exit(main())
