"""Does the offline planning benchmark predict game scores? Its regret beside the agent rows played.

    python scripts/benchmark_vs_play.py     # the table of results/benchmark-vs-play.md

Each pair below names one decision rule as the benchmark measured it (a ``gantree eval-planner`` json and
its row: model, depth, rule; or a rule of ``scripts/ensemble_rules.py``'s json) and the ``gantree evaluate``
folders that played the same rule, with the DQN's folder on the same games and protocol. The table gives,
per pair, the held-out regret (x the DQN's) and override rate offline, and the score, its gain over the DQN
and the override rate in play; then, per game and protocol, Spearman's rank correlation between the regret
and the gain over those rows (a benchmark that predicts play has it strongly negative). Within one game and
protocol each rule is one point, measured against one DQN row; rows of other protocols are not pooled (a rule
played under two protocols would count twice with one regret), nor are regrets measured on state sets of
another protocol (a sticky-action set's regrets and a paper-protocol set's are not on one scale).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
BENCH = {"breakout": "results/breakout/planner-benchmark", "pong": "results/pong/planner-benchmark",
         "beam_rider": "results/beam_rider/planner-benchmark", "ms_pacman": "results/ms_pacman/planner-benchmark"}

# (game, rule, benchmark json, row (dynamics path, depth) or None for an ensemble json, rule key, state set,
#  [(agent folder, DQN folder, protocol)])
PAIRS = [
    ("breakout", "tree d=1 over copy-last, ties 0.02", "benchmark.json", ("copy", 1), "tree_ties_0.02",
     "DQN's play", [("tree-copy-d1", "dqn", "paper")]),
    ("breakout", "tree d=1 over gan.pt, ties 0.02", "benchmark.json", ("pretrained/breakout/gan.pt", 1),
     "tree_ties_0.02", "DQN's play", [("tree-gan-d1", "dqn", "paper"),
                                      ("tree-gan-d1-machado", "dqn-machado", "machado")]),
    ("breakout", "tree d=1 over gan.pt, fitted w 0.7, tau 0 (planning.pt)", "benchmark.json",
     ("pretrained/breakout/gan.pt", 1), "fitted", "DQN's play",
     [("tree-planning-d1-machado", "dqn-machado-30", "machado")]),
    ("breakout", "consensus of planning.pt and l2.pt", "ensemble/pair.json", None,
     "consensus of the members' fitted rules", "DQN's play",
     [("consensus-planning-l2-d1", "dqn-30", "paper"),
      ("consensus-planning-l2-d1-machado", "dqn-machado-30", "machado"),
      ("consensus-planning-l2-d1-eps0.01", "dqn-30-eps0.01", "paper, epsilon 0.01")]),
    ("breakout", "tree d=2 over gan.pt, fitted w 0.7, tau 0.01", "mcts-every2/tree-every2.json",
     ("pretrained/breakout/gan.pt", 2), "fitted", "DQN's play, every 2nd",
     [("tree-gan-blend-d2-machado", "dqn-machado-30", "machado"),
      ("tree-gan-blend-d2-eps0.01", "dqn-30-eps0.01", "paper, epsilon 0.01")]),
    ("pong", "tree d=1 over copy-last, ties 0.02", "twenty-games/copy-d1.json", ("copy", 1), "tree_ties_0.02",
     "20 games", [("tree-copy-d1", "dqn", "paper")]),
    ("pong", "tree d=1 over gan-fast.pt, ties 0.02", "benchmark-d1.json", ("pretrained/pong/gan-fast.pt", 1),
     "tree_ties_0.02", "8 games", [("tree-gan-fast-d1", "dqn", "paper")]),
    ("pong", "tree d=1 over gan-agent.pt, ties 0.02", "benchmark-d1.json", ("pretrained/pong/gan-agent.pt", 1),
     "tree_ties_0.02", "8 games", [("tree-gan-agent-d1", "dqn", "paper")]),
    ("pong", "tree d=2 over gan-fast.pt, ties 0.02", "benchmark-d2.json", ("pretrained/pong/gan-fast.pt", 2),
     "tree_ties_0.02", "8 games, every 4th", [("tree-gan-fast-d2", "dqn", "paper")]),
    ("pong", "tree d=2 over gan-agent.pt, ties 0.02", "twenty-games/benchmark.json",
     ("pretrained/pong/gan-agent.pt", 2), "tree_ties_0.02", "20 games, every 2nd",
     [("tree-gan-agent-d2", "dqn", "paper")]),
    ("pong", "tree d=2 over gan-agent.pt, fitted w 0.5, tau 0.001 (planning.pt)", "twenty-games/benchmark.json",
     ("pretrained/pong/gan-agent.pt", 2), "fitted", "20 games, every 2nd",
     [("tree-planning-d2-games-0-9", "dqn", "paper"),
      ("tree-planning-d2-machado-pooled20", "dqn-machado-pooled20", "machado")]),
    # its benchmark and games ran on a copy of cf-pair/model-250.pt under ~/gantree-runs, the path the json holds
    ("pong", "tree d=2 over cf-pair (250), fitted w 0.8, tau 0", "cf-pair/twenty-d2.json",
     ("/root/gantree-runs/exports/cfpair-250.pt", 2), "fitted", "20 games, every 2nd",
     [("tree-cfpair-d2-machado", "dqn-machado", "machado")]),
    # benchmarked on the sticky-action state set (pong-machado-20), the rule given, not fitted there
    ("pong", "tree d=2 over multistep (250), planning.pt's rule w 0.5, tau 0.001", "multistep/machado-d2-rules/benchmark.json",
     ("results/pong/planner-benchmark/multistep/model-250.pt", 2), "given 1", "20 sticky games, every 2nd",
     [("tree-multistep-d2-machado-pooled30", "dqn-machado-pooled30", "machado")]),
    ("pong", "tree d=2 over multistep (250), planning.pt's rule w 0.5, tau 0.001", "multistep/twenty-d2-rules/benchmark.json",
     ("results/pong/planner-benchmark/multistep/model-250.pt", 2), "given 1", "20 games, every 2nd",
     [("tree-multistep-d2", "dqn", "paper")]),
    ("pong", "tree d=2 over cf-pair + multistep (250), w 0.7, tau 0", "cfpair-multistep/machado-d2-rules/benchmark.json",
     ("results/pong/planner-benchmark/cfpair-multistep/model-250.pt", 2), "given 3", "20 sticky games, every 2nd",
     [("tree-cfpair-multistep-d2-machado-pooled", "dqn-machado", "machado")]),
    ("beam_rider", "tree d=1 over gan.pt, ties 0.02", "benchmark.json", ("pretrained/beam_rider/gan.pt", 1),
     "tree_ties_0.02", "20 games", [("tree-gan-d1", "dqn", "paper")]),
    # played in bf16 (a CPU with native bf16), benchmarked in fp32
    ("beam_rider", "tree d=1 over gan-agent.pt, ties 0.02", "benchmark.json", ("pretrained/beam_rider/gan-agent.pt", 1),
     "tree_ties_0.02", "20 games", [("tree-gan-agent-d1", "dqn", "paper")]),
    ("beam_rider", "tree d=1 over gan.pt, fitted w 0.5, tau 0.001 (planner-benchmark/planning.pt)", "benchmark.json",
     ("pretrained/beam_rider/gan.pt", 1), "fitted", "20 games", [("tree-fitted-d1-pooled", "dqn", "paper"),
                                                     ("tree-fitted-d1-machado-pooled", "dqn-machado", "machado")]),
    # the model of planner-benchmark/counterfactual-w3/ (model.pt there), benchmarked from its run's folder
    ("beam_rider", "tree d=1 over gan-cf-w3, fitted w 0.6, tau 0", "counterfactual-w3/benchmark.json",
     ("/root/gantree-runs/models/beam_rider-gan-cf-w3-1500.pt", 1), "fitted", "20 games",
     [("tree-cf-w3-fitted-d1-pooled", "dqn", "paper")]),
    ("ms_pacman", "tree d=2 over gan.pt, ties 0.02", "benchmark.json", ("pretrained/ms_pacman/gan.pt", 2),
     "tree_ties_0.02", "22 games, every 2nd", [("tree-gan-d2", "dqn", "paper")]),
    ("ms_pacman", "tree d=2 over gan-agent.pt, ties 0.02", "benchmark.json", ("pretrained/ms_pacman/gan-agent.pt", 2),
     "tree_ties_0.02", "22 games, every 2nd", [("tree-gan-agent-d2", "dqn", "paper")]),
    ("ms_pacman", "tree d=2 over gan.pt, fitted w 0.5, tau 0 (planner-benchmark/planning.pt)", "benchmark.json",
     ("pretrained/ms_pacman/gan.pt", 2), "fitted", "22 games, every 2nd", [("tree-fitted-d2-pooled", "dqn", "paper")]),
]


def benchmark_json(game: str, file: str) -> dict:
    return json.loads((ROOT / BENCH[game] / file).read_text())


def benchmark_figures(game: str, file: str, row: tuple[str, int] | None, rule: str) -> dict:
    """The held-out figures of one rule in a benchmark json."""
    result = benchmark_json(game, file)
    if row is None:  # scripts/ensemble_rules.py: one row per rule, by name
        return next(r for r in result["rows"] if r["rule"] == rule)
    found = next(r for r in result["rows"] if (r["dynamics"], r["depth"]) == row)
    return found["test"][rule]


def evaluation(game: str, folder: str) -> dict:
    return json.loads((ROOT / "results" / game / "agents" / folder / "evaluation.json").read_text())


def same_games_mean(played: dict, dqn: dict) -> float:
    """The DQN's mean score over the games ``played`` holds, by env seed (game k of an evaluation with
    ``--seed s`` is env seed s + k; a pooled row lists its env seeds in ``games``): for a row stopped before
    the DQN's game count, or pooled from parts."""
    seeds = played.get("games") or [played["seed"] + k for k in range(played["episodes"])]
    dqn_seeds = dqn.get("games") or [dqn["seed"] + k for k in range(dqn["episodes"])]
    missing = sorted(set(seeds) - set(dqn_seeds))
    if missing:
        raise SystemExit(f"the DQN row (env seeds {dqn_seeds[0]}..{dqn_seeds[-1]}, {dqn['episodes']} games) does "
                         f"not hold env seeds {missing}")
    return float(sum(dqn["scores"][dqn_seeds.index(seed)] for seed in seeds) / len(seeds))


