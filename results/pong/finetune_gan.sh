#!/usr/bin/env bash
# Pong, issue 13: pretrained/pong/gan-agent.pt fine-tuned with one joint-training lever on the DQN's play with
# every action's next frame (results/pong/planner-benchmark/README.md gives the collect command), 1,500
# iterations, one thread, the same data and budget for both levers:
#   results/pong/finetune_gan.sh cfpixel   the counterfactual pixel loss (--sibling-pixel-weight 1; lever 2d)
#   results/pong/finetune_gan.sh value     the value-consistency loss (--value-weight 300, the frozen DQN; 2a)
# Run from the repository root; resumable (rerun it).
set -e
lever=${1:?usage: results/pong/finetune_gan.sh cfpixel|value}
case $lever in
    cfpixel) loss=(--sibling-pixel-weight 1) ;;
    value) loss=(--value-weight 300 --value-agent pretrained/pong/dqn.pt) ;;
    *) echo "finetune_gan.sh: unknown lever $lever (cfpixel or value)" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
R=~/gantree-runs/models/pong-gan-$lever
extra=(--init-from pretrained/pong/gan-agent.pt); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data ~/gantree-runs/data/pong-agent-30k-cf --out $R \
    --model gan --preset cpu "${loss[@]}" --iterations 1500 --eval-every 250 --no-progress "${extra[@]}"
# then: gantree eval-planner --states ~/gantree-runs/bench/states-pong-paper --out OUT --dynamics MODEL --depth 1 --quiet
