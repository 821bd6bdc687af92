#!/usr/bin/env bash
# Does the scene prior learn from its own runs? (docs/decisions/scene-prior.md)
#
# The learning curve's best prior (1024 scenes x 64 CMA-ES calls) learns one CMA-ES run a
# training scene; on those scenes its own diffusion_ps beats them after 64 calls, so its runs
# hold better designs than its data. This is the loop the prior trainer runs for a task, over
# the family (bench/scene_prior.sh ships its result):
# 1. That prior's diffusion_ps (64 calls) on the first SCENES (default 1024: all) of its
#    1024 training scenes of seed 0 (data/scenes/train64_ps; about 10 s a scene on one core,
#    two processes split the folder, as they do every campaign below).
# 2. One top-weighted round from that prior on its whole CMA-ES campaign
#    (data/scenes/train64) beside those runs: 2000 steps, batches weighted toward each scene's
#    best 0.25 % of designs (35 %), seed 1, the task priors' CMA-ES round.
# 3. Scored as the learning curve scores a prior (bench/scene_prior_curve.sh): diffusion_ps to
#    64 calls on the 16 held-out scenes of seed 4242, paired with CMA-ES to 256 there
#    (docs/figures/scene_prior/curve/heldout_1024_c64_round<SCENES>.md).
# 4. Confirmed on a draw no decision had seen then: 32 scenes of seed 5353, CMA-ES to 256 calls and
#    both priors' diffusion_ps to 64 (data/scenes/confirm_<sha>), paired by scene
#    (docs/figures/scene_prior/curve/confirm_round<SCENES>.md; a round on other than 512
#    scenes is paired with the 512-scene round there too): the 16 held-out scenes of seed 4242
#    chose every point of the learning curve (bench/scene_prior_members.sh has since chosen
#    between its variants on both draws).
# Resumable: campaigns skip complete bags, the prior is kept, scored runs are bags.
#
# Usage: [SCENES=1024] bash bench/scene_prior_round.sh
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
data=data/scenes
out=docs/figures/scene_prior/curve
base=$data/curve/prior_scene_chain16_1024_c64.pt  # the learning curve's 1024 x 64 prior
if [ ! -f $base ]; then
  echo "$base is missing: run CALLS=64 SIZES=1024 bash bench/scene_prior_curve.sh first" >&2
  exit 2
fi
runs=$data/train64_ps
n=${SCENES:-1024}
prior=$data/curve/prior_scene_chain16_1024_c64_round$n.pt
ps="{\"diffusion_ps\": {\"weights\": \"$base\"}}"
source bench/twice.sh  # twice CMD: a campaign command on two processes
source bench/scene_scoring.sh  # copy_runs, score_prior
twice $dd dataset generate --out $runs --scenes "$n" --seed 0 --methods diffusion_ps \
  --budget 64 --options "$ps" --quiet
if [ ! -f $prior ]; then
  bags=()
  for ((i = 0; i < 1024; i++)); do
    bags+=("$data/train64/chain16_s0_$(printf %03d $i)-cmaes-s0")
  done
  for ((i = 0; i < n; i++)); do bags+=("$runs/chain16_s0_$(printf %03d $i)-diffusion_ps-s0"); done
  $dd train prior --bags "${bags[@]}" --init-from $base --seed 1 --steps 2000 --batch 256 \
    --lr 3e-4 --lr-final 3e-5 --ema 0.99 --top-percentile 0.0025 --top-share 0.35 --quiet \
    --out $prior
fi
copy_runs $data/curve/heldout_1024_c64_round$n $data/heldout/*-cmaes-s0
score_prior chain16 $data/curve/heldout_1024_c64_round$n $prior 4242 16 \
  $out/heldout_1024_c64_round$n diffusion_ps@16:cmaes@64 diffusion_ps@64:cmaes@256
cat $out/heldout_1024_c64_round$n.md
# 4. the confirmation draw
cmaes='{"cmaes": {"population": 16, "sigma0": 0.3}}'
confirm=$data/confirm
gen() { $dd dataset generate --out "$1" --scenes 32 --seed 5353 --budget "$2" --quiet "${@:3}"; }
twice gen $confirm 256 --methods cmaes --options "$cmaes"
others=()  # a round on other than 512 scenes is compared with the 512-scene round, if made
r512=$data/curve/prior_scene_chain16_1024_c64_round512.pt
[ "$n" = 512 ] || [ ! -f $r512 ] || others=($r512)
columns=()
for p in $base $prior "${others[@]}"; do
  sha=$(sha256sum "$p" | cut -c1-8)
  copy_runs ${confirm}_$sha $confirm/*-cmaes-s0
  score_prior chain16 ${confirm}_$sha "$p" 5353 32 $out/confirm_$sha diffusion_ps@16:cmaes@64 \
    diffusion_ps@64:cmaes@256
  columns+=("$out/confirm_$sha.json")
done
table=(--column "before=${columns[0]}" --column "round=${columns[1]}"
       --diff "round - before (paired)=round:before")
[ ${#columns[@]} = 2 ] || table+=(--column "round512=${columns[2]}"
                                  --diff "round - round512 (paired)=round:round512")
.venv/bin/python bench/paired_gaps.py --title 'on 32 scenes of seed 5353' \
  --pair diffusion_ps@16:cmaes@64 --pair diffusion_ps@64:cmaes@256 "${table[@]}" \
  | tee $out/confirm_round$n.md
