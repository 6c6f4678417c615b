#!/bin/bash
# Agent tables: full games (seed 0, up to 30 no-ops), with the shipped DQNs.
# Usage, from anywhere: results/eval_agents.sh QUEUE, QUEUE one of pong, pong2, pong3, breakout, breakout2, machado, machado2,
# planning, planning2, mcts, pong-mcts, four, four2, four3, four4, four5, four6, four7, four8,
# pong-planning-machado, pong-refit-machado, pong-cfpair-machado, pong-multistep-machado, pong-multistep-machado2,
# pong-multistep-machado3, pong-multistep-machado-more, pong-planning-machado-more, pong-multistep-machado-20, pong-multistep-paper, pong-cfpair-multistep-machado, pong-cfpair-multistep-machado2,
# beam_rider-fitted, beam_rider-fitted-machado, beam_rider-fitted-machado2, ms_pacman-fitted,
# ms_pacman-fitted2, ms_pacman-fitted-machado, breakout-eps, breakout-d2-eps, breakout-d2-machado
# (run two at a time, one per core). Skips evaluations already written with as many games, so it can
# be rerun after a stop (a stopped row resumes: its finished games are in LABEL/episodes.jsonl; one written out with fewer games is extended);
# after shipping a new DQN delete results/GAME/agents first.
# WORKERS=N plays N games at a time (one process each).
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed (a frozen clone's own)
cap="--max-episode-steps 5000"  # Breakout: a tree that never presses FIRE stalls to the cap
sticky="--protocol machado"
ev() { # game label episodes args...
  game=$1; label=$2; n=$3; shift 3
  R=results/$game/agents; mkdir -p $R
  # done when its evaluation.json holds n games or more; one of fewer (a stopped row written out) is extended
  have=$(python3 -c "import json, sys; print(json.load(open(sys.argv[1]))['episodes'])" $R/$label/evaluation.json 2>/dev/null || echo 0)
  [ "$have" -ge "$n" ] && return
  OMP_NUM_THREADS=1 .venv/bin/gantree evaluate --agent pretrained/$game/dqn.pt --episodes $n --out $R/$label \
    --resume ${WORKERS:+--workers $WORKERS} "$@" >> $R/$label.log 2>&1
}
case $1 in
pong)
  ev pong dqn 10 --video
  ev pong tree-gan-d1 10 --planner tree --depth 1 --dynamics pretrained/pong/gan.pt
  ev pong tree-oracle-d1 10 --planner tree --depth 1 --dynamics oracle
  ev pong tree-copy-d1 10 --planner tree --depth 1 --dynamics copy
  ev pong tree-oracle-d2 10 --planner tree --depth 2 --dynamics oracle
  ev pong tree-copy-d2 10 --planner tree --depth 2 --dynamics copy ;;
pong2)  # the GAN fine-tuned on the DQN's play, the paper's strict argmax, the GAN trees at depth 2 (~0.1-0.2 s per decision),
        # the fast-preset GAN
  ev pong tree-gan-agent-d1 10 --planner tree --depth 1 --dynamics pretrained/pong/gan-agent.pt
  ev pong tree-oracle-d1-strict 10 --planner tree --depth 1 --dynamics oracle --tie-tolerance 0
  ev pong tree-gan-d2 10 --planner tree --depth 2 --dynamics pretrained/pong/gan.pt
  ev pong tree-gan-agent-d2 10 --planner tree --depth 2 --dynamics pretrained/pong/gan-agent.pt
  ev pong tree-gan-d1-strict 10 --planner tree --depth 1 --dynamics pretrained/pong/gan.pt --tie-tolerance 0
  ev pong tree-gan-fast-d1 10 --planner tree --depth 1 --dynamics pretrained/pong/gan-fast.pt
  ev pong tree-gan-fast-d2 10 --planner tree --depth 2 --dynamics pretrained/pong/gan-fast.pt ;;
pong3)  # the depth-2 rows of pong and pong2, alone (~10 min each on one core)
  ev pong tree-oracle-d2 10 --planner tree --depth 2 --dynamics oracle
  ev pong tree-gan-d2 10 --planner tree --depth 2 --dynamics pretrained/pong/gan.pt
  ev pong tree-gan-agent-d2 10 --planner tree --depth 2 --dynamics pretrained/pong/gan-agent.pt ;;
