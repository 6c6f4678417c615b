#!/usr/bin/env bash
# How pretrained/pong/dqn.pt was made (2026-12-15, git 502da54): the 1.1M-agent-step Pong DQN shipped
# before (git 7c1243e) trained on for 200k agent steps on its own play, then its 200k checkpoint (the best
# of its training evaluations) exported. Run from the repository root; resumable (rerun it).
# The run was stopped at agent step 309k; its evaluations are in dqn-finetune-learning-curve.jsonl.
set -e
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
R=~/gantree-runs/agents/pong-dqn-ft
start=~/gantree-runs/pong-dqn-1.1M.pt
[ -f $start ] || { mkdir -p ~/gantree-runs; git show 7c1243e:pretrained/pong/dqn.pt > $start; }
extra=(); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-agent --game pong --out $R --agent-steps 600000 --n-step 3 \
    --init-agent $start --lr 5e-5 --epsilon-start 0.05 --epsilon-end 0.01 --epsilon-fraction 0.1 \
    --learning-starts-agent-steps 20000 --buffer-agent-steps 300000 --target-update-every-agent-steps 1000 \
    --eval-every-agent-steps 50000 --eval-episodes 10 --keep-checkpoints 20 --seed 1 --no-progress "${extra[@]}"
# then: python scripts/export_agent.py $R/checkpoints/ckpt-0000200000.pt $R/metrics.jsonl pretrained/pong/dqn.pt
