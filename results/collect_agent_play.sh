#!/usr/bin/env bash
# The DQN's own epsilon-greedy play as a dataset (issue 15 item 1): results/collect_agent_play.sh GAME
# (ms_pacman or beam_rider), once pretrained/GAME/dqn.pt exists. 60,000 agent steps at epsilon 0.05, paper
# protocol, seed 1 (the random-play sets use seed 0), into ~/gantree-runs/data/GAME-dqn; one thread. collect
# prints the dataset's summary (as `gantree info` does) at the end. Refuses to overwrite an existing dataset.
set -e
game=${1:?usage: results/collect_agent_play.sh GAME}
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD
out=~/gantree-runs/data/$game-dqn
OMP_NUM_THREADS=1 .venv/bin/gantree collect --game "$game" --policy agent --agent pretrained/$game/dqn.pt \
    --epsilon 0.05 --steps 60000 --seed 1 --envs 1 --out "$out"