breakout)  # games cut at 5,000 agent steps (20k frames)
  ev breakout dqn 10 $cap --video
  ev breakout tree-copy-d1 10 $cap --planner tree --depth 1 --dynamics copy
  ev breakout tree-oracle-d1 10 $cap --planner tree --depth 1 --dynamics oracle
  ev breakout tree-gan-d1 10 $cap --planner tree --depth 1 --dynamics pretrained/breakout/gan.pt
  ev breakout tree-copy-d2 10 $cap --planner tree --depth 2 --dynamics copy ;;
breakout2)  # the depth-2 trees over the emulator and the GAN (the slow rows: run beside `breakout`)
  ev breakout tree-oracle-d2 10 $cap --planner tree --depth 2 --dynamics oracle
  ev breakout tree-gan-d2 10 $cap --planner tree --depth 2 --dynamics pretrained/breakout/gan.pt ;;
machado)  # the same agents under sticky actions (Machado et al. 2018): ten games that differ all the way
  ev pong dqn-machado 10 $sticky
  ev pong tree-oracle-d1-machado 10 $sticky --planner tree --depth 1 --dynamics oracle
  ev pong tree-gan-d1-machado 10 $sticky --planner tree --depth 1 --dynamics pretrained/pong/gan.pt
  ev breakout tree-oracle-d2-machado 10 $sticky $cap --planner tree --depth 2 --dynamics oracle ;;
machado2)  # (beside `machado`)
  ev breakout dqn-machado 10 $sticky $cap
  ev breakout tree-oracle-d1-machado 10 $sticky $cap --planner tree --depth 1 --dynamics oracle
  ev pong tree-oracle-d2-machado 10 $sticky --planner tree --depth 2 --dynamics oracle
  ev breakout tree-gan-d1-machado 10 $sticky $cap --planner tree --depth 1 --dynamics pretrained/breakout/gan.pt ;;
planning)  # the learned model shipped for planning: pretrained/breakout/planning.pt, the GAN with the decision
           # rule fitted by `gantree eval-planner` (results/breakout/planner-benchmark); 30 games (WORKERS=2)
  ev breakout dqn-30 30 $cap
  ev breakout tree-planning-d1 30 $cap --planner tree --depth 1 --dynamics pretrained/breakout/planning.pt ;;
planning2)  # the same under sticky actions
  ev breakout dqn-machado-30 30 $sticky $cap
  ev breakout tree-planning-d1-machado 30 $sticky $cap --planner tree --depth 1 --dynamics pretrained/breakout/planning.pt ;;
mcts)  # MCTS (10 simulations: about the latency of the depth-2 tree over the emulator) under sticky actions
  ev breakout mcts10-oracle-machado 10 $sticky $cap --planner mcts --simulations 10 --dynamics oracle
  ev breakout mcts10-planning-machado 10 $sticky $cap --planner mcts --simulations 10 --dynamics pretrained/breakout/planning.pt ;;
pong-mcts)  # MCTS (10 simulations) on Pong: over the emulator, and over the GAN fine-tuned on the DQN's play
            # (5 games side by side: one model call per simulation for all five trees)
  ev pong mcts10-oracle 10 $cap --planner mcts --simulations 10 --dynamics oracle
  ev pong mcts10-gan-agent 5 $cap --planner mcts --simulations 10 --dynamics pretrained/pong/gan-agent.pt --envs 5 ;;
four)  # issue 15: Ms. Pac-Man and BeamRider, the DQN alone and the depth-1 tree over the emulator (9 actions each),
       # paper protocol; the DQN under sticky actions
  for g in ms_pacman beam_rider; do
    ev $g dqn 10
    ev $g tree-oracle-d1 10 --planner tree --depth 1 --dynamics oracle
    ev $g dqn-machado 10 $sticky
  done ;;
four2)  # the depth-1 tree over the shipped GAN, then Ms. Pac-Man's depth-2 trees (beside `four`)
  for g in ms_pacman beam_rider; do
    ev $g tree-gan-d1 10 --planner tree --depth 1 --dynamics pretrained/$g/gan.pt
  done
  ev ms_pacman tree-oracle-d2 10 --planner tree --depth 2 --dynamics oracle
  ev ms_pacman tree-gan-d2 10 --planner tree --depth 2 --dynamics pretrained/ms_pacman/gan.pt ;;
