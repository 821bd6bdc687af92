#!/usr/bin/env bash
# Does CMA-ES data move Contain's prior? (docs/decisions/cmaes-training-data.md)
#
# Contain's prior before its CMA-ES round (data/prior/prior_contain_top.pt, which
# bench/reproduce_prior.sh keeps) learns CEM and random search runs whose best design a goal
# averages -0.360 on its 24 training goals; CMA-ES after 1000 calls reaches -0.390 on held-out
# goals.
# 1. CMA-ES (population 16, sigma0 0.3, from the flat tool, 1000 calls) on the same 24 training
#    goals (seed-0 draw, as bench/reproduce_prior.sh draws them), recorded to bags, beside
#    that prior's own campaign (CEM 192 calls and random search 1024 a goal), which
#    `bash bench/reproduce_prior.sh data/prior contain` makes.
# 2. That prior fine-tuned one more round by the recipe of its last round (2000 steps, batches
#    weighted toward each goal's best 0.25 % of designs, 35 %; seed 4) on
#      cmaes    the CMA-ES runs alone,
#      beside   the campaign and the CMA-ES runs (each goal's best designs are the best of both),
#      control  the campaign alone (what one more round gives without new data).
# 3. Scored as Contain's priors are chosen: diffusion_ps for 64 calls on the 16 selection goals
#    of seed 777 (docs/figures/contain_prior_selection/, labels diffusion_ps_<variant>, beside
#    that prior, diffusion_ps_top, and random search's 1000 calls).
# With --eval, also on the 32 evaluation goals (docs/figures/contain_32_goals/: diffusion_ps to
# 64 calls, and diffusion_refine to 256 for cmaes and beside, beside CMA-ES to 1000).
# With --shift, the `beside` round for Contain with shift instead: CMA-ES on its 16 training
# goals, reproduce_prior.sh's prior for it before the round (data/prior/
# prior_contain_shift_base.pt) fine-tuned on its campaign beside them (the shipped file:
# reproduce_prior.sh runs the same command), scored on the cost-vs-calls study's 8 held-out
# goals (diffusion_ps to 64, diffusion_refine to 256) in docs/figures/top_round/contain_shift/
# beside bench/top_round.sh's round on the campaign alone (ps_top, refine_top: the control),
# the prior shipped before it (ps_before, refine_before: sha256 21eb8ca3, records copied from
# the cost-vs-calls study when it was replaced) and the study's peers.
# Resumable: campaigns skip complete bags, priors are kept, scored runs are records.
#
# Usage: bash bench/contain_cmaes_data.sh [--eval | --shift]
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
cmaes=(--methods cmaes --budget 1000 --options '{"cmaes": {"population": 16, "sigma0": 0.3}}')
# the recipe of that prior's last round: 2000 steps, batches toward each goal's best
round=(--steps 2000 --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 --top-percentile 0.0025
       --top-share 0.35 --quiet)
campaign_of() {  # the CEM and random-search bags of a task's campaign, goal by goal
  campaign=()
  for b in data/prior/bags/"$1"-c*/; do
    case $b in *-cem-s*|*-random-s*) campaign+=("$b") ;; esac
  done
}
if [ "${1:-}" = --shift ]; then
  task=contain_shift out=docs/figures/top_round/contain_shift
  bags=data/cmaes_data/bags_$task prior=docs/figures/cmaes_data/priors/prior_${task}_beside.pt
  base=data/prior/prior_${task}_base.pt
  if [ ! -f $base ]; then
    echo "$base is missing: run bash bench/reproduce_prior.sh data/prior $task first" >&2
    exit 2
  fi
  $dd dataset generate --out $bags --tasks $task --goals 16 "${cmaes[@]}" --quiet
  campaign_of $task
  [ -f $prior ] || $dd train prior --bags "${campaign[@]}" $bags --init-from $base --seed 1 \
    "${round[@]}" --out $prior
  w="{\"weights\": \"$prior\"}"
  $dd study cost-vs-calls --out $out --variants $task --quiet \
    --methods ps_beside=diffusion_ps refine_beside=diffusion_refine \
    --options "{\"ps_beside\": $w, \"refine_beside\": $w}" --budget refine_beside=256 > /dev/null
  .venv/bin/python bench/paired_runs.py $out ps_beside:ps_before ps_beside:ps_top
  .venv/bin/python bench/paired_runs.py $out --calls 256 refine_beside:refine_before \
    refine_beside:refine_top
  exit 0
fi
cmaes_bags=data/cmaes_data/bags_contain
priors=docs/figures/cmaes_data/priors
mkdir -p $priors
# the prior these rounds start from: Contain's recipe before its CMA-ES round, which
# bench/reproduce_prior.sh keeps (the shipped file has had that round and one more since)
before=data/prior/prior_contain_top.pt
if [ ! -f $before ]; then
  echo "$before is missing: run bash bench/reproduce_prior.sh data/prior contain first" >&2
  exit 2
fi
$dd dataset generate --out $cmaes_bags --tasks contain --goals 24 --seed 0 "${cmaes[@]}" --quiet
campaign_of contain
ps=() refine=() labels=() refines=()
for variant in cmaes beside control; do
  case $variant in
    cmaes) bags=($cmaes_bags) ;;
    beside) bags=("${campaign[@]}" $cmaes_bags) ;;
    control) bags=("${campaign[@]}") ;;
  esac
  prior=$priors/prior_contain_$variant.pt
  [ -f "$prior" ] || $dd train prior --bags "${bags[@]}" --init-from "$before" --seed 4 \
    "${round[@]}" --out "$prior"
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
