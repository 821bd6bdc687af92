#!/usr/bin/env bash
# How diffusion_refine splits its budget and starts its local search, chosen on 8 Contain
# goals of their own (seed 777, never the evaluation goals): calls on the prior (samples),
# CMA-ES's initial step (sigma_scale) and Adam on exact gradients instead of CMA-ES, each to 256
# calls beside diffusion_ps (64) and CMA-ES from the flat tool (1000). Resumable records in
# docs/figures/refine_selection/runs/; `--report` runs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
out=docs/figures/refine_selection
methods=(diffusion_ps cmaes refine_s16=diffusion_refine refine_s32=diffusion_refine
         refine_s64=diffusion_refine refine_s32_half=diffusion_refine
         refine_s32_double=diffusion_refine refine_adam=diffusion_refine)
options='{"refine_s16": {"samples": 16}, "refine_s32": {"samples": 32},
 "refine_s64": {"samples": 64}, "refine_s32_half": {"samples": 32, "sigma_scale": 0.5},
 "refine_s32_double": {"samples": 32, "sigma_scale": 2.0},
 "refine_adam": {"samples": 32, "refiner": "adam"}}'
budgets=(refine_s16=256 refine_s32=256 refine_s64=256 refine_s32_half=256 refine_s32_double=256
         refine_adam=256)
.venv/bin/diffdesign study cost-vs-calls --out $out --variants contain --goals 8 --goal-seed 777 \
  --methods "${methods[@]}" --options "$options" --budget "${budgets[@]}" --quiet "$@"
# Ramp, where the prior's samples cluster tightly (std 0.003) and CMA-ES's step from their
# spread is the floor min_sigma: the default against larger floors, 16 runs (seeds 0-15).
if [ "${1:-}" != --report ]; then
  .venv/bin/diffdesign study cost-vs-calls --out $out --variants ramp --goals 16 --quiet \
    --methods diffusion_refine refine_min01=diffusion_refine refine_min03=diffusion_refine \
    --options '{"refine_min01": {"min_sigma": 0.1}, "refine_min03": {"min_sigma": 0.3}}' \
    --budget diffusion_refine=256 refine_min01=256 refine_min03=256
fi
