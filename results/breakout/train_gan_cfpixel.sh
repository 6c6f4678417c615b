#!/usr/bin/env bash
# Breakout, issue 13 lever 2d (counterfactual data), as results/pong/finetune_gan.sh cfpixel on Pong: the DQN's
# epsilon-greedy play with every action's next frame (collected once), then pretrained/breakout/gan.pt
# fine-tuned with the counterfactual pixel loss (--sibling-pixel-weight 1), 1,500 iterations, one thread.
# Run from the repository root; resumable (rerun it).
set -e
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
D=~/gantree-runs/data/breakout-agent-30k-cf
R=~/gantree-runs/models/breakout-gan-cfpixel
if [ ! -e $D ]; then  # a collection stopped part way: rerun this command by hand with --resume added
    OMP_NUM_THREADS=1 .venv/bin/gantree collect --game breakout --policy agent --agent pretrained/breakout/dqn.pt \
        --epsilon 0.05 --steps 30000 --seed 7 --envs 1 --noop-max 30 --counterfactual --out $D --no-progress
fi
extra=(--init-from pretrained/breakout/gan.pt); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data $D --out $R --model gan --preset cpu --sibling-pixel-weight 1 \
    --iterations 1500 --eval-every 250 --no-progress "${extra[@]}"
# then: gantree eval-planner --states ~/gantree-runs/bench/states-breakout-paper --out OUT --dynamics $R/model.pt --depth 1 --quiet
