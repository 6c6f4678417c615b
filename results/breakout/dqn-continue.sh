#!/usr/bin/env bash
# Breakout DQN, run 2 (2026-12-15, git fdc2f27): the shipped 200k-agent-step DQN (git 7c1243e) trained on with
# the settings of run 1 (results/breakout/README.md), starting from its weights (its optimiser state
# and replay buffer were not kept). Run from the repository root; resumable (rerun it).
set -e
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
R=~/gantree-runs/agents/breakout-dqn-2
start=~/gantree-runs/breakout-dqn-200k.pt
[ -f $start ] || { mkdir -p ~/gantree-runs; git show 7c1243e:pretrained/breakout/dqn.pt > $start; }
extra=(); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-agent --game breakout --out $R --agent-steps 1800000 --n-step 3 \
    --init-agent $start --epsilon-start 0.1 --epsilon-end 0.01 --epsilon-fraction 0.02 \
    --learning-starts-agent-steps 20000 --buffer-agent-steps 300000 --target-update-every-agent-steps 1000 \
    --eval-every-agent-steps 100000 --eval-episodes 10 --keep-checkpoints 30 --seed 1 --no-progress "${extra[@]}"
# then: python scripts/export_agent.py $R/checkpoints/ckpt-N.pt $R/metrics.jsonl pretrained/breakout/dqn.pt
# (N: the best of its training evaluations)