EXACT_UP_TO = 8
"""Points up to which the permutation p-value enumerates every ordering (8! = 40,320); above, 100,000 random
orderings of a fixed generator estimate it, the observed ordering counted among them ((k + 1) / (N + 1))."""


def spearman_exact(x, y) -> tuple[float, float]:
    """Spearman's rho of ``x`` and ``y`` and its two-sided permutation p-value: exact over every ordering of ``y``
    up to :data:`EXACT_UP_TO` points (the t approximation of scipy's is far off at a handful of points, e.g.
    p = 0 for rho = 1 over 3), sampled above."""
    rho = float(stats.spearmanr(x, y).statistic)
    ranks_x, ranks_y = stats.rankdata(x), stats.rankdata(y)
    if len(ranks_y) <= EXACT_UP_TO:
        orders = np.array(list(itertools.permutations(ranks_y)))
    else:
        orders = np.random.default_rng(0).permuted(np.tile(ranks_y, (100_000, 1)), axis=1)
    # Pearson's r of the ranks with every ordering at once (each ordering has the same mean and spread)
    centred_x, centred = ranks_x - ranks_x.mean(), orders - ranks_y.mean()
    perms = centred @ centred_x / (np.linalg.norm(centred_x) * np.linalg.norm(ranks_y - ranks_y.mean()))
    extreme = np.abs(perms) >= abs(rho) - 1e-12
    if len(ranks_y) <= EXACT_UP_TO:
        return rho, float(extreme.mean())
    return rho, float((extreme.sum() + 1) / (len(extreme) + 1))  # the observed order counts: never p = 0


