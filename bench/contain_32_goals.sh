#!/usr/bin/env bash
# Contain without shift on 32 held-out goals (seed 4242; the first 8 are the cost-vs-calls
# study's): CEM, random search and CMA-ES (the strongest peer) to 1000 calls, BO to 500, the
# shipped prior's `diffusion` and `diffusion_ps` to 64 and `diffusion_refine` to 256, and the
# first two with four other priors:
#   *_256   the prior shipped before the deeper data (256 designs a goal, CEM 192 + random
#           search 64; kept as docs/figures/contain_32_goals/prior_contain_256.pt)
#   *_base  the shipped recipe before its fine-tuning rounds (10000 steps, 4 goals held
#           out; bench/reproduce_prior.sh writes data/prior/prior_contain_base.pt)
#   *_30k   the same trained 30000 steps (bench/contain_prior_selection.sh writes it)
#   *_ft2   the shipped recipe before its top-weighted fine-tuning round (bench/reproduce_prior.sh
#           writes data/prior/prior_contain_ft2.pt)
#   *_top   the shipped recipe before its two rounds beside CMA-ES runs
#           (bench/reproduce_prior.sh writes data/prior/prior_contain_top.pt)
# The prior before the last of those rounds, `*_beside`, is scored by
# bench/contain_cmaes_data.sh --eval, the shipped one's first form, `*_corner`, by
# bench/contain_corner_data.sh.
# A label whose file is not here is run where it is and reported from its records alone.
# Eight goals cannot tell a difference of 0.005 from 0; 32 can. Resumable: records in
# docs/figures/contain_32_goals/runs/ are reused, rerun after a kill; two processes split the
# runs. About 45 min on 2 cores, and BO's 24 goals (the first 8 are cost_vs_calls' records)
# about 2 hours more (9-17 min a run on one core).
#
# Usage: bash bench/contain_32_goals.sh [--report]
set -euo pipefail
cd "$(dirname "$0")/.."
old='{"weights": "docs/figures/contain_32_goals/prior_contain_256.pt"}'
labels=(cem random cmaes bo diffusion diffusion_ps diffusion_refine diffusion_256=diffusion
        diffusion_ps_256=diffusion_ps)
options="\"diffusion_256\": $old, \"diffusion_ps_256\": $old"
for pair in base:data/prior/prior_contain_base.pt 30k:data/selftrain/len/prior_s30000_v4.pt \
  ft2:data/prior/prior_contain_ft2.pt top:data/prior/prior_contain_top.pt; do
  tag=${pair%%:*} file=${pair#*:}
  if [ -f "$file" ] || [ "${1:-}" = --report ]; then
    labels+=(diffusion_$tag=diffusion diffusion_ps_$tag=diffusion_ps)
    options+=", \"diffusion_$tag\": {\"weights\": \"$file\"}"
    options+=", \"diffusion_ps_$tag\": {\"weights\": \"$file\"}"
  fi
  if [ $tag = top ] && { [ -f "$file" ] || [ "${1:-}" = --report ]; }; then
    labels+=(diffusion_refine_top=diffusion_refine)
    options+=", \"diffusion_refine_top\": {\"weights\": \"$file\"}"
  fi
done
.venv/bin/diffdesign study cost-vs-calls --out docs/figures/contain_32_goals --variants contain \
  --goals 32 --quiet --methods "${labels[@]}" --options "{$options}" \
  --budget diffusion_refine=256 diffusion_refine_top=256 "$@"
# The claim against the peers, and where the prior falls short goal by goal (runs nothing).
.venv/bin/python bench/peer_claims.py docs/figures/contain_32_goals \
  --json docs/figures/contain_32_goals/peer_claims.json \
  --per-goal docs/figures/contain_32_goals/per_goal.md > /dev/null
