#!/usr/bin/env bash
# Variants of Contain's prior, compared on goals of their own: 16 goals c drawn with seed 777,
# apart from the training goals (seed 0) and the evaluation goals (seed 4242), so a variant can
# be chosen without choosing on the evaluation. Every prior below learns the shipped campaign's
# data (data/prior/contain.npz, bench/reproduce_prior.sh); each is run as `diffusion_ps` for 64
# calls a goal, and random search for 1000 is the reference. Findings:
# docs/decisions/contain-prior-data.md.
#
#   ps_s<steps>_v<k>    trained from scratch for <steps> optimiser steps, k goals held out
#                       for the validation loss (ps_s10000_v4 is the shipped recipe's base
#                       prior, bit for bit)
#   diffusion_ps_r<n>   self-training: round n runs `diffusion_ps` (256 calls) with the
#                       previous prior on the 24 training goals, recorded to bags, then
#                       fine-tunes the previous prior on the campaign and every round's bags
#                       (2000 steps, the prior_trainer's learning rates)
#   diffusion_ps_ctrl<n> its control: the same fine-tuning on the campaign's bags alone
#                       (diffusion_ps_ctrl2 is the prior shipped before the top-design round)
#   diffusion_ps_top    ctrl2 fine-tuned once more (seed 3) with batches weighted toward each
#                       goal's best designs: those at cost percentile <= 0.0025 (4 a goal)
#                       are 35 % of a batch (the shipped prior, bit for bit)
#
# Records: docs/figures/contain_prior_selection/ (resumable; the weights stay in
# data/selftrain/). About 60 min on 2 cores with the campaign in place.
#
# Usage: bash bench/contain_prior_selection.sh [--report]
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
d=data/selftrain
rec=docs/figures/contain_prior_selection
if [ "${1:-}" != --report ]; then
  [ -f data/prior/contain.npz ] || bash bench/reproduce_prior.sh data/prior contain
  for sv in 10000:4 30000:4 100000:4 10000:0 30000:0; do
    steps=${sv%:*} val=${sv#*:} run=$d/len/run_s${steps}_v${val}
    [ -f $d/len/prior_s${steps}_v${val}.pt ] && continue
    resume=()
    [ -f $run/checkpoint.pt ] && resume=(--resume)
    $dd train prior --data data/prior/contain.npz --run-dir $run --val-goals "$val" \
      --steps "$steps" --out $d/len/prior_s${steps}_v${val}.pt --quiet "${resume[@]}"
  done
  finetune=(--steps 2000 --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 --quiet)
  prev=$d/len/prior_s10000_v4.pt ctrl=$prev bags=(data/prior/bags/contain-c*/)
  for r in 1 2; do
    $dd dataset generate --out $d/r$r/bags --tasks contain --goals 24 --methods diffusion_ps \
      --budget 256 --options "{\"diffusion_ps\": {\"weights\": \"$prev\"}}" --quiet
    bags+=($d/r$r/bags)
    [ -f $d/prior_r$r.pt ] || $dd train prior --bags "${bags[@]}" --init-from "$prev" \
      --seed $r "${finetune[@]}" --out $d/prior_r$r.pt
    [ -f $d/prior_ctrl$r.pt ] || $dd train prior --bags data/prior/bags/contain-c*/ \
      --init-from "$ctrl" --seed $r "${finetune[@]}" --out $d/prior_ctrl$r.pt
    prev=$d/prior_r$r.pt ctrl=$d/prior_ctrl$r.pt
  done
  [ -f $d/prior_top.pt ] || $dd train prior --bags data/prior/bags/contain-c*/ \
    --init-from "$ctrl" --seed 3 "${finetune[@]}" --top-percentile 0.0025 --top-share 0.35 \
    --out $d/prior_top.pt
fi
labels=(random) options=()
for sv in 10000_v4 30000_v4 100000_v4 10000_v0 30000_v0; do
  labels+=(ps_s$sv=diffusion_ps) options+=("\"ps_s$sv\": {\"weights\": \"$d/len/prior_s$sv.pt\"}")
done
for n in r1 r2 ctrl1 ctrl2 top; do
  labels+=(diffusion_ps_$n=diffusion_ps)
  options+=("\"diffusion_ps_$n\": {\"weights\": \"$d/prior_$n.pt\"}")
done
json=$(IFS=,; echo "{${options[*]}}")
$dd study cost-vs-calls --out $rec --variants contain --goals 16 --goal-seed 777 --quiet \
  --methods "${labels[@]}" --options "$json" "$@"
