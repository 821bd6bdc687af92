#!/usr/bin/env bash
# The scene prior (docs/figures/scene_prior/): one prior for every scene of the chain16 family
# (physics/scenes.py), conditioned on the scene's 13 features, scored on scenes it never saw.
#
# 1. Training campaign: 64 scenes drawn with seed 0, CMA-ES (population 16, sigma0 0.3, from the
#    flat tool, 256 calls) on the ground truth, each run recorded with its definition.
# 2. The prior: 10000 steps on those bags (scene features in place of the task embedding and
#    goal c; 4 scenes held out for the validation loss), batches weighted toward each scene's
#    best designs as the shipped Contain prior's last round (percentile <= 0.0025, 35 %).
# 3. Held-out scenes: 16 scenes drawn with seed 4242 (a separate draw; no training scene
#    repeats), CMA-ES to 256 calls and the scene prior's diffusion_ps to 64 on each;
#    bench/paired_bags.py pairs them by scene.
# 4. Shipped tasks: the scene prior's diffusion_ps on the cost-vs-calls study's Contain goals and
#    Ramp seeds beside the task priors' records (the other four tasks are outside the family).
# Resumable: campaigns skip complete bags, the trained prior is kept, scored runs are records.
#
# Usage: [SCENES=64] bash bench/scene_prior.sh   (more training scenes: the learning curve in
#        docs/decisions/scene-prior.md; remove the shipped prior first to train it again)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
data=data/scenes
out=docs/figures/scene_prior
prior=diffdesign_ros/diffusion/weights/prior_scene_chain16.pt  # the shipped scene prior
cmaes='{"cmaes": {"population": 16, "sigma0": 0.3}}'
mkdir -p "$out"
$dd dataset generate --out $data/train --scenes "${SCENES:-64}" --seed 0 --methods cmaes \
  --budget 256 --options "$cmaes" --quiet
if [ ! -f "$prior" ]; then
  resume=()
  [ -f $data/train_run/checkpoint.pt ] && resume=(--resume)
  $dd train prior --bags $data/train --family chain16 --steps 10000 --val-goals 4 \
    --top-percentile 0.0025 --top-share 0.35 --run-dir $data/train_run --out "$prior" \
    "${resume[@]}" --quiet
fi
$dd dataset generate --out $data/heldout --scenes 16 --seed 4242 --methods cmaes --budget 256 \
  --options "$cmaes" --quiet
$dd dataset generate --out $data/heldout --scenes 16 --seed 4242 --methods diffusion_ps \
  --budget 64 --options "{\"diffusion_ps\": {\"weights\": \"$prior\"}}" --quiet
.venv/bin/python bench/paired_bags.py $data/heldout $out/heldout.json \
  --pair diffusion_ps@16:cmaes@64 --pair diffusion_ps@64:cmaes@256 \
  --pair diffusion_ps@16:cmaes@16 | tee $out/heldout.md
mkdir -p $out/tasks/runs
for f in docs/figures/cost_vs_calls/runs/{contain,ramp}-{diffusion_ps,cmaes}-c0*.json; do
  cp -n "$f" $out/tasks/runs/
done
o="{\"ps_scene\": {\"weights\": \"$prior\"}}"
$dd study cost-vs-calls --out $out/tasks --variants contain ramp --quiet \
  --methods ps_scene=diffusion_ps --options "$o" > /dev/null
$dd study cost-vs-calls --out $out/tasks --variants contain ramp --report --quiet \
  --methods diffusion_ps ps_scene=diffusion_ps cmaes --options "$o" > /dev/null
