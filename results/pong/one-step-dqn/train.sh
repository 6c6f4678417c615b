#!/usr/bin/env bash
# 2026-12-16 (git 111010e): the shipped Pong DQN (pretrained/pong/dqn.pt, trained with 3-step returns) trained on with
# 1-step returns, to test whether the depth-1 tree's loss comes from n-step targets. Run from anywhere;
# resumable (rerun it). It was stopped at agent step 152k; model.pt is its 100k checkpoint:
#   python scripts/export_agent.py $R/checkpoints/ckpt-0000100000.pt $R/metrics.jsonl results/pong/one-step-dqn/model.pt
set -e
cd "$(dirname "$0")/../../.."
export PYTHONPATH=$PWD
R=~/gantree-runs/agents/pong-dqn-1step
start=~/gantree-runs/pong-dqn-1.3M.pt
[ -f $start ] || { mkdir -p ~/gantree-runs; git show 272f531:pretrained/pong/dqn.pt > $start; }
extra=(); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-agent --game pong --out $R --agent-steps 300000 --n-step 1 \
    --init-agent $start --lr 5e-5 --epsilon-start 0.05 --epsilon-end 0.01 --epsilon-fraction 0.1 \
    --learning-starts-agent-steps 20000 --buffer-agent-steps 300000 --target-update-every-agent-steps 1000 \
    --eval-every-agent-steps 50000 --eval-episodes 10 --keep-checkpoints 20 --seed 1 --no-progress "${extra[@]}"
