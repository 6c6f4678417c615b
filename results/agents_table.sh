#!/bin/bash
# Print the agent table of results/GAME/agents from the evaluation.md each `gantree evaluate` wrote.
# Usage: results/agents_table.sh GAME
cd "$(dirname "$0")/$1/agents" || exit 1
head -n 2 dqn/evaluation.md
for label in dqn tree-copy-d1 tree-copy-d2 tree-oracle-d1-strict tree-oracle-d1 tree-oracle-d2 \
             tree-gan-d1-strict tree-gan-d1 tree-gan-agent-d1 tree-gan-d2 tree-gan-agent-d2 \
             tree-gan-fast-d1 tree-gan-fast-d2 dqn-machado tree-oracle-d1-machado tree-oracle-d2-machado \
             tree-gan-d1-machado; do
  [ -f $label/evaluation.md ] && tail -n 1 $label/evaluation.md
done
