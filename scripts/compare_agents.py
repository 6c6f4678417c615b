"""Compare two agents' game scores: is A above or below B beyond the noise of their games?

    python scripts/compare_agents.py results/breakout/agents/tree-fitted-d1 results/breakout/agents/dqn

Each argument is an evaluation folder of ``gantree evaluate`` (or of ``scripts/agents_table.py --pool``).
Prints each agent's games (distinct counts), mean and standard error; the difference A - B in combined
standard errors with Welch's t-test and the Mann-Whitney U test (two-sided); and, where both played games
on the same env seeds (game ``k`` of ``--seed S`` is ``env.reset(seed=S + k)``), the games paired by seed:
A above, below and level with B, and the Wilcoxon signed-rank test on the paired differences. The games are
two agents' full games from the same start, so the pairs share the no-op start and nothing after it.
Refused, with a one-line error, where the two are on different games or protocols or were played under
other conditions (no-op limit, epsilon, step cap). Where a row replays games (fewer distinct than played)
the tests still count every game: a caution line says so.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class Played:
    """One evaluation's games."""

    folder: Path
    game: str
    protocol: str
    scores: np.ndarray
    """Raw score of each game, in game order."""
    env_seeds: list[int]
    """The env seed each game reset with, in the same order."""
    distinct: int | None
    conditions: dict
    """What the games were played under besides the game and protocol (noop_max, epsilon, max_episode_steps;
    ``None`` where an older file does not record one)."""

    @property
    def sem(self) -> float:
        return float(self.scores.std(ddof=1) / np.sqrt(len(self.scores))) if len(self.scores) > 1 else float("nan")


def read_played(folder: str | Path, minimum: int = 2) -> Played:
    """The games of the evaluation in ``folder`` (its evaluation.json), or a one-line ValueError (also where it
    holds fewer than ``minimum`` games: a comparison of rows needs two each)."""
    path = Path(folder) / "evaluation.json"
    try:
        data = json.loads(path.read_text())
        scores = np.asarray(data["scores"], dtype=float)
        # a pooled row lists its games' env seeds; game k of an evaluation from --seed S is env seed S + k
        seeds = [int(k) for k in data.get("games") or []] or [int(data.get("seed", 0)) + k for k in range(len(scores))]
    except FileNotFoundError:
        raise ValueError(f"{folder}: no evaluation.json (a finished gantree evaluate folder?)") from None
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not an evaluation of gantree evaluate ({error})") from None
    if len(seeds) != len(scores):
        raise ValueError(f"{path}: not an evaluation of gantree evaluate ({len(seeds)} env seeds for {len(scores)} games)")
    if len(scores) < minimum:
        raise ValueError(f"{path}: {len(scores)} game(s); a comparison needs {minimum} or more")
    return Played(Path(folder), str(data.get("game")), str(data.get("protocol", "paper")), scores, seeds,
                  data.get("distinct_games"), {key: data.get(key) for key in CONDITIONS})


CONDITIONS = ("noop_max", "epsilon", "max_episode_steps")
"""The evaluation settings two compared rows must share (where both record them)."""


def compare(a: Played, b: Played) -> dict:
    """The figures the script prints, as numbers."""
    if (a.game, a.protocol) != (b.game, b.protocol):
        raise ValueError(f"{a.folder} is {a.game} ({a.protocol} protocol), {b.folder} {b.game} ({b.protocol}): "
                         "compare agents on one game and protocol")
    differ = [f"{key} {a.conditions[key]} / {b.conditions[key]}" for key in CONDITIONS
              if a.conditions[key] is not None and b.conditions[key] is not None and a.conditions[key] != b.conditions[key]]
    if differ:
        raise ValueError(f"{a.folder} and {b.folder} were played under other conditions ({', '.join(differ)}): "
                         "compare games played alike")
    difference = float(a.scores.mean() - b.scores.mean())
    combined = float(np.hypot(a.sem, b.sem))
    constant = a.scores.std() == 0 and b.scores.std() == 0  # e.g. two rows of all-21 Pong games
    result = {"difference": difference, "combined_sem": combined, "no_variance": bool(constant),
              # Welch's t is 0/0 without variance in either row: no test rather than nan
              "welch_p": None if constant else float(stats.ttest_ind(a.scores, b.scores, equal_var=False).pvalue),
              "mann_whitney_p": float(stats.mannwhitneyu(a.scores, b.scores, alternative="two-sided").pvalue)}
    by_seed = dict(zip(b.env_seeds, b.scores, strict=True))
    pairs = [(score, by_seed[seed]) for seed, score in zip(a.env_seeds, a.scores, strict=True) if seed in by_seed]
    if pairs:
        deltas = np.array([x - y for x, y in pairs])
        result["paired"] = {"games": len(pairs), "above": int((deltas > 0).sum()), "below": int((deltas < 0).sum()),
                            "level": int((deltas == 0).sum()),
                            "wilcoxon_p": float(stats.wilcoxon(deltas).pvalue) if np.any(deltas) else 1.0}
    return result


def describe(played: Played) -> str:
    distinct = "" if played.distinct is None else f" ({played.distinct} distinct)"
    return (f"{played.folder}: {len(played.scores)} games{distinct}, mean {played.scores.mean():,.1f}, "
            f"s.e. {played.sem:,.1f}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", help="evaluation folder of agent A")
    parser.add_argument("b", help="evaluation folder of agent B (e.g. the DQN alone)")
    args = parser.parse_args(argv)
    try:
        a, b = read_played(args.a), read_played(args.b)
        result = compare(a, b)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"A {describe(a)}\nB {describe(b)}")
    if result["no_variance"]:  # no noise to weigh the difference by: said, not printed as nan
        x, y = a.scores[0], b.scores[0]
        same = f"both rows score {x:g}" if x == y else f"A scores {x:g} and B {y:g}"
        print(f"A - B: {result['difference']:+,.1f}: {same} in every game (no variance): no standard error or "
              f"Welch test to weigh the difference by; Mann-Whitney p = {result['mann_whitney_p']:.3g}")
    else:
        print(f"A - B: {result['difference']:+,.1f} ({result['difference'] / result['combined_sem']:+.1f} combined "
              f"s.e.); Welch p = {result['welch_p']:.3g}, Mann-Whitney p = {result['mann_whitney_p']:.3g}")
    for played in (a, b):
        if played.distinct is not None and played.distinct < len(played.scores):
            print(f"caution: {played.folder} holds {played.distinct} distinct games of {len(played.scores)}; the "
                  "tests count the replayed ones as independent (the evidence is weaker than the p-values say)")
    paired = result.get("paired")
    if paired:
        print(f"paired by env seed ({paired['games']} games): A above B in {paired['above']}, below in "
              f"{paired['below']}, level in {paired['level']}; Wilcoxon signed-rank p = {paired['wilcoxon_p']:.3g}")
    else:
        print("no game of A shares an env seed with one of B: no paired comparison")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
