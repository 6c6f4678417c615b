#!/bin/bash
# Figure 5 (Pong), one run of `gantree train-agent` per variant and seed: the settings of
# configs/pong-figure5.toml's [agents] section, the tree's GAN = pretrained/pong/gan.pt (trained on
# random-policy frames only, so no agent's experience leaks into the comparison). Runs go to
# $RUNS (default ~/gantree-runs/figure5). Re-run the same line to resume a stopped run (exact:
# the replay buffer is in the checkpoints; SIGTERM / Ctrl-C writes one before stopping).
#
#   results/pong/figure5/run.sh VARIANT SEED      VARIANT: dqn | dqn+tree | dqn+oracle-tree
#
# Each run is one thread; two side by side use the 2-core machine. Then:
#   python scripts/figure5.py $RUNS/*/ --out results/pong/figure5
set -e
cd "$(dirname "$0")/../../.."
variant=$1; seed=$2
runs=${RUNS:-$HOME/gantree-runs/figure5}
out=$runs/$variant-seed$seed
[ -f "$out/summary.json" ] && { echo "$out complete"; exit 0; }
case $variant in
  dqn) planner="--planner none" ;;
  dqn+tree) planner="--planner tree --depth 1 --dynamics pretrained/pong/gan.pt" ;;
  dqn+oracle-tree) planner="--planner tree --depth 1 --dynamics oracle" ;;
  *) echo "unknown variant $variant (dqn, dqn+tree, dqn+oracle-tree)" >&2; exit 2 ;;
esac
resume=""; [ -f "$out/config.json" ] && resume="--resume"
OMP_NUM_THREADS=1 exec nice -n 10 .venv/bin/gantree train-agent --game pong --out "$out" --seed "$seed" \
  --agent-steps 250000 --n-step 3 --learning-starts-agent-steps 20000 --buffer-agent-steps 250000 \
  --epsilon-fraction 0.1 --eval-every-agent-steps 25000 --eval-episodes 5 --save-replay \
  --checkpoint-minutes 15 --no-progress $planner $resume