four3)  # the best tree of each game (by the rows above) under sticky actions
  ev ms_pacman tree-oracle-d2-machado 10 $sticky --planner tree --depth 2 --dynamics oracle
  ev beam_rider tree-oracle-d1-machado 10 $sticky --planner tree --depth 1 --dynamics oracle ;;
four4)  # BeamRider's depth-2 trees (the oracle tree's games run to 15,000 agent steps: 66 min with WORKERS=2)
  ev beam_rider tree-oracle-d2 10 --planner tree --depth 2 --dynamics oracle
  ev beam_rider tree-gan-d2 10 --planner tree --depth 2 --dynamics pretrained/beam_rider/gan.pt ;;
four5)  # the depth-1 tree over the Ms. Pac-Man GAN fine-tuned on the DQN's play (pretrained/ms_pacman/gan-agent.pt)
  ev ms_pacman tree-gan-agent-d1 10 --planner tree --depth 1 --dynamics pretrained/ms_pacman/gan-agent.pt ;;
four6)  # the BeamRider GAN fine-tuned on the DQN's play at depth 1 (~0.1 s per decision)
  ev beam_rider tree-gan-agent-d1 10 --planner tree --depth 1 --dynamics pretrained/beam_rider/gan-agent.pt ;;
four7)  # the Ms. Pac-Man GAN fine-tuned on the DQN's play at depth 2 (~0.5-1 s per decision, ~1-2 h on one core)
  ev ms_pacman tree-gan-agent-d2 10 --planner tree --depth 2 --dynamics pretrained/ms_pacman/gan-agent.pt ;;
four8)  # BeamRider's best tree (the depth-2 oracle tree, paper protocol: 17,532) under sticky actions
       # (~80 ms per decision; the paper row's games averaged 9,100 agent steps, up to 15,257: 2-3 h on one core)
  ev beam_rider tree-oracle-d2-machado 10 $sticky --planner tree --depth 2 --dynamics oracle ;;
pong-planning-machado)  # the depth-2 tree over pretrained/pong/planning.pt under sticky actions (issue 13's Pong
                        # target: above the DQN's 10.3), in fp32 as its paper-protocol row; ~0.5 s per decision
  ev pong tree-planning-d2-machado 10 $sticky --planner tree --dynamics pretrained/pong/planning.pt --bf16 False ;;
pong-refit-machado)  # the same model with the rule fitted on a state set of sticky-action play (w 0.8, tau 0.02;
                     # results/pong/planner-benchmark/machado/), fp32; ~0.8 s per decision on one AVX2 core
  ev pong tree-planning-refit-d2-machado 10 $sticky --planner tree --dynamics pretrained/pong/planning.pt \
    --blend 0.8 --tie-tolerance 0.02 --bf16 False ;;
pong-cfpair-machado)  # the depth-2 tree over the counterfactual-pairs GAN (results/pong/planner-benchmark/cf-pair/,
                      # 250 iterations) with its rule fitted on the 20-game paper-protocol set (w 0.8, tau 0), fp32;
                      # the row was started from ~/gantree-runs/exports/cfpair-250.pt (the same file; resume
                      # compares digests, so the committed path resumes it too, but benchmark_vs_play keys on this one)
  mkdir -p ~/gantree-runs/exports
  [ -f ~/gantree-runs/exports/cfpair-250.pt ] || cp results/pong/planner-benchmark/cf-pair/model-250.pt ~/gantree-runs/exports/cfpair-250.pt
  ev pong tree-cfpair-d2-machado 10 $sticky --planner tree --depth 2 --dynamics ~/gantree-runs/exports/cfpair-250.pt \
    --blend 0.8 --tie-tolerance 0 --bf16 False ;;
pong-multistep-machado)  # the depth-2 tree over the multi-step GAN (results/pong/planner-benchmark/multistep/, 250
                         # iterations) with pong/planning.pt's rule (w 0.5, tau 0.001: on the sticky-action states
                         # 0.77x with the most of the risk set kept), fp32; ~1 s per decision on one AVX2 core
  ev pong tree-multistep-d2-machado 5 $sticky --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False ;;
