"""Summarise the finished games of a partial `gantree evaluate` beside a DQN row's games of the same numbers.

    python scripts/partial_games.py results/breakout/agents/tree-planning-d1 [--dqn results/breakout/agents/dqn-30]

Prints one line per finished game (score, length, cut at the cap or not, override rate) and the mean of
both rows over those games. The games are paired by env seed (game k of an evaluation with ``--seed S`` resets
with env seed S + k; a pooled DQN row lists its games' env seeds), so the two rows' games are played from the
same start; a game the DQN row did not play is an error naming its env seed. A DQN row played under other
conditions (game, protocol, no-op limit, epsilon, step cap: compare_agents.py's) is refused: its env seeds start
other games.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling compare_agents.py, also when loaded by path
from compare_agents import CONDITIONS, Played, read_played  # noqa: E402

from gantree.agent_evaluation import log_settings  # noqa: E402
from gantree.errors import UsageError  # noqa: E402


def log_lines(folder: Path) -> list[str]:
    """The lines of the game log of ``folder``, or a one-line UsageError (a ValueError)."""
    path = folder / "episodes.jsonl"
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise UsageError(f"{folder} holds no game log (episodes.jsonl)") from None
    except (OSError, UnicodeDecodeError) as error:
        raise UsageError(f"{path}: not a game log of gantree evaluate ({error})") from None
    return lines


def finished_games(lines: list[str]) -> dict[int, dict]:
    """The finished games of a game log's ``lines``, by game number."""
    games = {}
    for line in lines[1:]:
        try:
            record = json.loads(line)
        except ValueError:
            continue  # a line cut short by a kill
        games[int(record["episode"])] = record
    return games


def check_alike(folder: Path, head: dict, dqn: Played) -> None:
    """A one-line ValueError where the DQN row's games were played otherwise than the row's (``head``: its game
    log's settings; compare_agents.py's checks: the game and protocol, and each of its CONDITIONS where both
    record it)."""
    env = head.get("settings") if isinstance(head.get("settings"), dict) else {}
    mine = {"game": env.get("game"), "protocol": env.get("protocol"), "noop_max": head.get("noop_max"),
            "epsilon": head.get("epsilon"), "max_episode_steps": env.get("max_episode_steps")}
    theirs = {"game": dqn.game, "protocol": dqn.protocol, **dqn.conditions}
    differ = [f"{key} {mine[key]} / {theirs[key]}" for key in ("game", "protocol", *CONDITIONS)
              if mine[key] is not None and theirs[key] is not None and mine[key] != theirs[key]]
    if differ:
        raise ValueError(f"{folder} and {dqn.folder} were played under other conditions ({', '.join(differ)}): "
                         "their env seeds start other games")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("row", type=Path)
    parser.add_argument("--dqn", type=Path, default=None, help="a finished DQN row (evaluation.json) to compare with")
    args = parser.parse_args(argv)
    try:
        lines = log_lines(args.row)
        head = log_settings(args.row / "episodes.jsonl", lines)
        games, seed = finished_games(lines), int(head.get("seed", 0))
        dqn = None
        if args.dqn:
            played = read_played(args.dqn, minimum=1)  # games are paired one by one
            check_alike(args.row, head, played)
            dqn = dict(zip(played.env_seeds, played.scores.tolist(), strict=True))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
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
        fingerprints = [games[k].get("game_sha1") for k in games]  # logs from before fingerprints lack them
        print(line + (f"; {len(set(fingerprints))} distinct" if None not in fingerprints else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
