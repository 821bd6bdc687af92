#!/usr/bin/env bash
# The scene prior (docs/figures/scene_prior/): one prior for every scene of the chain16 family
# (physics/scenes.py), conditioned on the scene's 13 features, scored on scenes it never saw.
#
# 1. Training campaign: 1024 scenes drawn with seed 0, CMA-ES (population 16, sigma0 0.3, from
#    the flat tool, 64 calls) on the ground truth, each run recorded with its definition
#    (data/scenes/train64; about 80 min on one core, two processes on the same folder split
#    it). Many scenes with short runs beat fewer scenes with longer ones at the same cost, and
#    runs of 16 calls are too short (docs/decisions/scene-prior.md).
# 2. The prior: 10000 steps on those bags (scene features in place of the task embedding and
#    goal c; no validation split), batches weighted toward each scene's best designs as the
#    shipped Contain prior's last round (percentile <= 0.0025, 35 %): the learning curve's
#    point at 1024 scenes of 64 calls (bench/scene_prior_curve.sh). Then one more round on its
#    own runs (bench/scene_prior_round.sh: its diffusion_ps on 512 of the training scenes,
#    fine-tuned on the campaign beside them): the shipped file.
# 3. Held-out scenes: 16 scenes drawn with seed 4242 (a separate draw; no training scene
#    repeats), CMA-ES to 256 calls (data/scenes/heldout) and the prior's diffusion_ps to 64 on
#    each, in a folder named after the prior's sha256 (a prior trained again is scored again);
#    bench/paired_bags.py pairs them by scene. The first 8 training scenes the same way, against
#    their own training runs.
# 4. Shipped tasks: the scene prior's diffusion_ps on the cost-vs-calls study's Contain goals and
#    Ramp seeds beside the task priors' and CMA-ES's records (the other four tasks are outside
#    the family), paired by goal against both; a prior trained by this run replaces the old
#    prior's records.
# Resumable: campaigns skip complete bags, the trained prior is kept, scored runs are records.
#
# Usage: bash bench/scene_prior.sh   (remove the shipped prior first to train it again)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
data=data/scenes
out=docs/figures/scene_prior
prior=diffdesign_ros/diffusion/weights/prior_scene_chain16.pt  # the shipped scene prior
cmaes='{"cmaes": {"population": 16, "sigma0": 0.3}}'
scenes=1024 calls=64
train=$data/train$calls
mkdir -p "$out"
$dd dataset generate --out $train --scenes "$scenes" --seed 0 --methods cmaes \
  --budget "$calls" --options "$cmaes" --quiet
if [ ! -f "$prior" ]; then
  CALLS=$calls SIZES=$scenes bash bench/scene_prior_curve.sh
  bash bench/scene_prior_round.sh
  cp $data/curve/prior_scene_chain16_${scenes}_c${calls}_round512.pt "$prior"
fi
sha=$(sha256sum "$prior" | cut -c1-8)
ps="{\"diffusion_ps\": {\"weights\": \"$prior\"}}"
$dd dataset generate --out $data/heldout --scenes 16 --seed 4242 --methods cmaes --budget 256 \
  --options "$cmaes" --quiet
eval=$data/heldout_$sha
mkdir -p $eval
for b in $data/heldout/*-cmaes-s0; do cp -rn "$b" $eval/; done
$dd dataset generate --out $eval --scenes 16 --seed 4242 --methods diffusion_ps --budget 64 \
  --options "$ps" --quiet
.venv/bin/python bench/paired_bags.py $eval $out/heldout.json \
  --pair diffusion_ps@16:cmaes@64 --pair diffusion_ps@64:cmaes@256 \
  --pair diffusion_ps@16:cmaes@16 | tee $out/heldout.md
seen=$data/train_eval_$sha
mkdir -p $seen
for ((i = 0; i < 8; i++)); do cp -rn "$train/chain16_s0_00$i-cmaes-s0" $seen/; done
$dd dataset generate --out $seen --scenes 8 --seed 0 --methods diffusion_ps --budget 64 \
  --options "$ps" --quiet
.venv/bin/python bench/paired_bags.py $seen $out/training_scenes.json \
  --pair diffusion_ps@16:cmaes@$calls --pair diffusion_ps@64:cmaes@$calls \
  | tee $out/training_scenes.md
mkdir -p $out/tasks/runs
# the task priors' and CMA-ES's records as the cost-vs-calls study has them now (a task prior
# shipped since replaces its old records here)
cp docs/figures/cost_vs_calls/runs/{contain,ramp}-{diffusion_ps,cmaes}-c0*.json $out/tasks/runs/
o="{\"ps_scene\": {\"weights\": \"$prior\"}}"
# records of another scene prior than the shipped one are scored again
for f in $out/tasks/runs/*-ps_scene-*.json; do
  if [ -f "$f" ] && ! grep -q "sha256:$sha" "$f"; then rm "$f"; fi
done
$dd study cost-vs-calls --out $out/tasks --variants contain ramp --quiet \
  --methods ps_scene=diffusion_ps --options "$o" > /dev/null
$dd study cost-vs-calls --out $out/tasks --variants contain ramp --report --quiet \
  --methods diffusion_ps ps_scene=diffusion_ps cmaes --options "$o" > /dev/null
for task in contain ramp; do  # against the task prior, then against CMA-ES at 4x the calls
  {
    .venv/bin/python bench/paired_runs.py $out/tasks --variant $task ps_scene:diffusion_ps
    for c in 16 64; do
      .venv/bin/python bench/paired_runs.py $out/tasks --variant $task ps_scene:cmaes \
        --calls $c --baseline-calls $((4 * c)) | grep '^ps_scene - cmaes, best'
    done
  } | tee $out/tasks/$task.txt
done
rm $out/tasks/runs/{contain,ramp}-{diffusion_ps,cmaes}-c0*.json  # copies of the study's records