pong-multistep-machado2)  # its env seeds 5-9, beside it (pooled: scripts/agents_table.py --pool)
  ev pong tree-multistep-d2-machado-seed5 5 $sticky --seed 5 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False ;;
pong-multistep-machado-more)  # ten more sticky games (env seeds 10-19) of the DQN and of the multi-step tree, to pool
                             # with seeds 0-9 (WORKERS=2: ~25 min per tree game per core)
  ev pong dqn-machado-seed10 10 $sticky --seed 10
  ev pong tree-multistep-d2-machado-seed10 10 $sticky --seed 10 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False ;;
pong-planning-machado-more)  # ten more sticky games (env seeds 10-19) of the tree over pretrained/pong/planning.pt, to pool
                            # with its seeds 0-9 against the DQN's 20 (dqn-machado-pooled20); then the multi-step
                            # tree's last game (seed 19). WORKERS=2: ~20 min per tree game per core with AVX512-BF16
  ev pong tree-planning-d2-machado-seed10 10 $sticky --seed 10 --planner tree --dynamics pretrained/pong/planning.pt --bf16 False
  ev pong tree-multistep-d2-machado-seed10 10 $sticky --seed 10 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False ;;
pong-multistep-machado-20)  # the multi-step tree's seed 19 (the last of pong-multistep-machado-more), then env seeds
                           # 20-29 of the DQN and of the multi-step tree, to pool (~25 min per tree game per core)
  ev pong tree-multistep-d2-machado-seed10 10 $sticky --seed 10 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False
  ev pong dqn-machado-seed20 10 $sticky --seed 20
  ev pong tree-multistep-d2-machado-seed20 10 $sticky --seed 20 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False ;;
pong-multistep-machado3)  # its env seed 9 alone, on a core pong-multistep-machado has freed (stop pong-multistep-machado2
                          # after seed 8; pool the three folders)
  ev pong tree-multistep-d2-machado-seed9 1 $sticky --seed 9 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False ;;
pong-multistep-paper)  # the multi-step GAN's paper-protocol row with the same rule (w 0.5, tau 0.001), fp32, before it
                      # can ship as pong/planning.pt (~2,000 agent steps per game at ~1 s per decision: WORKERS=2)
  ev pong tree-multistep-d2 10 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/multistep/model-250.pt --blend 0.5 --tie-tolerance 0.001 --bf16 False ;;
pong-cfpair-multistep-machado)  # the depth-2 tree over cf-pair's losses with multi-step training
                                # (results/pong/planner-benchmark/cfpair-multistep/, 250 iterations), w 0.7 tau 0
                                # (sticky-action states: 0.68x with 44% overrides), fp32; env seeds 0-4 (beside
                                # pong-cfpair-multistep-machado2: seeds 5-9; pool as pong-multistep-machado)
  ev pong tree-cfpair-multistep-d2-machado 5 $sticky --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/cfpair-multistep/model-250.pt --blend 0.7 --tie-tolerance 0 --bf16 False ;;
pong-cfpair-multistep-machado2)
  ev pong tree-cfpair-multistep-d2-machado-seed5 5 $sticky --seed 5 --planner tree --depth 2 \
    --dynamics results/pong/planner-benchmark/cfpair-multistep/model-250.pt --blend 0.7 --tie-tolerance 0 --bf16 False ;;
beam_rider-fitted)  # issue 15: the depth-1 tree over beam_rider/gan.pt with the rule the planner benchmark fitted
                    # (results/beam_rider/planner-benchmark/: w 0.5, tau 0.001), fp32, ~0.22 s per decision on AVX2
  ev beam_rider tree-fitted-d1 10 --planner tree --depth 1 --dynamics results/beam_rider/planner-benchmark/planning.pt \
    --bf16 False ;;
beam_rider-fitted-machado)  # the same rule under sticky actions, games 0-4 (beside beam_rider-fitted-machado2: games
                            # 5-9; pool: python scripts/agents_table.py --pool results/beam_rider/agents/tree-fitted-d1-machado-pooled
                            # results/beam_rider/agents/tree-fitted-d1-machado results/beam_rider/agents/tree-fitted-d1-machado-seed5)
  ev beam_rider tree-fitted-d1-machado 5 $sticky --planner tree --depth 1 \
    --dynamics results/beam_rider/planner-benchmark/planning.pt --bf16 False ;;
