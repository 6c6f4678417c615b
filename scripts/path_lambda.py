"""A lambda-return over the depth-2 tree's path, on the offline planning benchmark's states.

    python scripts/path_lambda.py --states STATES --dynamics MODEL.pt --every 2 --out OUT

The depth-2 tree scores first action ``a`` by its best leaf, ``V2(a) = max_a2 max Q(s2(a, a2), .)``. A
model-based value expansion instead mixes the estimates of every horizon along the path: with the depth-1
node's own value ``V1(a) = max Q(s1(a), .)`` (the model's first predicted frame, read by the same Q-network
or the model's value reader), the root value is

    R_lambda(a) = (1 - lambda) V1(a) / gamma + lambda V2(a)

in the tree's units (undiscounted leaf values; ``V1 / gamma`` puts the depth-1 value there). lambda = 1 is the
tree (``gantree eval-planner``'s values, reproduced), lambda = 0 the depth-1 tree over the same model's first
step. Each state's leaf values and V1 are planned once (the tree alone, w = 1, tau = 0) and kept in
OUT/values.npz (a rerun with the same OUT plans nothing); then, for every lambda of the grid, the blend w and
trust margin tau are fitted on the fit split (even games) and every rule is reported on the test split (odd
games), against the oracle tree at depth 2 with the decision figures of ``gantree eval-planner``; the last row
fits (w, tau, lambda) together. Writes OUT/path-lambda.json and OUT/path-lambda.md and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from gantree.agents import load_agent
from gantree.benchmark_table import by_value_cell, overrides_cell, precision_cell, share_cell
from gantree.errors import GantreeError, UsageError
from gantree.files import atomic_write, atomic_write_json, atomic_write_text
from gantree.planner_benchmark import (
    BLENDS,
    TOLERANCES,
    BenchmarkedSearch,
    benchmark_planner,
    best_rule,
    decision_metrics,
    load_states,
    select_states,
    states_digest,
)
from gantree.planning.rule import choose_actions, decision_scores
from gantree.progress import progress_bar
from gantree.provenance import git_revision
from gantree.shipped import model_file_digest

LAMBDAS = (0.0, 0.25, 0.5, 0.75, 1.0)
"""The grid of lambda, the weight of the depth-2 leaf against the depth-1 node."""
DEPTH = 2


def past_frames(frames: np.ndarray, q_history: int) -> np.ndarray:
    """The last ``q_history - 1`` of a state's real frames: the Q-network's input before a predicted frame."""
    keep = q_history - 1
    return frames[len(frames) - keep:]  # explicit: frames[-keep:] would be every frame at keep 0


def plan_paths(states, qnet, dynamics: str, agent_file: str, bf16: bool) -> dict[str, np.ndarray]:
    """Per state: the tree's leaf values float64 [S, A, A] and the depth-1 nodes' V1 float64 [S, A]."""
    name, _, search = benchmark_planner(states, qnet, BenchmarkedSearch(dynamics, DEPTH, bf16=bf16), Path(agent_file))
    count, actions = len(states), qnet.cfg.num_actions
    leaves, first = np.zeros((count, actions, actions)), np.zeros((count, actions))
    seconds = []
    bar = progress_bar(count, f"{name} tree d=2 paths", "state", enabled=True)
    for s in range(count):
        past = states.actions[s, states.actions.shape[1] - search.actions_kept:] if search.actions_kept else None
        plan = search.plan(states.frames[s], past)
        if plan.value_mode != "q":
            raise UsageError(f"{dynamics} predicts rewards: this script scores the nodes by Q alone (value mode q)")
        leaves[s] = plan.leaf_values.view(actions, actions).numpy()
        history = torch.from_numpy(past_frames(states.frames[s], search.config.q_history))
        stacks = torch.cat([history[None].expand(actions, *history.shape), plan.first_frames[:, None]], dim=1)
        first[s] = search.inputs.q(stacks, predicted=True).double().amax(dim=1).numpy()
        seconds.append(plan.seconds)
        bar.update(1)
    bar.close()
    return {"leaves": leaves, "first": first, "gamma": np.float64(search.config.gamma),
            "ms": np.float64(1e3 * np.median(seconds))}


def root_values(paths: dict[str, np.ndarray], lam: float) -> np.ndarray:
    """R_lambda float64 [S, A] (the module docstring)."""
    return (1.0 - lam) * paths["first"] / float(paths["gamma"]) + lam * paths["leaves"].max(axis=2)


def rules(states, paths: dict[str, np.ndarray]) -> list[dict]:
    """For every lambda: its fitted (w, tau) and the test figures; then (w, tau, lambda) fitted together."""
    oracle, q = states.oracle[DEPTH], states.q.astype(np.float64)
    q_scale = float(paths["gamma"]) ** DEPTH
    fit, test = states.split("fit"), states.split("test")

    def chosen(lam: float, blend: float, tau: float, index: np.ndarray) -> np.ndarray:
        scores = decision_scores(q[index], root_values(paths, lam)[index], blend, q_scale)
        return choose_actions(scores, states.greedy[index], tau)

    def candidates(lams):
        for lam in lams:
            values = root_values(paths, lam)[fit]  # once per lambda, not per blend
            for blend in BLENDS:
                scores = decision_scores(q[fit], values, blend, q_scale)
                for tau in TOLERANCES:  # the setting's last entry: a tie prefers the larger lambda
                    yield (blend, tau, 1.0 - lam), choose_actions(scores, states.greedy[fit], tau)

    rows = []
    for lams, label in [*(((lam,), f"lambda {lam:g}") for lam in LAMBDAS), (LAMBDAS, "lambda fitted")]:
        blend, tau, rest = best_rule(candidates(lams), states.greedy[fit], oracle[fit])
        lam = 1.0 - rest
        figures = {split: decision_metrics(chosen(lam, blend, tau, index), states.greedy[index], oracle[index])
                   for split, index in (("test", test), ("fit", fit))}
        strict = decision_metrics(chosen(lam, 1.0, 0.0, test), states.greedy[test], oracle[test])
        rows.append({"rule": f"{label}: w {blend:g}, tau {tau:g}" + (f", lambda {lam:g}" if len(lams) > 1 else ""),
                     "lambda": lam, "blend": blend, "tie_tolerance": tau, "strict_test": strict, **figures})
    return rows


def ratio_cell(figures: dict) -> str:
    return "-" if figures["regret_ratio"] is None else f"{figures['regret_ratio']:.2f}x"


def table(rows: list[dict]) -> str:
    lines = ["| rule (fitted on the fit split) | agreement | regret (x DQN) | fit games | pure tree (w 1, tau 0) | "
             "opportunity: picks oracle's | risk: keeps | overrides | override precision |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        test, fit, strict = row["test"], row["fit"], row["strict_test"]
        lines.append(f"| {row['rule']} | {share_cell(test['agreement'])} | {test['regret']:.4f} "
                     f"({ratio_cell(test)}) | {ratio_cell(fit)} | {ratio_cell(strict)} | "
                     f"{by_value_cell(test, 'opportunity')} | {by_value_cell(test, 'risk')} | {overrides_cell(test)} | "
                     f"{precision_cell(test)} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=Path, required=True, help="a state set of gantree eval-planner")
    parser.add_argument("--dynamics", required=True, help="a dynamics checkpoint")
    parser.add_argument("--every", type=int, default=1, help="every n-th state of the set (as eval-planner's)")
    parser.add_argument("--agent", help="the agent whose Q-network plans (default: the state set's)")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=False,
                        help="the model in bf16 (default: fp32)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        states = select_states(load_states(args.states), args.every, [DEPTH], args.states)
        agent_file = args.agent or states.meta["config"]["agent"]
        key = json.dumps({"dynamics_sha1": model_file_digest(args.dynamics, "dynamics"),
                          "agent_sha1": model_file_digest(agent_file, "agent"),
                          "states": states_digest(states), "every": args.every, "bf16": args.bf16})
        cache = args.out / "values.npz"
        paths = dict(np.load(cache)) if cache.exists() else None
        if paths is not None and str(paths.pop("key")) != key:
            raise UsageError(f"{cache} holds another model's, agent's or state set's values; choose another --out")
        if paths is None:
            paths = plan_paths(states, load_agent(agent_file).qnet, args.dynamics, agent_file, args.bf16)
            args.out.mkdir(parents=True, exist_ok=True)
            atomic_write(cache, lambda handle: np.savez_compressed(handle, key=key, **paths))
        rows = rules(states, paths)
    except GantreeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    atomic_write_json(args.out / "path-lambda.json", {"states": str(args.states), "every": args.every,
                                                      "dynamics": args.dynamics, "agent": agent_file,
                                                      "ms_per_decision": float(paths["ms"]), "rows": rows,
                                                      "command": "python scripts/path_lambda.py " + " ".join(argv),
                                                      "git_revision": git_revision()})
    text = (f"{len(states.split('test'))} held-out states of {args.states} (every {args.every}; fit split: "
            f"{len(states.split('fit'))}), depth 2 over {args.dynamics}, agent {agent_file}, "
            f"{float(paths['ms']):.0f} ms per decision\n\n{table(rows)}\n")
    atomic_write_text(args.out / "path-lambda.md", text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
