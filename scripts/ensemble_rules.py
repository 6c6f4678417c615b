"""Decision rules over an ensemble of learned models, on the offline planning benchmark's states.

    python scripts/ensemble_rules.py --states STATES --depth 1 --out OUT \
        --dynamics pretrained/breakout/planning.pt results/breakout/planner-benchmark/sibling-reader/model.pt

Each model's tree is run alone from every state (every n-th with ``--every``; w = 1, tau = 0, as ``gantree eval-planner`` does; the
root values are kept in OUT/values-<model digest>-d<depth>.npz, so another run over some of the same models
in the same OUT plans nothing again; ``--values-from`` takes them from earlier ``gantree eval-planner`` outputs on
the same state set and ``--every``, matched by model digest, depth and precision as eval-planner's own). Then,
fitted on the fit split (even games) and reported on the test split (odd games), against the oracle tree
at the same depth:

- ``member k``: each model alone with its fitted (w, tau): ``gantree eval-planner``'s fitted row;
- ``mean``: the members' root values averaged, then a fitted (w, tau);
- ``consensus``: every member's fitted rule, and an override of the DQN only where all of them pick the
  same other action (else the DQN's action);
- ``widened``: the averaged values with a trust margin widened where the members disagree: the best
  action replaces the DQN's only when its score margin over the DQN's action exceeds tau + k * (the
  members' standard deviation of that margin); (w, tau, k) fitted.

Writes OUT/ensemble.json and OUT/ensemble.md (a markdown table with benchmark.md's columns) and prints it;
ensemble.json also holds each rule's figures on the fit split.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gantree.agents import load_agent
from gantree.benchmark_table import by_value_cell, overrides_cell, precision_cell, share_cell
from gantree.errors import GantreeError, UsageError
from gantree.files import atomic_write_json, atomic_write_text
from gantree.planner_benchmark import (
    BLENDS,
    TOLERANCES,
    BenchmarkedSearch,
    EarlierValues,
    PlannerValues,
    benchmark_precision,
    best_rule,
    decision_metrics,
    fit_rule,
    load_states,
    model_digest,
    plan_states,
    select_states,
    states_digest,
)
from gantree.planning.rule import choose_actions, decision_scores
from gantree.provenance import git_revision
from gantree.shipped import model_file_digest

SPREADS = (0.0, 0.5, 1.0, 2.0, 4.0)
"""The grid of k, the disagreement multiplier of the widened rule."""


def member_values(states, qnet, dynamics: str, depth: int, out: Path, agent_file: str, every: int = 1,
                  earlier: Sequence[EarlierValues] = ()) -> PlannerValues:
    """The tree's root values over ``dynamics`` from every state: from an ``earlier`` benchmark that planned
    this model file at this depth in fp32, else cached in ``out``, by the model's and the agent's digests, the
    state set's, the depth and the precision (``every``: the states are every n-th of the set)."""
    if earlier:  # the fp32 tree alone (w = 1, tau = 0), as planned below on a CPU without bf16
        digest = model_digest(dynamics)  # read only where there is somewhere to look it up
        for benchmark in earlier:
            found = benchmark.find(dynamics, digest, depth, "tree", {}, "fp32")
            if found is not None:
                return found
    key = {"dynamics_sha1": model_file_digest(dynamics, "dynamics"), "depth": depth,
           "states": states_digest(states), "agent_sha1": model_file_digest(agent_file, "agent"), "precision": benchmark_precision(None),
           **({"every": every} if every > 1 else {})}  # another agent, state set or precision plans again
    cache = out / f"values-{key['dynamics_sha1']}-d{depth}.npz"
    if cache.exists():
        stored = np.load(cache, allow_pickle=False)
        if json.loads(str(stored["key"])) == key:
            return PlannerValues(Path(dynamics).stem, depth, stored["values"], float(stored["q_scale"]),
                                 str(stored["mode"]), float(stored["ms"]))
    values = plan_states(states, qnet, BenchmarkedSearch(dynamics, depth), Path(agent_file), progress=True)
    np.savez(cache, key=json.dumps(key), values=values.values, q_scale=values.q_scale, mode=values.value_mode,
             ms=values.ms_per_decision)
    return values


def scores_of(states, values: PlannerValues, blend: float) -> np.ndarray:
    return decision_scores(states.q.astype(np.float64), values.values, blend, values.q_scale)


def widened_actions(member_scores: np.ndarray, greedy: np.ndarray, tau: float, spread: float) -> np.ndarray:
    """member_scores [M, S, A] -> int [S]: the mean's best action where its margin over the DQN's action
    exceeds tau + spread * (the members' std of that margin), else the DQN's action."""
    mean = member_scores.mean(axis=0)
    best = choose_actions(mean, greedy, 0.0)
    rows = np.arange(len(greedy))
    margins = member_scores[:, rows, best] - member_scores[:, rows, greedy]  # [M, S]
    trusted = margins.mean(axis=0) > tau + spread * margins.std(axis=0)
    return np.where(trusted, best, greedy)


