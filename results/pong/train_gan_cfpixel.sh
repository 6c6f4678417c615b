#!/usr/bin/env bash
# Pong, issue 13 lever 2d (counterfactual data): pretrained/pong/gan-agent.pt fine-tuned with the counterfactual
# pixel loss (--sibling-pixel-weight 1) on the DQN's play with every action's next frame, 1,500 iterations,
# one thread. The data: results/pong/planner-benchmark/README.md ("A value reader trained on sibling
# differences") gives its collect command. Run from the repository root; resumable (rerun it).
set -e
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
R=~/gantree-runs/models/pong-gan-cfpixel
extra=(--init-from pretrained/pong/gan-agent.pt); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data ~/gantree-runs/data/pong-agent-30k-cf --out $R \
    --model gan --preset cpu --sibling-pixel-weight 1 --iterations 1500 --eval-every 250 --no-progress "${extra[@]}"
# then, on the Pong benchmark's states (depth 1; depth 2 with --every 4):
# gantree eval-planner --states ~/gantree-runs/bench/states-pong-paper --out OUT --dynamics $R/model.pt --depth 1 --quiet
