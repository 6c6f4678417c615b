#!/bin/bash
# Agent tables (issue 4): full games (seed 0, up to 30 no-ops). Usage: results/eval_agents.sh QUEUE (a, b or strict),
# from the repository root; queues a and b ran in parallel, one per core.
# Skips evaluations already written, so it can be rerun after a stop.
cd /work/main
ev() { # game label episodes args...
  game=$1; label=$2; n=$3; shift 3
  R=results/$game/agents; mkdir -p $R
  [ -f $R/$label/evaluation.json ] && return
  OMP_NUM_THREADS=1 .venv/bin/gantree evaluate --agent pretrained/$game/dqn.pt --episodes $n --out $R/$label "$@" > $R/$label.log 2>&1
}
case $1 in
a)  # the GAN trees (the slow ones); ties within 0.02 go to the DQN (the default)
  ev pong tree-gan-d1 10 --planner tree --depth 1 --dynamics pretrained/pong/gan.pt
  ev pong tree-gan-d2 1 --planner tree --depth 2 --dynamics pretrained/pong/gan.pt
  ev breakout tree-gan-d1 10 --planner tree --depth 1 --dynamics pretrained/breakout/gan.pt ;;
b)  # the oracle trees, the GAN with its reward head, the decisions drawn
  ev pong tree-oracle-d1 10 --planner tree --depth 1 --dynamics oracle
  ev breakout tree-oracle-d1 10 --planner tree --depth 1 --dynamics oracle
  ev pong tree-gan-reward-d1 5 --planner tree --depth 1 --dynamics pretrained/pong/gan-reward.pt
  [ -f results/pong/plan/plan.png ] || OMP_NUM_THREADS=1 .venv/bin/gantree plan --agent pretrained/pong/dqn.pt --dynamics pretrained/pong/gan.pt --out results/pong/plan > results/pong/plan.log 2>&1
  [ -f results/breakout/plan/plan.png ] || OMP_NUM_THREADS=1 .venv/bin/gantree plan --agent pretrained/breakout/dqn.pt --dynamics pretrained/breakout/gan.pt --out results/breakout/plan > results/breakout/plan.log 2>&1
  ev pong tree-oracle-d2 5 --planner tree --depth 2 --dynamics oracle
  ev breakout tree-oracle-d2 5 --planner tree --depth 2 --dynamics oracle ;;
strict)  # what was run first, with the paper's strict argmax (tie tolerance 1e-6, the earlier default)
  ev pong tree-gan-d1-strict 10 --planner tree --depth 1 --dynamics pretrained/pong/gan.pt --tie-tolerance 1e-6
  ev pong tree-oracle-d1-strict 10 --planner tree --depth 1 --dynamics oracle --tie-tolerance 1e-6 ;;
esac
echo "queue $1 done $(date)"
