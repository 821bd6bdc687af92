#!/usr/bin/env bash
# Reproduce the shipped diffusion priors (diffdesign_ros/diffusion/weights/prior_*.pt) from
# nothing: the ground-truth training campaign (recorded to bags), the datasets built from the
# bags, and the training runs. Resumable: the campaign skips runs whose bag is complete, and
# `train prior --resume` continues a stopped run (rerun this script after a kill).
#
# Training data: runs from the flat tool, as the paper's data are: CEM (192 calls, population
# 16) and random search (batches of 16) on the ground truth. Random search runs 1024 calls a
# goal on Contain and 64 on the other tasks: Contain's prior trained on 64 ends 0.010 worse
# after 64 calls on 32 held-out goals (docs/decisions/contain-prior-data.md). Contain's goals c are
# drawn with seed 0 from the in-distribution range (24 goals; 16 with the shift); the held-out
# evaluation goals of `diffdesign study efficiency` use seed 4242. The tasks without a goal c
# (ramp, obstacle, bimodal, multitool) get 16 runs a method (run seeds 0-15) and no validation
# split (there is no c to hold out). Each prior trains 10000 steps with its validation goals
# held out; Contain's is then fine-tuned twice on every goal, the validation goals included,
# a third time with its batches weighted toward each goal's best designs (cost percentile
# <= 0.0025, 35 % of a batch), and a fourth time on its campaign beside CMA-ES runs and runs
# where the prior is weakest (below).
# On 16 goals of their own (seed 777, bench/contain_prior_selection.sh) and on the 32
# evaluation goals these lower the best after 64 calls and leave the typical sample no worse
# (docs/decisions/contain-prior-data.md). Contain with shift's gets the CMA-ES round alone
# (on its 8 held-out goals diffusion_ps@64 -0.030 against the prior without it).
# Bi-modal's and Ramp's get the top-weighted round alone (docs/decisions/diffusion-prior.md,
# docs/decisions/cmaes-training-data.md: on Ramp it lowers diffusion_ps@64 by 0.068);
# Bi-modal's then one more on its campaign beside 16 CMA-ES runs (below). Adam
# is not in the data: a ground-truth gradient costs 9-10x a forward rollout (`diffdesign bench
# grad`), and Adam's best on Contain is worse than random search's at the same calls
# (BENCHMARKS.md).
#
# Usage: bash bench/reproduce_prior.sh [OUT] [TASK ...]   (OUT = data folder, default
#        data/prior; TASK default: every task)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-data/prior}
shift || true
tasks=("$@")
[ ${#tasks[@]} -eq 0 ] && tasks=(contain contain_shift ramp obstacle bimodal multitool)
dd=.venv/bin/diffdesign
weights=diffdesign_ros/diffusion/weights
for task in "${tasks[@]}"; do
  case $task in
    contain) runs=(--goals 24); val=(--val-goals 4); random_calls=1024; finetunes=3 ;;
    contain_shift) runs=(--goals 16); val=(--val-goals 4); random_calls=64; finetunes=0 ;;
    bimodal|ramp) runs=(--seeds 16); val=(--val-goals 0); random_calls=64; finetunes=1 ;;
    *) runs=(--seeds 16); val=(--val-goals 0); random_calls=64; finetunes=0 ;;
  esac
  prior=$weights/prior_$task.pt
  if [ "$finetunes" -gt 0 ] || [ "$task" = contain_shift ]; then
    prior=$out/prior_${task}_base.pt
  fi
  $dd dataset generate --out "$out/bags" --tasks "$task" "${runs[@]}" --methods cem \
    --budget 192 --options '{"cem": {"population": 16}}' --quiet
  $dd dataset generate --out "$out/bags" --tasks "$task" "${runs[@]}" --methods random \
    --budget "$random_calls" --options '{"random": {"batch": 16}}' --quiet
  # the CEM and random-search bags of every goal, goal by goal (CMA-ES bags join below)
  campaign=()
  for b in "$out"/bags/"$task"-c*/; do
    case $b in *-cem-s*|*-random-s*) campaign+=("$b") ;; esac
  done
  $dd dataset build "${campaign[@]}" --out "$out/$task.npz"
  resume=()
  [ -f "$out/train_$task/checkpoint.pt" ] && resume=(--resume)
  $dd train prior --data "$out/$task.npz" --run-dir "$out/train_$task" "${val[@]}" \
    --out "$prior" "${resume[@]}"
  # fine-tuning on every goal's bags, the validation goals' included (2000 steps at the
  # prior_trainer's learning rates, seeds 1, 2, ...); the last round weights the batches toward
  # the best designs of each goal, which sampling at percentile 0 asks for
  for ((r = 1; r <= finetunes; r++)); do
    next=$out/prior_${task}_ft$r.pt top=()
    if [ "$r" -eq "$finetunes" ]; then
      next=$weights/prior_$task.pt top=(--top-percentile 0.0025 --top-share 0.35)
    fi
    $dd train prior --bags "${campaign[@]}" --init-from "$prior" --seed "$r" \
      --steps 2000 --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 --quiet --out "$next" \
      "${top[@]}"
    prior=$next
  done
  # Contain's, Contain with shift's and Bi-modal's priors get one more top-weighted round on
  # their campaign beside CMA-ES runs of 1000 calls (one a training goal; Bi-modal: run seeds
  # 100-115, none an evaluation seed): each goal's best designs are then the best of both,
  # which the campaign alone never reached (docs/decisions/cmaes-training-data.md). The same
  # commands as bench/contain_cmaes_data.sh's `beside` priors (Contain; --shift) and
  # bench/cmaes_data.sh's `cmaes` prior, so they give the same files.
  cmaes=(--methods cmaes --budget 1000 --options '{"cmaes": {"population": 16, "sigma0": 0.3}}')
  if [ "$task" = contain ] || [ "$task" = bimodal ]; then
    mv "$prior" "$out/prior_${task}_top.pt"
  fi
  if [ "$task" = contain ] || [ "$task" = contain_shift ]; then
    from=$out/prior_${task}_top.pt seed=4 next=$out/prior_${task}_beside.pt
    [ "$task" = contain_shift ] && from=$prior seed=1 next=$weights/prior_$task.pt
    $dd dataset generate --out "$out/bags" --tasks "$task" "${runs[@]}" "${cmaes[@]}" --quiet
    $dd train prior --bags "${campaign[@]}" "$out"/bags/"$task"-c*-cmaes-s0/ \
      --init-from "$from" --seed "$seed" --steps 2000 --batch 256 --lr 3e-4 \
      --lr-final 3e-5 --ema 0.99 --top-percentile 0.0025 --top-share 0.35 --quiet --out "$next"
    prior=$next
  fi
  # Contain's round is then made again beside runs where that prior is weakest, the goals with
  # x >= 0.59 (16 goals of seed 11 drawn there, none a training or evaluation goal): CMA-ES
  # and that prior's diffusion_refine, 1000 calls each, the searches that win those goals
  # between them (bench/contain_corner_data.sh runs the same commands and scores the file).
  if [ "$task" = contain ]; then
    corner=$out/bags_contain_corner
    $dd dataset generate --out "$corner" --tasks contain --goals 16 --seed 11 \
      --goal-box 0.59 0.65 0.15 0.25 --methods cmaes diffusion_refine --budget 1000 --quiet \
      --options "{\"cmaes\": {\"population\": 16, \"sigma0\": 0.3}, \
\"diffusion_refine\": {\"weights\": \"$prior\"}}"
    $dd train prior --bags "${campaign[@]}" "$out"/bags/contain-c*-cmaes-s0/ "$corner" \
      --init-from "$from" --seed 4 --steps 2000 --batch 256 --lr 3e-4 --lr-final 3e-5 \
      --ema 0.99 --top-percentile 0.0025 --top-share 0.35 --quiet --out $weights/prior_contain.pt
  fi
  if [ "$task" = bimodal ]; then
    $dd dataset generate --out "$out/bags" --tasks "$task" "${runs[@]}" --first-seed 100 \
      "${cmaes[@]}" --quiet
    $dd train prior --bags "$out"/bags/"$task"-c000-*/ --init-from "$out/prior_${task}_top.pt" \
      --seed 1 --steps 2000 --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 \
      --top-percentile 0.0025 --top-share 0.35 --quiet --out "$prior"
  fi
done
sha256sum "$weights"/prior_*.pt
