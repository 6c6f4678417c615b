#!/usr/bin/env bash
# Breakout, issue 13: pretrained/breakout/gan.pt fine-tuned with one joint-training lever on the DQN's
# epsilon-greedy play with every action's next frame (collected once per lever's data), 1,500 iterations,
# one thread, as results/pong/finetune_gan.sh on Pong:
#   results/breakout/finetune_gan.sh cfpixel           the counterfactual pixel loss (--sibling-pixel-weight 1;
#                                                      lever 2d; collect: 120,000 extra emulator steps)
#   results/breakout/finetune_gan.sh cfpair-multistep  the counterfactual loss two steps off the path
#                                                      (--sibling-horizon 2) on the same games collected again
#                                                      with 2 action pairs per step, with multi-step training
#                                                      (--horizon 2): Pong's lowest-regret single model
# Options after the lever go to train-model (e.g. --keep-checkpoints 40). Run from the repository root;
# resumable (rerun it: a stopped collect resumes, a complete one says so and stops).
set -e
lever=${1:?usage: results/breakout/finetune_gan.sh cfpixel|cfpair-multistep}
case $lever in
    cfpixel) loss=(--sibling-pixel-weight 1); D=~/gantree-runs/data/breakout-agent-30k-cf; pairs=() ;;
    cfpair-multistep) loss=(--sibling-pixel-weight 1 --sibling-horizon 2 --horizon 2)
        D=~/gantree-runs/data/breakout-agent-30k-cfpairs; pairs=(--counterfactual-pairs 2) ;;
    *) echo "finetune_gan.sh: unknown lever $lever (cfpixel or cfpair-multistep)" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
resume=(); [ -f $D/meta.json ] && resume=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree collect --game breakout --policy agent --agent pretrained/breakout/dqn.pt \
    --epsilon 0.05 --steps 30000 --seed 7 --envs 1 --noop-max 30 --counterfactual "${pairs[@]}" --out $D \
    --no-progress "${resume[@]}"
R=~/gantree-runs/models/breakout-gan-$lever
extra=(--init-from pretrained/breakout/gan.pt); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data $D --out $R --model gan --preset cpu "${loss[@]}" \
    --iterations 1500 --eval-every 250 --no-progress "${extra[@]}" "${@:2}"
# then: python scripts/export_model.py $R/checkpoints/ckpt-N.pt MODEL and gantree eval-planner --states STATES
# --dynamics MODEL --depth 1 [2] --out OUT (STATES: results/breakout/planner-benchmark/README.md's state set)
