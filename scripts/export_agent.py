"""Export an agent training checkpoint (ckpt-*.pt) as a small model.pt (weights only), with the evaluation at its step.

    python scripts/export_agent.py RUN/checkpoints/ckpt-N.pt RUN/metrics.jsonl OUT.pt
"""
import argparse
import json
import sys
from pathlib import Path

from gantree.errors import GantreeError, UsageError
from gantree.training.checkpoint import load_checkpoint, save_checkpoint


def evaluations(metrics: Path) -> list[dict]:
    """The run's evaluation records (metrics.jsonl's "eval" events), or a one-line UsageError."""
    try:
        lines = metrics.read_text().splitlines()
    except OSError as error:
        raise UsageError(f"{metrics}: cannot read the run's metrics ({error.strerror or error})") from None
    records = []
    for line in lines:
        try:
            records.append(json.loads(line))
        except ValueError:
            continue  # a line cut short by a kill
    return [r for r in records if isinstance(r, dict) and r.get("event") == "eval"]


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="RUN/checkpoints/ckpt-N.pt")
    parser.add_argument("metrics", type=Path, help="RUN/metrics.jsonl")
    parser.add_argument("out", type=Path, help="the small model.pt to write")
    args = parser.parse_args(argv)
    try:
        state = load_checkpoint(args.checkpoint, kind="agent")
        if "counters" not in state:  # an exported model.pt keeps its step, not the run's counters
            raise UsageError(f"{args.checkpoint} is no training checkpoint (no counters): pass a "
                             "RUN/checkpoints/ckpt-N.pt")
        steps = state["counters"]["agent_steps"]
        evals = [e for e in evaluations(args.metrics) if "agent_steps" in e]
        final = next((e for e in evals if e["agent_steps"] == steps), None)
        if final is None:  # checkpoints are also written on a 10-minute timer, between evaluations
            taken = ", ".join(f"{e['agent_steps']}" for e in evals) or "none"
            raise UsageError(f"{args.checkpoint} is at agent step {steps}, where {args.metrics} holds no evaluation "
                             f"(evaluations at agent steps: {taken}); export a checkpoint taken at one of those")
        small = {"kind": "agent", "qnet": state["qnet"], "env": state["env"], "train_config": state["train_config"],
                 "weights": {k: v.contiguous() for k, v in state["weights"].items()}, "agent_steps": steps,
                 "frames": steps * state["env"]["frameskip"], "gradient_steps": state["counters"]["gradient_steps"],
                 "final_eval": json.dumps(final), "gantree_version": state["gantree_version"]}
        save_checkpoint(small, args.out)
    except GantreeError as error:
        print(f"export_agent: error: {error}", file=sys.stderr)
        return 2
    print(args.out, steps, final["score_mean"])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
