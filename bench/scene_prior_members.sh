#!/usr/bin/env bash
# A scene prior's round beside CMA-ES runs on the family's members that have task priors
# (docs/decisions/scene-prior.md): the shipped prior_scene_chain16.pt and
# prior_scene_chain16_shift.pt.
#
# Contain (every goal c) and Ramp are chain16 members, Contain with shift a chain16_shift one.
# They are corners of their family (no walls, the longest tool, the fluid near the anchor), and
# few of the family campaign's 1024 scenes are like them: chain16's round on the family alone
# (bench/scene_prior_round.sh, sha256 662983b6) trails their task priors by 0.038 (Contain)
# and 0.036 (Ramp) after 64 calls, and CMA-ES after 256 by 0.010 on Contain.
# 1. CMA-ES runs (population 16, sigma0 0.3, from the flat tool, 1000 calls) on the members,
#    by the commands that made them (a complete bag is skipped):
#      contain: the 24 training goals (seed 0, data/prior/bags) and 16 corner goals (seed 11,
#        x in [0.59, 0.65], data/prior/bags_contain_corner) of its task prior's campaign
#        (bench/reproduce_prior.sh);
#      ramp: 16 runs of seeds 100-115 (data/cmaes_data/bags_ramp) of bench/cmaes_data.sh (its
#        task prior learns none: they add nothing there);
#      contain_shift: the 16 training goals (seed 0, data/prior/bags) of its task prior's
#        campaign (bench/reproduce_prior.sh).
#    None is a goal or seed the cost-vs-calls study scores (its Contain goals are of seed 4242,
#    its Ramp runs of seeds 0-7).
# 2. The family's round (from its 1024 x 64 prior, 2000 top-weighted steps, seed 1, on the
#    family's CMA-ES campaign beside the prior's own diffusion_ps runs on all 1024 training
#    scenes) made again with those runs beside the rest.
# 3. Scored as the round was: diffusion_ps to 64 calls on the 48 held-out scenes (16 of seed
#    4242, 32 of seed 5353) against CMA-ES to 256 there, and on the cost-vs-calls study's goals
#    of the members (docs/figures/scene_prior/[shift/]members_<MEMBERS>/); then paired by scene
#    with the round without them on the 48 (heldout48.md there; the round is scored first
#    where its records are missing).
# Resumable: campaigns skip complete bags, the prior is kept, scored runs are bags (in folders
# named after the prior's sha256) and records.
#
# Usage: [FAMILY=chain16|chain16_shift] [MEMBERS="contain ramp"] \
#          bash bench/scene_prior_members.sh
#        (MEMBERS default: "contain ramp" for chain16, contain_shift for chain16_shift; prints
#        the prior's path last, and nothing else on stdout)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
fam=${FAMILY:-chain16}
case $fam in
  chain16)
    data=data/scenes allowed="contain ramp" out=docs/figures/scene_prior
    base=$data/curve/prior_scene_chain16_1024_c64.pt  # the learning curve's 1024 x 64 prior
    round=$data/curve/prior_scene_chain16_1024_c64_round1024.pt  # the round without them
    prior=$data/curve/prior_scene_chain16_1024_c64_round1024
    held=($data/heldout $data/confirm) tasks=(contain ramp)
    ;;
  chain16_shift)
    data=data/scenes_shift allowed=contain_shift out=docs/figures/scene_prior/shift
    base=$data/prior_base.pt round=$data/prior_round1024.pt prior=$data/prior_round1024
    held=($data/heldout_s4242 $data/heldout_s5353) tasks=(contain_shift)
    ;;
  *) echo "FAMILY: chain16 or chain16_shift, got $fam" >&2; exit 2 ;;
esac
members=${MEMBERS:-$allowed}
for m in $members; do
  if [[ " $allowed " != *" $m "* ]] || [ "$(tr ' ' '\n' <<< "$members" | grep -cx "$m")" != 1 ]
  then
    echo "MEMBERS: each of $allowed at most once for $fam, got \"$members\"" >&2
    exit 2
  fi
done
for need in $base $round "${held[@]}"; do
  if [ ! -e $need ]; then
    echo "$need is missing: run SCENES=1024 bash bench/scene_prior_round.sh (chain16) or the" \
      "campaigns of bench/scene_prior_shift.sh first" >&2
    exit 2
  fi
