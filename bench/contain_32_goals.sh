#!/usr/bin/env bash
# Contain without shift on 32 held-out goals (seed 4242; the first 8 are the cost-vs-calls
# study's): CEM and random search to 1000 calls, the shipped prior's `diffusion` and
# `diffusion_ps` to 64, and the same two methods with the prior shipped before it
# (`*_256`: trained on 256 designs a goal, CEM 192 + random search 64; kept as
# docs/figures/contain_32_goals/prior_contain_256.pt). Eight goals cannot tell a
# difference of 0.005 from 0; 32 can. Resumable: records in docs/figures/contain_32_goals/runs/
# are reused, rerun after a kill; two processes split the runs. About 45 min on 2 cores.
#
# Usage: bash bench/contain_32_goals.sh [--report]
set -euo pipefail
cd "$(dirname "$0")/.."
old='{"weights": "docs/figures/contain_32_goals/prior_contain_256.pt"}'
.venv/bin/diffdesign study cost-vs-calls --out docs/figures/contain_32_goals --variants contain \
  --goals 32 --quiet --methods cem random diffusion diffusion_ps diffusion_256=diffusion \
  diffusion_ps_256=diffusion_ps --options "{\"diffusion_256\": $old, \"diffusion_ps_256\": $old}" \
  "$@"
