#!/usr/bin/env bash
# The scene prior's learning curve in scenes (docs/figures/scene_prior/curve/): the same
# recipe as bench/scene_prior.sh trained on the first N of its training scenes (seed 0), each
# prior scored on the same 16 held-out scenes (diffusion_ps to 64 calls, paired with CMA-ES to
# 256 there). Needs bench/scene_prior.sh's data (data/scenes); sizes above its 64 scenes extend
# that campaign first (the draw is a prefix: the first 64 scenes are the ones already run).
# Resumable.
#
# STEPS (default 10000) sets the training steps; other than the default, the files are tagged
# with it (STEPS=40000: prior_scene_chain16_256_40k.pt, heldout_256_40k.md).
# CALLS (default 256) sets the CMA-ES calls of each training scene's run; other than the
# default, the campaign is a folder of its own (CALLS=64: data/scenes/train64, the same scenes
# of seed 0) and the files are tagged with it (prior_scene_chain16_1024_c64.pt,
# heldout_1024_c64.md). CALLS=64 with 4x the scenes costs what the default campaign costs.
#
# Usage: [SIZES="16 32"] [STEPS=10000] [CALLS=256] bash bench/scene_prior_curve.sh
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
data=data/scenes
out=docs/figures/scene_prior/curve
cmaes='{"cmaes": {"population": 16, "sigma0": 0.3}}'
steps=${STEPS:-10000}
calls=${CALLS:-256}
tag=$([ "$steps" = 10000 ] || echo "_$((steps / 1000))k")
train=$data/train
if [ "$calls" != 256 ]; then
  train=$data/train$calls
  tag="${tag}_c$calls"
fi
source bench/twice.sh  # twice CMD: a campaign command on two processes
source bench/scene_scoring.sh  # copy_runs, score_prior
mkdir -p $out
for n in ${SIZES:-16 32}; do
  twice $dd dataset generate --out $train --scenes "$n" --seed 0 --methods cmaes \
    --budget "$calls" --options "$cmaes" --quiet
  prior=$data/curve/prior_scene_chain16_$n$tag.pt
  if [ ! -f "$prior" ]; then
    bags=()
    for ((i = 0; i < n; i++)); do bags+=("$train/chain16_s0_$(printf %03d $i)-cmaes-s0"); done
    $dd train prior --bags "${bags[@]}" --family chain16 --steps "$steps" --val-goals 0 \
      --top-percentile 0.0025 --top-share 0.35 --run-dir $data/curve/run_$n$tag --out "$prior" \
      --quiet
  fi
  copy_runs $data/curve/heldout_$n$tag $data/heldout/*-cmaes-s0
  score_prior chain16 $data/curve/heldout_$n$tag "$prior" 4242 16 $out/heldout_$n$tag \
    diffusion_ps@16:cmaes@64 diffusion_ps@64:cmaes@256
done
cat $out/heldout_*.md
