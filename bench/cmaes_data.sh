#!/usr/bin/env bash
# Does CMA-ES make better training data than CEM and random search? (docs/figures/cmaes_data/)
#
# For each TASK without a goal c: the shipped prior's campaign bags (CEM 192 calls and random
# search 64, run seeds 0-15, as bench/reproduce_prior.sh makes them) and a CMA-ES campaign
# (1000 calls, population 16, sigma0 0.3, from the flat tool) on run seeds 100-115, so that no
# training run repeats one of the evaluation's runs (seeds 0-7 of the cost-vs-calls study).
# Two priors are fine-tuned from the shipped one by the same recipe as its last round (2000
# steps, batches weighted toward the best 0.25 % of designs): `control` on the old bags,
# `cmaes` on the old bags and the CMA-ES runs. Each is scored as the cost-vs-calls study
# scores the shipped one (diffusion_ps to 64 calls, diffusion_refine to 256, the same 8 run
# seeds) beside the shipped prior; the shipped prior's and the peers' records (CMA-ES to 1000
# calls, CEM and random search to 500) are copied from docs/figures/cost_vs_calls/runs so the
# report (docs/figures/cmaes_data/TASK/) pairs them by seed (the copies are not committed:
# the script makes them again).
# Resumable: campaigns skip complete bags, trained priors are kept, scored runs are records.
#
# Usage: bash bench/cmaes_data.sh [TASK ...]   (default: ramp bimodal)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
data=data/cmaes_data
out=docs/figures/cmaes_data
tasks=("$@")
[ ${#tasks[@]} -eq 0 ] && tasks=(ramp bimodal)
mkdir -p "$out/priors"
for task in "${tasks[@]}"; do
  bags=$data/bags_$task
  $dd dataset generate --out "$bags" --tasks "$task" --seeds 16 --methods cem --budget 192 \
    --options '{"cem": {"population": 16}}' --quiet
  $dd dataset generate --out "$bags" --tasks "$task" --seeds 16 --methods random --budget 64 \
    --options '{"random": {"batch": 16}}' --quiet
  $dd dataset generate --out "$bags" --tasks "$task" --seeds 16 --first-seed 100 \
    --methods cmaes --budget 1000 --options '{"cmaes": {"population": 16, "sigma0": 0.3}}' \
    --quiet
  for variant in control cmaes; do
    prior=$out/priors/prior_${task}_$variant.pt
    [ -f "$prior" ] && continue
    if [ "$variant" = control ]; then
      sel=("$bags"/"$task"-c000-cem-s* "$bags"/"$task"-c000-random-s*)
    else
      sel=("$bags"/"$task"-c000-*)
    fi
    $dd train prior --bags "${sel[@]}" --init-from diffdesign_ros/diffusion/weights/prior_$task.pt \
      --seed 1 --steps 2000 --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 \
      --top-percentile 0.0025 --top-share 0.35 --quiet --out "$prior"
  done
  mkdir -p "$out/$task/runs"
  for f in docs/figures/cost_vs_calls/runs/"$task"-{cmaes,cem,random,diffusion_ps,diffusion_refine}-c0*.json; do
    cp -n "$f" "$out/$task/runs/"
  done
  o="{"
  for variant in control cmaes; do
    w="\"weights\": \"$out/priors/prior_${task}_$variant.pt\""
    o+="\"ps_$variant\": {$w}, \"refine_$variant\": {$w}, "
  done
  o="${o%, }}"
  labels=(ps_control=diffusion_ps refine_control=diffusion_refine ps_cmaes=diffusion_ps
          refine_cmaes=diffusion_refine)
  budgets=(refine_control=256 refine_cmaes=256 cem=500 random=500)
  $dd study cost-vs-calls --out "$out/$task" --variants "$task" --quiet \
    --methods "${labels[@]}" --options "$o" --budget "${budgets[@]:0:2}" > /dev/null
  $dd study cost-vs-calls --out "$out/$task" --variants "$task" --report --quiet \
    --methods cmaes cem random diffusion_ps diffusion_refine "${labels[@]}" --options "$o" \
    --budget "${budgets[@]}" diffusion_refine=256 > /dev/null
done
