#!/usr/bin/env bash
# Pong, issue 13: pretrained/pong/gan-agent.pt fine-tuned with one joint-training lever on the DQN's play with
# every action's next frame (collected on the first run if missing: results/pong/planner-benchmark/README.md), 1,500
# iterations, one thread, the same data and budget for both levers:
#   results/pong/finetune_gan.sh cfpixel   the counterfactual pixel loss (--sibling-pixel-weight 1; lever 2d)
#   results/pong/finetune_gan.sh value     the value-consistency loss (--value-weight 300, the frozen DQN; 2a)
#   results/pong/finetune_gan.sh cfpair    the counterfactual pixel loss two steps off the path (--sibling-horizon 2)
#                                          on the same games collected again with 2 action pairs per step (first
#                                          run collects them: 254 s on one AVX2 core, 300,000 extra emulator steps)
#   results/pong/finetune_gan.sh multistep multi-step training on the agent's play (--horizon 2: the model fed its
#                                          own first prediction, its second judged too, as a depth-2 leaf is made),
#                                          no counterfactual loss
#   results/pong/finetune_gan.sh cfpair-multistep  both: cfpair's losses and data with --horizon 2
# Options after the lever go to train-model (e.g. --keep-checkpoints 40). Run from the repository root;
# resumable (rerun it).
set -e
lever=${1:?usage: results/pong/finetune_gan.sh cfpixel|value|cfpair|multistep|cfpair-multistep}
data=~/gantree-runs/data/pong-agent-30k-cf
pairs=~/gantree-runs/data/pong-agent-30k-cfpairs  # the same games, 2 action pairs per step
case $lever in
    cfpixel) loss=(--sibling-pixel-weight 1) ;;
    value) loss=(--value-weight 300 --value-agent pretrained/pong/dqn.pt) ;;
    cfpair) loss=(--sibling-pixel-weight 1 --sibling-horizon 2); data=$pairs ;;
    multistep) loss=(--horizon 2) ;;
    cfpair-multistep) loss=(--sibling-pixel-weight 1 --sibling-horizon 2 --horizon 2)
        data=$pairs ;;
    *) echo "finetune_gan.sh: unknown lever $lever (cfpixel, value, cfpair, multistep or cfpair-multistep)" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
# the planner benchmark README's counterfactual games (seed 7; 530 s), with 2 action pairs per step for the pair levers
withpairs=(); [ "$data" = "$pairs" ] && withpairs=(--counterfactual-pairs 2)
resume=(); [ -f $data/meta.json ] && resume=(--resume)  # a complete dataset: collect says so and stops
OMP_NUM_THREADS=1 .venv/bin/gantree collect --game pong --policy agent --agent pretrained/pong/dqn.pt --epsilon 0.05 \
    --steps 30000 --seed 7 --envs 1 --noop-max 30 --counterfactual "${withpairs[@]}" --out $data \
    --no-progress "${resume[@]}"
R=~/gantree-runs/models/pong-gan-$lever
extra=(--init-from pretrained/pong/gan-agent.pt); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data $data --out $R \
    --model gan --preset cpu "${loss[@]}" --iterations 1500 --eval-every 250 --no-progress "${extra[@]}" "${@:2}"
# then: python scripts/export_model.py $R/checkpoints/ckpt-00000250.pt MODEL and gantree eval-planner --states STATES
# --dynamics MODEL --depth 2 --every 2 --out OUT (STATES: the 20-game set, results/pong/planner-benchmark/README.md)
