#!/usr/bin/env bash
# Pong, issue 13 lever 2a (value-consistent model): pretrained/pong/gan-agent.pt fine-tuned with the
# value-consistency loss (--value-weight 300, the frozen pretrained/pong/dqn.pt) beside the pixel and
# adversarial losses, on the DQN's own play (the counterfactual collection's trajectory; its sibling frames
# are not used here), 1,500 iterations, one thread: the same data and budget as train_gan_cfpixel.sh, so
# the two levers compare on the benchmark. Run from the repository root; resumable (rerun it).
set -e
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
R=~/gantree-runs/models/pong-gan-value
extra=(--init-from pretrained/pong/gan-agent.pt); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data ~/gantree-runs/data/pong-agent-30k-cf --out $R \
    --model gan --preset cpu --value-weight 300 --value-agent pretrained/pong/dqn.pt --iterations 1500 \
    --eval-every 250 --no-progress "${extra[@]}"
# then: gantree eval-planner --states ~/gantree-runs/bench/states-pong-paper --out OUT --dynamics $R/model.pt --depth 1 --quiet
