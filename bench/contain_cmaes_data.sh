#!/usr/bin/env bash
# Does CMA-ES data move Contain's prior? (docs/decisions/cmaes-training-data.md)
#
# The shipped Contain prior learns CEM and random search runs whose best design a goal averages
# -0.360 on its 24 training goals; CMA-ES after 1000 calls reaches -0.390 on held-out goals.
# 1. CMA-ES (population 16, sigma0 0.3, from the flat tool, 1000 calls) on the same 24 training
#    goals (seed-0 draw, as bench/reproduce_prior.sh draws them), recorded to bags; and the
#    shipped prior's own campaign (CEM 192 calls and random search 1024 a goal, as
#    bench/reproduce_prior.sh makes it, into data/prior/bags).
# 2. The shipped prior fine-tuned one more round by the recipe of its last round (2000 steps,
#    batches weighted toward each goal's best 0.25 % of designs, 35 %; seed 4) on
#      cmaes    the CMA-ES runs alone,
#      beside   the campaign and the CMA-ES runs (each goal's best designs are the best of both),
#      control  the campaign alone (what one more round gives without new data).
# 3. Scored as the shipped prior was chosen: diffusion_ps for 64 calls on the 16 selection goals
#    of seed 777 (docs/figures/contain_prior_selection/, labels diffusion_ps_<variant>, beside
#    the shipped prior's diffusion_ps_top and random search's 1000 calls).
# With --eval, also on the 32 evaluation goals (docs/figures/contain_32_goals/: diffusion_ps to
# 64 calls, and diffusion_refine to 256 for cmaes and beside, beside CMA-ES to 1000).
# Resumable: campaigns skip complete bags, priors are kept, scored runs are records.
#
# Usage: bash bench/contain_cmaes_data.sh [--eval]
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
cmaes_bags=data/cmaes_data/bags_contain
priors=docs/figures/cmaes_data/priors
mkdir -p $priors
$dd dataset generate --out $cmaes_bags --tasks contain --goals 24 --seed 0 --methods cmaes \
  --budget 1000 --options '{"cmaes": {"population": 16, "sigma0": 0.3}}' --quiet
$dd dataset generate --out data/prior/bags --tasks contain --goals 24 --methods cem \
  --budget 192 --options '{"cem": {"population": 16}}' --quiet
$dd dataset generate --out data/prior/bags --tasks contain --goals 24 --methods random \
  --budget 1024 --options '{"random": {"batch": 16}}' --quiet
ps=() refine=() labels=() refines=()
for variant in cmaes beside control; do
  case $variant in
    cmaes) bags=($cmaes_bags) ;;
    beside) bags=(data/prior/bags/contain-c*/ $cmaes_bags) ;;
    control) bags=(data/prior/bags/contain-c*/) ;;
  esac
  prior=$priors/prior_contain_$variant.pt
  [ -f "$prior" ] || $dd train prior --bags "${bags[@]}" \
    --init-from diffdesign_ros/diffusion/weights/prior_contain.pt --seed 4 --steps 2000 \
    --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 --top-percentile 0.0025 \
    --top-share 0.35 --quiet --out "$prior"
  w="{\"weights\": \"$prior\"}"
  ps+=("\"diffusion_ps_$variant\": $w")
  labels+=(diffusion_ps_$variant=diffusion_ps)
  if [ $variant != control ]; then
    refine+=("\"diffusion_refine_$variant\": $w")
    refines+=(diffusion_refine_$variant=diffusion_refine)
  fi
done
json=$(IFS=,; echo "{${ps[*]}}")
$dd study cost-vs-calls --out docs/figures/contain_prior_selection --variants contain --goals 16 \
  --goal-seed 777 --quiet --methods "${labels[@]}" --options "$json" > /dev/null
.venv/bin/python bench/paired_runs.py docs/figures/contain_prior_selection \
  diffusion_ps_cmaes:diffusion_ps_top diffusion_ps_beside:diffusion_ps_top \
  diffusion_ps_control:diffusion_ps_top diffusion_ps_beside:diffusion_ps_control
if [ "${1:-}" = --eval ]; then
  budgets=()
  for r in "${refines[@]}"; do budgets+=("${r%%=*}=256"); done
  json=$(IFS=,; echo "{${ps[*]},${refine[*]}}")
  $dd study cost-vs-calls --out docs/figures/contain_32_goals --variants contain --goals 32 \
    --quiet --methods "${labels[@]}" "${refines[@]}" --options "$json" \
    --budget "${budgets[@]}" > /dev/null
  .venv/bin/python bench/paired_runs.py docs/figures/contain_32_goals \
    diffusion_ps_cmaes:diffusion_ps diffusion_ps_beside:diffusion_ps \
    diffusion_ps_control:diffusion_ps diffusion_ps_beside:diffusion_ps_control \
    diffusion_ps_beside:cmaes
  .venv/bin/python bench/paired_runs.py docs/figures/contain_32_goals --calls 256 \
    diffusion_refine_cmaes:diffusion_refine diffusion_refine_beside:diffusion_refine \
    diffusion_refine_beside:cmaes
fi