done
was=$(sha256sum $round | cut -c1-8)
if [ $fam = chain16 ]; then  # bench/scene_prior_round.sh scored the round there
  before=($out/curve/heldout_1024_c64_round1024 $out/curve/confirm_$was)
else
  before=($out/heldout_s4242_$was $out/heldout_s5353_$was)
fi
tag=${members// /_}
out=$out/members_$tag
prior=${prior}_$tag.pt
cmaes=(--methods cmaes --budget 1000 --options '{"cmaes": {"population": 16, "sigma0": 0.3}}')
runs=()
for m in $members; do
  case $m in
    contain)
      $dd dataset generate --out data/prior/bags --tasks contain --goals 24 "${cmaes[@]}" --quiet \
        > /dev/null
      $dd dataset generate --out data/prior/bags_contain_corner --tasks contain --goals 16 \
        --seed 11 --goal-box 0.59 0.65 0.15 0.25 "${cmaes[@]}" --quiet > /dev/null
      runs+=(data/prior/bags/contain-c*-cmaes-s0
             data/prior/bags_contain_corner/contain-c*-cmaes-s0)
      ;;
    contain_shift)
      $dd dataset generate --out data/prior/bags --tasks contain_shift --goals 16 "${cmaes[@]}" \
        --quiet > /dev/null
      runs+=(data/prior/bags/contain_shift-c*-cmaes-s0)
      ;;
    ramp)
      $dd dataset generate --out data/cmaes_data/bags_ramp --tasks ramp --seeds 16 \
        --first-seed 100 "${cmaes[@]}" --quiet > /dev/null
      runs+=(data/cmaes_data/bags_ramp/ramp-c000-cmaes-s1*)
      ;;
  esac
done
mkdir -p $out
source bench/twice.sh  # twice CMD: a campaign command on two processes
source bench/scene_scoring.sh  # copy_runs, score_prior, score_tasks
if [ ! -f $prior ]; then
  bags=()
  for ((i = 0; i < 1024; i++)); do
    s=${fam}_s0_$(printf %03d $i)
    bags+=("$data/train64/$s-cmaes-s0" "$data/train64_ps/$s-diffusion_ps-s0")
  done
  $dd train prior --bags "${bags[@]}" "${runs[@]}" --init-from $base --seed 1 --steps 2000 \
    --batch 256 --lr 3e-4 --lr-final 3e-5 --ema 0.99 --top-percentile 0.0025 --top-share 0.35 \
    --quiet --out $prior > /dev/null
fi
pairs=(diffusion_ps@16:cmaes@64 diffusion_ps@64:cmaes@256)
# folders of this script's own, named after the prior scored there (a run records its
# prior's path: scene_prior.sh scores the shipped copy of the same file in heldout_<sha256>)
names=(heldout confirm) i=0 sha=$(sha256sum $prior | cut -c1-8)
for draw in 4242:16 5353:32; do
  seed=${draw%:*} k=${draw#*:}
  if [ ! -f "${before[$i]}.json" ]; then  # the round without the members, where not scored
    copy_runs $data/members_round_s${seed}_$was ${held[$i]}/*-cmaes-s0
    score_prior $fam $data/members_round_s${seed}_$was $round "$seed" "$k" "${before[$i]}" \
      "${pairs[@]}"
  fi
  copy_runs $data/members_${tag}_s${seed}_$sha ${held[$i]}/*-cmaes-s0
  score_prior $fam $data/members_${tag}_s${seed}_$sha $prior "$seed" "$k" "$out/${names[$i]}" \
    "${pairs[@]}"
  i=$((i + 1))
done
score_tasks $prior $out/tasks "${tasks[@]}" > /dev/null
# the .txt tables and efficiency.md hold the figures; the JSON and the plot repeat the
# cost-vs-calls study's records beside the ps_scene runs kept in tasks/runs
rm -f $out/tasks/efficiency.json $out/tasks/efficiency.png
.venv/bin/python bench/paired_gaps.py --title 'on the 48 held-out scenes' \
  --pair diffusion_ps@16:cmaes@64 --pair diffusion_ps@64:cmaes@256 \
  --column "the round=${before[0]}.json,${before[1]}.json" \
  --column "with the members' runs=$out/heldout.json,$out/confirm.json" \
  --diff "with - without (paired)=with the members' runs:the round" > $out/heldout48.md
cat $out/heldout48.md >&2
for t in "${tasks[@]}"; do cat $out/tasks/$t.txt >&2; done
echo $prior