def state_protocol(game: str, file: str, states: str) -> str:
    """The protocol of the play a pair's state set was collected from: the benchmark json's record of its
    state set, else (an ensemble json records none) its label's ("sticky" for machado)."""
    meta = benchmark_json(game, file).get("state_meta") or {}
    return meta.get("protocol") or ("machado" if "sticky" in states else "paper")


def main() -> None:
    lines = ["| game | rule | benchmark states | regret (x DQN) | overrides offline | protocol | games (distinct) "
             "| score (s.e.) | DQN, same games | gain | overrides in play |", "|" + "---|" * 11]
    by_game: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for game, name, file, row, rule, states, plays in PAIRS:
        figures = benchmark_figures(game, file, row, rule)
        for folder, dqn_folder, protocol in plays:
            played, dqn = evaluation(game, folder), evaluation(game, dqn_folder)
            dqn_mean = same_games_mean(played, dqn)
            gain = played["score_mean"] - dqn_mean
            by_game.setdefault((game, protocol, state_protocol(game, file, states)), []).append((figures["regret_ratio"], gain))
            rate = played.get("override_rate")
            sem = stats.sem(played["scores"])  # older files do not record it
            distinct = played.get("distinct_games", "not counted")
            lines.append(
                f"| {game} | {name} | {states} | {figures['regret_ratio']:.2f}x | {100 * figures['override_rate']:.1f}% "
                f"| {protocol} | {played['episodes']} ({distinct}) | {played['score_mean']:.1f} ({sem:.1f}) "
                f"| {dqn_mean:.1f} | {gain:+.1f} | {'-' if rate is None else f'{100 * rate:.1f}%'} |")
    print("\n".join(lines) + "\n")
    for (game, protocol, states), points in by_game.items():
        where = f"{game}, {protocol}, regrets on {'sticky-action' if states == 'machado' else 'paper-protocol'} states"
        if len(points) < 3:
            print(f"- {where}: {len(points)} row{'s' * (len(points) > 1)}, too few for a rank correlation")
            continue
        regret, gain = zip(*points)
        rho, p = spearman_exact(regret, gain)
        exact = "exact" if len(points) <= EXACT_UP_TO else "sampled"
        print(f"- {where}: Spearman rho(regret, gain) = {rho:.2f} over {len(points)} rules "
              f"({exact} two-sided p = {p:.2f})")


if __name__ == "__main__":
    main()
