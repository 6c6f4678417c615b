#!/usr/bin/env bash
# BeamRider's L2-only baseline (issue 15): the GAN's generator without the discriminator, cpu preset, 2,000
# iterations, as on the other three games; one thread. Run from the repository root; resumable (rerun it).
set -e
cd "$(dirname "$0")/../.."
export PYTHONPATH=$PWD  # this checkout's code, even where .venv has another installed
R=~/gantree-runs/models/beam_rider-l2
extra=(); [ -f $R/config.json ] && extra=(--resume)
OMP_NUM_THREADS=1 .venv/bin/gantree train-model --data ~/gantree-runs/data/beam_rider-random --out $R --model l2 \
    --preset cpu --iterations 2000 --no-progress "${extra[@]}"
