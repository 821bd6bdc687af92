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
#    own runs (SCENES=1024 bench/scene_prior_round.sh: its diffusion_ps on every training
#    scene, fine-tuned on the campaign beside them; a round on 512 of them scores the same on
#    the held-out scenes and 0.025 worse on Ramp), made again with the CMA-ES runs of the
#    members that have task priors (Contain's 40 goals, Ramp's 16 runs) beside the rest
#    (bench/scene_prior_members.sh): the shipped file (docs/decisions/scene-prior.md).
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
source bench/twice.sh  # twice CMD: a campaign command on two processes
source bench/scene_scoring.sh  # copy_runs, score_prior, score_tasks
twice $dd dataset generate --out $train --scenes "$scenes" --seed 0 --methods cmaes \
  --budget "$calls" --options "$cmaes" --quiet
# the held-out scenes' CMA-ES runs (the curve and the round score their priors against them)
twice $dd dataset generate --out $data/heldout --scenes 16 --seed 4242 --methods cmaes \
  --budget 256 --options "$cmaes" --quiet
if [ ! -f "$prior" ]; then
  CALLS=$calls SIZES=$scenes bash bench/scene_prior_curve.sh
  SCENES=$scenes bash bench/scene_prior_round.sh
  made=$(bash bench/scene_prior_members.sh)  # set -e stops here on its failure
  cp "$made" "$prior"
fi
sha=$(sha256sum "$prior" | cut -c1-8)
copy_runs $data/heldout_$sha $data/heldout/*-cmaes-s0
score_prior chain16 $data/heldout_$sha "$prior" 4242 16 $out/heldout \
  diffusion_ps@16:cmaes@64 diffusion_ps@64:cmaes@256 diffusion_ps@16:cmaes@16
cat $out/heldout.md
mapfile -t seen < <(for ((i = 0; i < 8; i++)); do echo "$train/chain16_s0_00$i-cmaes-s0"; done)
copy_runs $data/train_eval_$sha "${seen[@]}"
score_prior chain16 $data/train_eval_$sha "$prior" 0 8 $out/training_scenes \
  diffusion_ps@16:cmaes@$calls diffusion_ps@64:cmaes@$calls
cat $out/training_scenes.md
score_tasks "$prior" $out/tasks contain ramp
