#!/usr/bin/env bash
# Reproduce the shipped diffusion priors (diffdesign_ros/diffusion/weights/prior_*.pt) from
# nothing: the ground-truth training campaign (recorded to bags), the datasets built from the
# bags, and the training runs. Resumable: the campaign skips runs whose bag is complete, and
# `train prior --resume` continues a stopped run (rerun this script after a kill).
#
# Training goals c: drawn with seed 0 from each task's in-distribution range (the held-out
# evaluation goals of `diffdesign study efficiency` use seed 4242). Runs start from the flat
# tool, as the paper's data do: CEM (192 calls, population 16) and random search (64 calls).
# Adam is not in the data: the ground truth has no gradients yet, and the learned simulator's
# gradients cost about 1.1 s a design on this CPU.
#
# Usage: bash bench/reproduce_prior.sh [OUT]   (OUT = data folder, default data/prior)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-data/prior}
dd=.venv/bin/diffdesign
weights=diffdesign_ros/diffusion/weights
campaign() {  # task goals
  $dd dataset generate --out "$out/bags" --tasks "$1" --goals "$2" --methods cem --budget 192 \
    --options '{"cem": {"population": 16}}' --quiet
  $dd dataset generate --out "$out/bags" --tasks "$1" --goals "$2" --methods random \
    --budget 64 --options '{"random": {"batch": 16}}' --quiet
}
campaign contain 24
campaign contain_shift 16
$dd dataset build "$out"/bags/contain-c*/ --out "$out/contain.npz"
$dd dataset build "$out"/bags/contain_shift-c*/ --out "$out/contain_shift.npz"
for task in contain contain_shift; do
  resume=()
  [ -f "$out/train_$task/checkpoint.pt" ] && resume=(--resume)
  $dd train prior --data "$out/$task.npz" --run-dir "$out/train_$task" \
    --out "$weights/prior_$task.pt" "${resume[@]}"
done
sha256sum "$weights"/prior_*.pt
