#!/usr/bin/env bash
# The cost-vs-calls study (docs/figures/cost_vs_calls/): every method on every task, ground
# truth, best energy against simulator calls. Resumable: finished runs are records in
# docs/figures/cost_vs_calls/runs/ and are reused; rerun after a kill. Needs the shipped
# priors of every task (bench/reproduce_prior.sh).
#
# Budgets: CEM and random search 1000 calls on Contain (the headline comparison), 500 on the
# other four tasks; the diffusion methods 64; Adam 64 on 8 runs for Contain and 4 for the other
# tasks, and `adam1000` (Adam to 1000 calls) on Contain with and without shift. A ground-truth
# gradient costs about 10x a forward rollout: an Adam run of 1000 calls takes 8-20 minutes
# (host-dependent), which is why it is a part of its own.
#
# The peers and the prior handed to a local search: `refine` (diffusion_refine to 256 calls on
# every task), `cmaes` (CMA-ES from the flat tool, sigma0 0.3, to 1000 calls on every task) and
# `bo` (BoTorch, q-LogNEI batches of 16, to 500 calls; its GP refit costs seconds a batch).
# Processes on one folder split its runs (each run is claimed while it runs): `bo-reverse`
# takes the tasks in the opposite order, so `bo` and `bo-reverse` side by side use two cores.
#
# Usage: bash bench/cost_vs_calls.sh
#          [contain|others|adam-others|adam-long|refine|cmaes|bo|bo-reverse|report]
#        (default: all but adam-long, refine, cmaes, bo and bo-reverse)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
out=docs/figures/cost_vs_calls
dpm='"sampler": "dpm2m", "steps": 12'
options="{\"diffusion_dpm\": {$dpm}, \"diffusion_ps_dpm\": {$dpm}}"
methods=(cem random diffusion diffusion_ps diffusion_dpm=diffusion diffusion_ps_dpm=diffusion_ps)
others=(ramp obstacle bimodal multitool)
short=()
for t in "${others[@]}"; do short+=("$t/cem=500" "$t/random=500"); done
part=${1:-all}
case $part in
  all | contain | others | adam-others | adam-long | refine | cmaes | bo | bo-reverse | report) ;;
  *) echo "usage: bash bench/cost_vs_calls.sh [PART]; PART: all contain others adam-others" \
       "adam-long refine cmaes bo bo-reverse report (got '$part')" >&2; exit 2 ;;
esac
if [ "$part" = contain ] || [ "$part" = all ]; then
  $dd study cost-vs-calls --out $out --variants contain contain_shift --quiet \
    --methods "${methods[@]}" adam --options "$options" > /dev/null
fi
if [ "$part" = others ] || [ "$part" = all ]; then
  $dd study cost-vs-calls --out $out --variants "${others[@]}" --quiet \
    --methods "${methods[@]}" --options "$options" --budget "${short[@]}" > /dev/null
fi
if [ "$part" = adam-others ] || [ "$part" = all ]; then
  $dd study cost-vs-calls --out $out --variants "${others[@]}" --quiet --goals 4 \
    --methods adam > /dev/null
fi
if [ "$part" = adam-long ]; then
  $dd study cost-vs-calls --out $out --variants contain contain_shift --quiet \
    --methods adam1000=adam --budget adam1000=1000 > /dev/null
fi
every=(contain contain_shift "${others[@]}")
if [ "$part" = refine ]; then
  $dd study cost-vs-calls --out $out --variants "${every[@]}" --quiet \
    --methods diffusion_refine --budget diffusion_refine=256 > /dev/null
fi
if [ "$part" = cmaes ]; then
  $dd study cost-vs-calls --out $out --variants "${every[@]}" --quiet --methods cmaes > /dev/null
fi
if [ "$part" = bo ]; then
  $dd study cost-vs-calls --out $out --variants "${every[@]}" --quiet --methods bo > /dev/null
fi
if [ "$part" = bo-reverse ]; then
  $dd study cost-vs-calls --out $out --variants multitool bimodal obstacle ramp contain_shift \
    contain --quiet --methods bo > /dev/null
fi
# The report of every finished run (runs nothing).
$dd study cost-vs-calls --out $out --report --quiet --methods "${methods[@]}" adam \
  adam1000=adam diffusion_refine cmaes bo --options "$options" --budget "${short[@]}" \
  adam1000=0 contain/adam1000=1000 contain_shift/adam1000=1000 diffusion_refine=256
# The claim against the peers, and where the prior falls short goal by goal (runs nothing).
.venv/bin/python bench/peer_claims.py $out --json $out/peer_claims.json \
  --per-goal $out/per_goal.md --versus bo:cmaes --versus diffusion_refine:bo > /dev/null
