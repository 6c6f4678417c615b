#!/usr/bin/env bash
# Issue 15, the action-shuffle gain: pretrained/GAME/gan-agent.pt fine-tuned for 2,000 iterations of the cpu
# preset with the counterfactual pixel loss (--sibling-pixel-weight 1: every window also predicted under one
# other action and scored against the emulator's frame for it; issue 13 lever d) on the DQN's epsilon-greedy
# play with every action's next frame (30,000 agent steps, epsilon 0.05, seed 2: the random-play sets use seed 0,
# the DQN-play sets seed 1; collected on the first run; one emulator step per action per agent step more, stated
# in the dataset's summary), then scored on random play's test split (1/3/5/10 steps, the action-shuffle gain)
# into results/GAME/prediction-counterfactual beside gan-agent.pt.
# Usage: results/finetune_counterfactual.sh GAME [WEIGHT ITERATIONS INIT] (GAME ms_pacman or beam_rider). One
# thread; resumable (rerun it). With WEIGHT (--sibling-pixel-weight, default 1), ITERATIONS (default 2000) and INIT
# (the model fine-tuned, default pretrained/GAME/gan-agent.pt) given, the run is GAME-gan-cf-wWEIGHT-from-NAME (NAME:
# INIT's file name without .pt) and its scores go to results/GAME/prediction-counterfactual-wWEIGHT-from-NAME, beside
# INIT's.
# Environment, both optional: DATA=random trains on ~/gantree-runs/data/GAME-random-cf instead (random play with
# every action's next frame: the scoring split's distribution; 30,000 agent steps, seed 3, collected on the first
# run) and adds -random to the run's and the scores' names; OPTIONS holds more train-model options (e.g.
# "--adversarial-weight 0 --lr-generator 1e-4") and TAG (required with OPTIONS) names them in the run's and the
# scores' names (-TAG).
# Needs ~/gantree-runs/data/GAME-random (the command at the top of results/GAME/README.md) for the scoring.
set -e
game=${1:?usage: results/finetune_counterfactual.sh GAME}
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
weight=${2:-1}; iterations=${3:-2000}; init=${4:-pretrained/$game/gan-agent.pt}
R=~/gantree-runs/models/$game-gan-cf; out=results/$game/prediction-counterfactual; names=(gan-agent gan-cf)
if [ $# -gt 1 ]; then
    from=$(basename "$init" .pt)
    R=$R-w$weight-from-$from; out=$out-w$weight-from-$from; names=($from gan-cf-w$weight)
fi
case ${DATA:-dqn} in
    dqn) D=~/gantree-runs/data/$game-dqn-cf
         collect=(--policy agent --agent pretrained/$game/dqn.pt --epsilon 0.05 --seed 2) ;;
    random) D=~/gantree-runs/data/$game-random-cf; collect=(--policy random --seed 3)
            R=$R-random; out=$out-random; names[1]=${names[1]}-random ;;
    *) echo "finetune_counterfactual.sh: DATA=$DATA: expected dqn or random" >&2; exit 2 ;;
esac
read -r -a options <<< "${OPTIONS:-}"
if [ ${#options[@]} -gt 0 ]; then
    [ -n "${TAG:-}" ] || { echo "finetune_counterfactual.sh: OPTIONS needs a TAG to name the run" >&2; exit 2; }
    R=$R-$TAG; out=$out-$TAG; names[1]=${names[1]}-$TAG
fi
[ -f "$init" ] || { echo "finetune_counterfactual.sh: no model $init to fine-tune" >&2; exit 2; }
T=~/gantree-runs/data/$game-random
resume=(); [ -f $D/meta.json ] && resume=(--resume)  # a complete dataset: collect says so and stops
OMP_NUM_THREADS=1 .venv/bin/gantree collect --game "$game" "${collect[@]}" \
    --steps 30000 --envs 1 --counterfactual --out $D --no-progress "${resume[@]}"
extra=(--init-from "$init"); [ -f $R/config.json ] && extra=(--resume)
[ -f $R/model.pt ] || OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data $D --out $R --model gan --preset cpu \
    --sibling-pixel-weight "$weight" --iterations "$iterations" --eval-every 250 --no-progress "${options[@]}" \
    "${extra[@]}"
[ -f $T/meta.json ] || { echo "finetune_counterfactual.sh: no dataset $T to score on (results/$game/README.md)" >&2; exit 2; }
OMP_NUM_THREADS=1 .venv/bin/gantree eval-model --checkpoint "$init" $R/model.pt \
    --names "${names[@]}" --data $T --split test --horizon 10 --windows 500 --action-shuffle --bf16 False \
    --out $out
