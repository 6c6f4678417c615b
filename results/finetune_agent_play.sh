#!/usr/bin/env bash
# Issue 15 item 2 on the DQN's own play: pretrained/GAME/gan.pt (the random-play GAN) fine-tuned for 2,000
# iterations of the cpu preset on ~/gantree-runs/data/GAME-dqn (results/collect_agent_play.sh GAME), as
# pretrained/pong/gan-agent.pt was made on Pong; then both GANs and copy-last scored on that data's test
# episodes (1/3/5/10 steps ahead, the action-shuffle gain) into results/GAME/prediction-agent-data.
# Usage: results/finetune_agent_play.sh GAME (ms_pacman or beam_rider). One thread; resumable (rerun it).
set -e
game=${1:?usage: results/finetune_agent_play.sh GAME}
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
D=~/gantree-runs/data/$game-dqn
R=~/gantree-runs/models/$game-gan-agent
[ -f $D/meta.json ] || { echo "finetune_agent_play.sh: no dataset $D (run results/collect_agent_play.sh $game)" >&2; exit 2; }
extra=(--init-from pretrained/$game/gan.pt); [ -f $R/config.json ] && extra=(--resume)
[ -f $R/model.pt ] || OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data $D --out $R --model gan --preset cpu \
    --iterations 2000 --eval-every 250 --no-progress "${extra[@]}"
OMP_NUM_THREADS=1 .venv/bin/gantree eval-model --checkpoint pretrained/$game/gan.pt $R/model.pt --names gan gan-agent \
    --data $D --split test --horizon 10 --windows 500 --action-shuffle --out results/$game/prediction-agent-data
