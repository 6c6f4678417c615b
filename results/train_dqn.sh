#!/usr/bin/env bash
# The Ms. Pac-Man and BeamRider DQNs (issue 15): results/train_dqn.sh GAME (ms_pacman or beam_rider).
# The settings of Pong's and Breakout's (Double DQN, 3-step returns, 300k agent steps of replay) and of
# configs/GAME-cpu.toml's [agents], from random weights, 2M agent steps at most, 10 evaluation games every
# 100k agent steps (env seeds of train-agent's evaluation, not the agent tables'). One thread, fp32
# (--bf16 False: the runs began in fp32 on a CPU without native bf16; resume must keep it). Run from the
# repository root; resumable (rerun it: --resume from the newest checkpoint; the replay buffer is not
# saved, so a resumed run refills it for 20k agent steps first).
set -e
game=${1:?usage: results/train_dqn.sh GAME}
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
R=~/gantree-runs/agents/$game-dqn
extra=(); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-agent --game "$game" --out $R --agent-steps 2000000 --n-step 3 \
    --learning-starts-agent-steps 20000 --buffer-agent-steps 300000 --epsilon-fraction 0.05 \
    --target-update-every-agent-steps 1000 --eval-every-agent-steps 100000 --eval-episodes 10 \
    --checkpoint-minutes 10 --keep-checkpoints 30 --seed 0 --bf16 False --no-progress "${extra[@]}"
# then: python scripts/export_agent.py $R/checkpoints/ckpt-N.pt $R/metrics.jsonl pretrained/$game/dqn.pt
# (N: the best of its training evaluations past 1M agent steps)
