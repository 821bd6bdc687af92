#!/usr/bin/env bash
# The scene prior of the chain16_shift family (docs/figures/scene_prior/shift/): the scenes of
# chain16 with the tool shift on (physics/scenes.py; 18 design dimensions, Contain with shift a
# member), made with the recipe bench/scene_prior.sh chose for chain16 and scored as it is.
#
# 1. Training campaign: 1024 scenes of seed 0, CMA-ES (population 16, sigma0 0.3, from the flat
#    tool, 64 calls) on the ground truth, each run recorded with its definition
#    (data/scenes_shift/train64).
# 2. The base prior: 10000 steps on those bags, batches weighted toward each scene's best
#    designs (percentile <= 0.0025, 35 %), no validation split (chain16's learning-curve point
#    at 1024 scenes of 64 calls).
# 3. One round on its own runs (chain16's bench/scene_prior_round.sh): its diffusion_ps (64
#    calls) on the first SCENES (default 1024, chain16's) training scenes
#    (data/scenes_shift/train64_ps), then 2000 top-weighted steps from it on the campaign
#    beside those runs, seed 1 (data/scenes_shift/prior_round<SCENES>.pt), made again beside
#    the 16 CMA-ES runs of Contain with shift's task-prior campaign as chain16's round is
#    (FAMILY=chain16_shift bench/scene_prior_members.sh): the shipped file (made when the
#    shipped file is missing).
# 4. Held-out scenes, drawn as chain16's are (the same seeds give the same scenes, shift on):
#    16 of seed 4242 and 32 of seed 5353, CMA-ES to 256 calls, and the base's and the shipped
#    prior's diffusion_ps to 64 (folders named after each prior's sha256), paired by scene
#    (bench/paired_bags.py).
# 5. Contain with shift: the shipped prior's diffusion_ps on the cost-vs-calls study's 8 goals
#    beside the task prior's and CMA-ES's records there, paired by goal against both.
# Every campaign runs on two processes (they split the folder). Resumable: campaigns skip
# complete bags, trained priors are kept, scored runs are records.
#
# Usage: bash bench/scene_prior_shift.sh   (remove the shipped prior first to train it again)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
fam=chain16_shift
data=data/scenes_shift
out=docs/figures/scene_prior/shift
prior=diffdesign_ros/diffusion/weights/prior_scene_$fam.pt  # the shipped scene prior
base=$data/prior_base.pt
cmaes='{"cmaes": {"population": 16, "sigma0": 0.3}}'
ps() { echo "{\"diffusion_ps\": {\"weights\": \"$1\"}}"; }
source bench/twice.sh  # twice CMD: a campaign command on two processes
source bench/scene_scoring.sh  # copy_runs, score_prior, score_tasks
gen() { $dd dataset generate --family $fam --quiet --out "$@"; }
bags_of() {  # DIR METHOD N: the bags of the first N training scenes' runs
  for ((i = 0; i < $3; i++)); do echo "$1/${fam}_s0_$(printf %03d $i)-$2-s0"; done
}
mkdir -p "$out" $data
twice gen $data/train64 --scenes 1024 --seed 0 --methods cmaes --budget 64 --options "$cmaes"
if [ ! -f $base ]; then  # the prior before its round (scored beside it below)
  mapfile -t bags < <(bags_of $data/train64 cmaes 1024)
  $dd train prior --bags "${bags[@]}" --family $fam --steps 10000 --val-goals 0 \
    --top-percentile 0.0025 --top-share 0.35 --run-dir $data/run --out $base --quiet
fi
for draw in 4242:16 5353:32; do  # the held-out scenes' CMA-ES runs (every prior is scored there)
  twice gen $data/heldout_s${draw%:*} --scenes "${draw#*:}" --seed "${draw%:*}" --methods cmaes \
    --budget 256 --options "$cmaes"
done
if [ ! -f "$prior" ]; then
  n=${SCENES:-1024}
  round=$data/prior_round$n.pt
  twice gen $data/train64_ps --scenes "$n" --seed 0 --methods diffusion_ps --budget 64 \
    --options "$(ps $base)"
  if [ ! -f $round ]; then
    mapfile -t bags < <(bags_of $data/train64 cmaes 1024
                        bags_of $data/train64_ps diffusion_ps "$n")
    $dd train prior --bags "${bags[@]}" --init-from $base --seed 1 --steps 2000 --batch 256 \
      --lr 3e-4 --lr-final 3e-5 --ema 0.99 --top-percentile 0.0025 --top-share 0.35 --quiet \
      --out $round
  fi
  made=$(FAMILY=$fam bash bench/scene_prior_members.sh)  # set -e stops here on its failure
  cp "$made" "$prior"
fi
records=()
for p in $base "$prior"; do
  sha=$(sha256sum "$p" | cut -c1-8)
  for draw in 4242:16 5353:32; do
    seed=${draw%:*} k=${draw#*:}
    copy_runs $data/heldout_s${seed}_$sha $data/heldout_s$seed/*-cmaes-s0
    score_prior $fam $data/heldout_s${seed}_$sha "$p" "$seed" "$k" $out/heldout_s${seed}_$sha \
      diffusion_ps@16:cmaes@64 diffusion_ps@64:cmaes@256 diffusion_ps@16:cmaes@16
    records+=("$out/heldout_s${seed}_$sha.json")
  done
done
# the records: base 4242, base 5353, shipped 4242, shipped 5353
old4=${records[0]} old5=${records[1]} new4=${records[2]} new5=${records[3]}
.venv/bin/python bench/paired_gaps.py --title "the shipped $fam prior" \
  --pair diffusion_ps@16:cmaes@64 --pair diffusion_ps@64:cmaes@256 \
  --pair diffusion_ps@16:cmaes@16 --column "16 scenes (4242)=$new4" \
  --column "32 scenes (5353)=$new5" --column "all 48=$new4,$new5" \
  --column "all 48, its base prior=$old4,$old5" \
  --diff "shipped - base (paired)=all 48:all 48, its base prior" | tee $out/heldout.md
score_tasks "$prior" $out/tasks contain_shift
