"""Export an agent training checkpoint (ckpt-*.pt) as a small model.pt (weights only), with the evaluation at its step.

    python scripts/export_agent.py RUN/checkpoints/ckpt-N.pt RUN/metrics.jsonl OUT.pt
"""
import json
import sys
from pathlib import Path

from gantree.training.checkpoint import load_checkpoint, save_checkpoint

ckpt, metrics, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
state = load_checkpoint(ckpt, kind="agent")
steps = state["counters"]["agent_steps"]
evals = [json.loads(l) for l in metrics.read_text().splitlines() if '"eval"' in l]
final = next(e for e in evals if e["agent_steps"] == steps)
small = {"kind": "agent", "qnet": state["qnet"], "env": state["env"], "train_config": state["train_config"],
         "weights": {k: v.contiguous() for k, v in state["weights"].items()}, "agent_steps": steps,
         "frames": steps * state["env"]["frameskip"], "gradient_steps": state["counters"]["gradient_steps"],
         "final_eval": json.dumps(final), "gantree_version": state["gantree_version"]}
save_checkpoint(small, out)
print(out, steps, final["score_mean"])