beam_rider-fitted-machado2)
  ev beam_rider tree-fitted-d1-machado-seed5 5 $sticky --seed 5 --planner tree --depth 1 \
    --dynamics results/beam_rider/planner-benchmark/planning.pt --bf16 False ;;
ms_pacman-fitted)  # issue 15: the depth-2 tree over ms_pacman/gan.pt with the rule the planner benchmark fitted
                   # (results/ms_pacman/planner-benchmark/: w 0.5, tau 0), fp32, ~1.8 s per decision on one AVX2 core
                   # (~25 min a game); games 0-4 (beside ms_pacman-fitted2: games 5-9; pool as beam_rider-fitted-machado)
  ev ms_pacman tree-fitted-d2 5 --planner tree --depth 2 --dynamics results/ms_pacman/planner-benchmark/planning.pt \
    --bf16 False ;;
ms_pacman-fitted2)
  ev ms_pacman tree-fitted-d2-seed5 5 --seed 5 --planner tree --depth 2 \
    --dynamics results/ms_pacman/planner-benchmark/planning.pt --bf16 False ;;
ms_pacman-fitted-machado)  # issue 15: Ms. Pac-Man's best tree (the fitted blend above, paper protocol 1,828) under
                           # sticky actions; bf16 where the CPU has native bf16 (~1,100 decisions a game)
  ev ms_pacman tree-fitted-d2-machado 10 $sticky --planner tree --depth 2 \
    --dynamics results/ms_pacman/planner-benchmark/planning.pt ;;
breakout-eps)  # the rows for Breakout's >= 60 target (issue 13): the paper protocol replays a game whenever two
               # seeds draw the same serve (30 games were 4), so both agents act at epsilon 0.01; the DQN first
  ev breakout dqn-30-eps0.01 30 $cap --epsilon 0.01
  ev breakout consensus-planning-l2-d1-eps0.01 30 $cap --epsilon 0.01 --planner consensus \
    --dynamics pretrained/breakout/planning.pt --members results/breakout/planner-benchmark/ensemble/l2-planning.pt ;;
breakout-d2-eps)  # the depth-2 tree over the Breakout GAN with the rule the benchmark fitted at depth 2 (w 0.7,
                  # tau 0.01; planner-benchmark/mcts-every2/tree-every2.md), in fp32 as it was fitted: the depth at
                  # which the emulator's tree scores 202.8; ~0.4 s per decision on one AVX2 core, ~7-10 min a game
  ev breakout tree-gan-blend-d2-eps0.01 30 $cap --epsilon 0.01 --planner tree --depth 2 \
    --dynamics pretrained/breakout/gan.pt --blend 0.7 --tie-tolerance 0.01 --bf16 False ;;
breakout-d2-machado)  # the same under sticky actions (beside breakout-d2-eps)
  ev breakout tree-gan-blend-d2-machado 30 $cap $sticky --planner tree --depth 2 \
    --dynamics pretrained/breakout/gan.pt --blend 0.7 --tie-tolerance 0.01 --bf16 False ;;
*) echo "usage: results/eval_agents.sh pong|pong2|pong3|breakout|breakout2|machado|machado2|planning|planning2|mcts|pong-mcts|four|four2|four3|four4|four5|four6|four7|four8|pong-planning-machado|pong-refit-machado|pong-cfpair-machado|pong-multistep-machado|pong-multistep-machado2|pong-multistep-machado3|pong-multistep-machado-more|pong-planning-machado-more|pong-multistep-machado-20|pong-multistep-paper|pong-cfpair-multistep-machado|pong-cfpair-multistep-machado2|beam_rider-fitted|beam_rider-fitted-machado|beam_rider-fitted-machado2|ms_pacman-fitted|ms_pacman-fitted2|ms_pacman-fitted-machado|breakout-eps|breakout-d2-eps|breakout-d2-machado"; exit 2 ;;
esac
echo "queue $1 done $(date)"
