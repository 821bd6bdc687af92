#!/usr/bin/env bash
# The top-weighted fine-tuning round on the priors that do not have it yet (contain_shift,
# obstacle, multitool; docs/figures/top_round/TASK/). Each task's campaign bags as
# bench/reproduce_prior.sh makes them (CEM 192 calls and random search 64, 16 goals c drawn with
# seed 0 for contain_shift, run seeds 0-15 for the others), one round from the shipped prior
# (2000 steps, batches weighted toward each goal's best 0.25 % of designs, 35 %, seed 1: the
# round Contain, Bi-modal and Ramp ship), scored as the cost-vs-calls study scores the shipped
# prior (diffusion_ps to 64 calls, diffusion_refine to 256, its held-out goals or run seeds 0-7)
# beside the shipped prior's and the peers' records (copied from docs/figures/cost_vs_calls).
# Resumable (bags, the prior file, scored records). Contain with shift's ps_top and refine_top
# records came from the prior it shipped before its CMA-ES round (sha256 21eb8ca3; the shipped
# file has that round now, bench/contain_cmaes_data.sh --shift).
#
# Usage: bash bench/top_round.sh [TASK ...]   (default: contain_shift obstacle multitool)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
data=data/prior
out=docs/figures/top_round
tasks=("$@")
[ ${#tasks[@]} -eq 0 ] && tasks=(contain_shift obstacle multitool)
mkdir -p "$out/priors"
for task in "${tasks[@]}"; do
  runs=(--seeds 16)
  [ "$task" = contain_shift ] && runs=(--goals 16)
  $dd dataset generate --out "$data/bags" --tasks "$task" "${runs[@]}" --methods cem \
    --budget 192 --options '{"cem": {"population": 16}}' --quiet
  $dd dataset generate --out "$data/bags" --tasks "$task" "${runs[@]}" --methods random \
    --budget 64 --options '{"random": {"batch": 16}}' --quiet
  prior=$out/priors/prior_${task}_top.pt
  campaign=()  # the CEM and random-search bags (CMA-ES bags may share the folder)
  for b in "$data"/bags/"$task"-c*/; do
    case $b in *-cem-s*|*-random-s*) campaign+=("$b") ;; esac
  done
  [ -f "$prior" ] || $dd train prior --bags "${campaign[@]}" \
    --init-from diffdesign_ros/diffusion/weights/prior_$task.pt --seed 1 --steps 2000 \
    --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 --top-percentile 0.0025 --top-share 0.35 \
    --quiet --out "$prior"
  mkdir -p "$out/$task/runs"
  for m in cmaes cem random diffusion_ps diffusion_refine; do
    cp -n docs/figures/cost_vs_calls/runs/"$task-$m"-c0*.json "$out/$task/runs/"
  done
  w="\"weights\": \"$prior\""
  o="{\"ps_top\": {$w}, \"refine_top\": {$w}}"
  budgets=(refine_top=256)
  [ "$task" != contain_shift ] && budgets+=(cem=500 random=500)
  $dd study cost-vs-calls --out "$out/$task" --variants "$task" --quiet \
    --methods ps_top=diffusion_ps refine_top=diffusion_refine --options "$o" \
    --budget refine_top=256 > /dev/null
  $dd study cost-vs-calls --out "$out/$task" --variants "$task" --report --quiet \
    --methods cmaes cem random diffusion_ps diffusion_refine ps_top=diffusion_ps \
    refine_top=diffusion_refine --options "$o" --budget "${budgets[@]}" diffusion_refine=256 \
    > /dev/null
done