def fit_widened(states, members: list[PlannerValues], oracle: np.ndarray, index: np.ndarray):
    greedy = states.greedy[index]

    def candidates():
        for blend in BLENDS:
            member_scores = np.stack([scores_of(states, m, blend)[index] for m in members])
            for tau in TOLERANCES:
                for spread in SPREADS:
                    yield (blend, tau, spread), widened_actions(member_scores, greedy, tau, spread)

    return best_rule(candidates(), greedy, oracle[index])


def rules(states, members: list[PlannerValues], oracle: np.ndarray) -> list[dict]:
    """Every rule's actions in all states, fitted on the fit split; each row holds the test split's figures
    and, under ``fit``, the fit split's."""
    fit, test = states.split("fit"), states.split("test")
    greedy = states.greedy
    chosen = {"DQN alone": greedy}
    member_choices = []
    for k, member in enumerate(members):
        blend, tau = fit_rule(states, member, oracle, fit)
        member_choices.append(choose_actions(scores_of(states, member, blend), greedy, tau))
        chosen[f"member {k} ({member.model}): w {blend:g}, tau {tau:g}"] = member_choices[-1]
    mean = PlannerValues("mean", members[0].depth, np.mean([m.values for m in members], axis=0),
                         members[0].q_scale, members[0].value_mode, sum(m.ms_per_decision for m in members))
    blend, tau = fit_rule(states, mean, oracle, fit)
    chosen[f"mean: w {blend:g}, tau {tau:g}"] = choose_actions(scores_of(states, mean, blend), greedy, tau)
    choices = np.stack(member_choices)
    chosen["consensus of the members' fitted rules"] = np.where((choices == choices[0]).all(axis=0), choices[0],
                                                                greedy)
    blend, tau, spread = fit_widened(states, members, oracle, fit)
    member_scores = np.stack([scores_of(states, m, blend) for m in members])
    chosen[f"widened: w {blend:g}, tau {tau:g}, k {spread:g}"] = widened_actions(member_scores, greedy, tau, spread)
    return [{"rule": rule, **decision_metrics(actions[test], greedy[test], oracle[test]),
             "fit": decision_metrics(actions[fit], greedy[fit], oracle[fit])} for rule, actions in chosen.items()]


def table(rows: list[dict]) -> str:
    lines = ["| rule | agreement | regret (x DQN) | opportunity: picks oracle's | risk: keeps | overrides | "
             "override precision |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        ratio = row["regret_ratio"]
        lines.append(f"| {row['rule']} | {share_cell(row['agreement'])} | {row['regret']:.4f} "
                     f"({'-' if ratio is None else f'{ratio:.2f}x'}) | {by_value_cell(row, 'opportunity')} | "
                     f"{by_value_cell(row, 'risk')} | {overrides_cell(row)} | {precision_cell(row)} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=Path, required=True, help="a state set of gantree eval-planner")
    parser.add_argument("--dynamics", nargs="+", required=True, help="two or more dynamics checkpoints")
    parser.add_argument("--depth", type=int, default=1)
    parser.add_argument("--every", type=int, default=1, help="every n-th state of the set (as eval-planner's)")
    parser.add_argument("--agent", help="the agent whose Q-network plans (default: the state set's)")
    parser.add_argument("--values-from", type=Path, nargs="+", default=[],
                        help="earlier gantree eval-planner --out folders on the same states and --every: their "
                             "fp32 root values of a member are used instead of planning it")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        if len(args.dynamics) < 2:
            raise UsageError("an ensemble needs two or more --dynamics")
        states = select_states(load_states(args.states), args.every, [args.depth], args.states)
        agent_file = args.agent or states.meta["config"]["agent"]
        qnet = load_agent(agent_file).qnet
        earlier = [EarlierValues(folder, states, args.every) for folder in args.values_from]
        args.out.mkdir(parents=True, exist_ok=True)
        members = [member_values(states, qnet, d, args.depth, args.out, agent_file, args.every, earlier)
                   for d in args.dynamics]
        rows = rules(states, members, states.oracle[args.depth])
    except GantreeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    atomic_write_json(args.out / "ensemble.json", {"states": str(args.states), "depth": args.depth,
                                                   "dynamics": args.dynamics, "agent": agent_file, "rows": rows,
                                                   "command": shlex.join(["python", "scripts/ensemble_rules.py", *argv]),
                                                   "git_revision": git_revision()})
    text = (f"{len(states.split('test'))} held-out states of {args.states} (fit split: "
            f"{len(states.split('fit'))}), depth {args.depth}, agent {agent_file}, members: "
            f"{', '.join(args.dynamics)}\n\n{table(rows)}\n")
    atomic_write_text(args.out / "ensemble.md", text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
