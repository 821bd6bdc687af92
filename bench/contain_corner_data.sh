#!/usr/bin/env bash
# Does data where the prior is weak move Contain's prior there?
# (docs/decisions/cmaes-training-data.md)
#
# On the 32 evaluation goals, the shortfall of the prior before's diffusion_refine against the
# searches sat at goals with x >= 0.59 (docs/figures/contain_32_goals/per_goal_beside.md,
# written below); 6 of its 24 training goals lie there, and their best training design
# averages -0.302 against -0.379 elsewhere.
# 1. A corner campaign: 16 goals drawn with seed 11 from the box x in [0.59, 0.65] (y over
#    the whole range; none is a training or evaluation goal), each with CMA-ES (population 16,
#    sigma0 0.3, from the flat tool) and the prior shipped before's diffusion_refine
#    (data/prior/prior_contain_beside.pt), 1000 calls each: the two searches that win the
#    corner's evaluation goals between them (data/prior/bags_contain_corner; two processes
#    split it).
# 2. That prior's last round again (from data/prior/prior_contain_top.pt, seed 4, 2000
#    top-weighted steps) on its bags (the campaign and CMA-ES on the 24 training goals) beside
#    the corner runs: docs/figures/cmaes_data/priors/prior_contain_corner.pt, which
#    bench/reproduce_prior.sh makes with the same commands as the shipped prior_contain.pt.
# 3. Scored as the shipped prior was chosen: diffusion_ps to 64 calls on the 16 selection
#    goals of seed 777 (docs/figures/contain_prior_selection/, against diffusion_ps_beside:
#    the prior before; bench/contain_cmaes_data.sh's priors are reported beside it), then on the 32 evaluation goals diffusion_ps to 64 and
#    diffusion_refine to 256 (docs/figures/contain_32_goals/, labels *_corner), paired by goal
#    against the prior before's and against CMA-ES after 1000 calls.
# Resumable: campaigns skip complete bags, the prior is kept, scored runs are records.
#
# Usage: bash bench/contain_corner_data.sh
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
source bench/twice.sh  # twice CMD: a campaign command on two processes
shipped=data/prior/prior_contain_beside.pt  # the prior before, bench/reproduce_prior.sh's
before=data/prior/prior_contain_top.pt
for f in $shipped $before; do
  if [ ! -f $f ]; then
    echo "$f is missing: run bash bench/reproduce_prior.sh data/prior contain first" >&2
    exit 2
  fi
done
corner=data/prior/bags_contain_corner
prior=docs/figures/cmaes_data/priors/prior_contain_corner.pt
twice $dd dataset generate --out $corner --tasks contain --goals 16 --seed 11 \
  --goal-box 0.59 0.65 0.15 0.25 --methods cmaes diffusion_refine --budget 1000 --quiet \
  --options "{\"cmaes\": {\"population\": 16, \"sigma0\": 0.3}, \
\"diffusion_refine\": {\"weights\": \"$shipped\"}}"
if [ ! -f $prior ]; then
  bags=()
  for b in data/prior/bags/contain-c*/; do
    case $b in *-cem-s*|*-random-s*) bags+=("$b") ;; esac
  done
  $dd train prior --bags "${bags[@]}" data/prior/bags/contain-c*-cmaes-s0/ $corner \
    --init-from $before --seed 4 --steps 2000 --batch 256 --lr 3e-4 --lr-final 3e-5 \
    --ema 0.99 --top-percentile 0.0025 --top-share 0.35 --quiet --out $prior
fi
w="{\"weights\": \"$prior\"}"
labels=(diffusion_ps_corner=diffusion_ps) options="\"diffusion_ps_corner\": $w"
for v in beside cmaes control; do  # bench/contain_cmaes_data.sh's priors, where they are here
  f=docs/figures/cmaes_data/priors/prior_contain_$v.pt
  [ -f $f ] || continue
  labels+=(diffusion_ps_$v=diffusion_ps) options+=", \"diffusion_ps_$v\": {\"weights\": \"$f\"}"
done
$dd study cost-vs-calls --out docs/figures/contain_prior_selection --variants contain --goals 16 \
  --goal-seed 777 --quiet --methods "${labels[@]}" --options "{$options}" > /dev/null
.venv/bin/python bench/paired_runs.py docs/figures/contain_prior_selection \
  diffusion_ps_corner:diffusion_ps_beside
$dd study cost-vs-calls --out docs/figures/contain_32_goals --variants contain --goals 32 \
  --quiet --methods diffusion_ps_corner=diffusion_ps diffusion_refine_corner=diffusion_refine \
  --options "{\"diffusion_ps_corner\": $w, \"diffusion_refine_corner\": $w}" \
  --budget diffusion_refine_corner=256 > /dev/null
.venv/bin/python bench/paired_runs.py docs/figures/contain_32_goals \
  diffusion_ps_corner:diffusion_ps diffusion_ps_corner:cmaes
.venv/bin/python bench/paired_runs.py docs/figures/contain_32_goals --calls 256 \
  diffusion_refine_corner:diffusion_refine diffusion_refine_corner:cmaes
.venv/bin/python bench/peer_claims.py docs/figures/contain_32_goals \
  --prior diffusion_refine_corner | grep -v '^|'
# the 32-goal tables as their own study writes them (the call above wrote them for its labels)
bash bench/contain_32_goals.sh > /dev/null
# where the prior before fell short, goal by goal (the reason for the corner campaign)
.venv/bin/python bench/peer_claims.py docs/figures/contain_32_goals \
  --prior diffusion_refine_beside --per-goal docs/figures/contain_32_goals/per_goal_beside.md > /dev/null
