"""Export a train-model training checkpoint (ckpt-*.pt) as a small model.pt (the generator only), loadable by
``gantree.load_dynamics`` and every command's ``--dynamics``: a model from part way through a run.

    python scripts/export_model.py RUN/checkpoints/ckpt-N.pt OUT.pt
"""
import sys
from pathlib import Path

from gantree.errors import GantreeError, UsageError
from gantree.training.checkpoint import load_checkpoint, save_checkpoint
from gantree.training.dynamics import generator_only


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    checkpoint, out = Path(argv[0]), Path(argv[1])
    if out.exists():
        raise UsageError(f"{out} exists; choose another path")
    state = load_checkpoint(checkpoint, kind="dynamics")
    save_checkpoint(generator_only(state), out)
    print(f"{out}: the {state['model']['kind']} generator at iteration {state['iteration']:,} of {checkpoint}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except GantreeError as error:  # a UsageError, or load_checkpoint's CheckpointError for a missing file
        print(f"export_model: error: {error}", file=sys.stderr)
        sys.exit(2)
