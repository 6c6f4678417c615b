#!/bin/bash
# All six Figure 5 runs as two queues side by side (one per core); finished runs are skipped and
# stopped ones resumed, so re-running this continues where it stopped. Logs: $RUNS/<run>.log.
#   nohup results/pong/figure5/queues.sh > ~/gantree-runs/figure5/queues.out 2>&1 &
# Stop both cleanly (each run writes a checkpoint first): pkill -f figure5/queues.sh; pkill -TERM -f "figure5/dqn"
here="$(cd "$(dirname "$0")" && pwd)"
runs=${RUNS:-$HOME/gantree-runs/figure5}
mkdir -p "$runs"
queue() {
  for run in "$@"; do
    "$here/run.sh" ${run%:*} ${run#*:} >> "$runs/${run%:*}-seed${run#*:}.log" 2>&1 || return 1
  done
}
queue dqn+tree:0 dqn+oracle-tree:0 &
queue dqn:0 dqn:1 dqn+tree:1 dqn+oracle-tree:1 &
wait
