#!/bin/bash
# Print the agent table of results/GAME/agents from the evaluation.json each `gantree evaluate` (or
# `scripts/agents_table.py --pool`) wrote: the labels below in this order, then every other folder there by name
# (parts of a pooled row included), each row's agent cell ending in its folder's [name].
# Usage: results/agents_table.sh GAME
cd "$(dirname "$0")/.." || exit 1
[ -n "$1" ] || { echo "usage: results/agents_table.sh GAME" >&2; exit 2; }
[ -d "results/$1/agents" ] || { echo "agents_table.sh: no folder results/$1/agents" >&2; exit 2; }
labels=(dqn tree-copy-d1 tree-copy-d2 tree-oracle-d1-strict tree-oracle-d1 tree-oracle-d2
        tree-gan-d1-strict tree-gan-d1 tree-gan-agent-d1 tree-gan-d2 tree-gan-agent-d2
        tree-gan-fast-d1 tree-gan-fast-d2 dqn-30 tree-planning-d1 tree-planning-d2
        dqn-machado tree-oracle-d1-machado tree-oracle-d2-machado tree-gan-d1-machado
        dqn-machado-30 tree-planning-d1-machado tree-planning-d2-machado mcts10-oracle-machado mcts10-planning-machado)
folders=()
for label in "${labels[@]}"; do folders+=("results/$1/agents/$label"); done
for path in "results/$1/agents"/*/; do
  label=$(basename "$path")
  [[ " ${labels[*]} " == *" $label "* ]] || folders+=("results/$1/agents/$label")
done
PYTHONPATH=$PWD ${PYTHON:-.venv/bin/python} scripts/agents_table.py --name-folders "${folders[@]}"
