#!/usr/bin/env bash
# Reproduce the shipped learned simulator (diffdesign_ros/learned/weights/gns_default.pt): the
# ground-truth training and validation data, then the eleven training legs that made the file,
# each the recorded command (docs/learned.md says what each leg adds and why).
#
# How long: about 8-9 hours of one CPU core on the project's 2-core machine (train gns runs on
# 1 thread), plus about 8 minutes of data. Recorded legs: 1: 46 min, 2: 85 min, 3: none (0 steps),
# 4: 66 min for 22,971 steps (10,000 here), 5: 42 min for 6,422 steps (6,000 here), 7: 55 min,
# 8: 53 min, 9: none, 10: 53 min, 11: 60 min; leg 6's time was not recorded.
#
# Exactness: training is deterministic under its seed on one thread. Legs 4 and 5 were recorded
# with --minutes 66 / --minutes 40 and selected their states at steps 10,000 / 6,000 by
# validation; --stop-at writes exactly those states (leg 5 replayed bit-equal from leg 4's file;
# leg 4 not replayed). Leg 1 was recorded as `--steps 80000 --minutes 55` (stopped at 45.8 min)
# and `--resume --minutes 0.02`, 52,531 steps in all; --stop-at 52531 trains the same number of
# steps on the same schedule, but a resume reseeds the batch generator, so leg 1 (and with it
# every later leg) is not expected to be bit-equal to the shipped file. Every leg writes under
# out/ (the recorded legs 1 and 11 wrote the shipped path); the last is copied there.
#
# Rerun after a kill: legs whose weights file exists are skipped; delete the run folder
# (--run-dir) of the leg that was killed first (an --init-from leg refuses an existing one).
#
# Usage: bash bench/reproduce_gns.sh   (needs `make setup`; writes out/ and the shipped file)
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
shipped=diffdesign_ros/learned/weights/gns_default.pt
grid=(--grid-res 32 --grid-layers 4 --grid-channels 16 --density-limit 20)
val=(--val-dir out/gns_val --val-designs 24 --val-metric spearman)
leg() {  # output-weights-file train-gns-arguments...
  local out=$1; shift
  if [ -f "$out" ]; then echo "skip: $out exists"; return; fi
  $dd train gns "$@" --weights "$out"
}

# Data: 96 random + 24 structured training designs and 64 held-out designs per task (1104
# rollouts, out/gns_data); validation designs of another seed (never the evaluation ones).
[ -d out/gns_data ] || $dd data gns
[ -d out/gns_val ] || $dd data gns --seed 99 --n-random 0 --n-structured 0 --n-heldout 24 \
  --out out/gns_val

# Leg 1: the one-step loss, 52,531 steps (run folder out/gns_train).
leg out/gns_leg1.pt --steps 80000 --stop-at 52531
# Leg 2: resumed to 80,000 steps, a fifth of them through 6-step learned rollouts, with a weight
# average; validation picked the last trained state.
leg out/gns_leg2.pt --resume --steps 80000 --rollout-loss 0.2 --rollout-steps 6 \
  --weight-ema 0.9995 --val-dir out/gns_val --val-every 5000 --val-metric spearman \
  --val-designs 24
# Leg 3: no steps; the same state with the fluid density bound switched on.
leg out/gns_leg3.pt --resume --steps 80000 --rollout-loss 0.2 --rollout-steps 6 \
  --density-limit 20
# Leg 4: the coarse-grid branch, starting as the identity, fine-tuned with the whole model.
leg out/gns_leg4.pt --init-from out/gns_leg3.pt --run-dir out/gns_train_grid "${grid[@]}" \
  --lr 2e-4 --lr-final 2e-5 --rollout-loss 0.25 --rollout-steps 10 "${val[@]}" \
  --val-every 10000 --steps 30000 --stop-at 10000
# Leg 5: through the impact on the tool (15-step rollouts starting no later than frame 30).
leg out/gns_leg5.pt --init-from out/gns_leg4.pt --run-dir out/gns_train_impact "${grid[@]}" \
  --lr 1e-4 --lr-final 1e-5 --rollout-loss 0.3 --rollout-steps 15 --rollout-start-max 30 \
  "${val[@]}" --val-every 6000 --steps 12000 --stop-at 6000
# Leg 6: 25-step rollouts starting anywhere, most of them in the slow flow after the impact.
leg out/gns_leg6.pt --init-from out/gns_leg5.pt --run-dir out/gns_train_long "${grid[@]}" \
  --lr 1e-4 --lr-final 1e-5 --rollout-loss 0.3 --rollout-steps 25 "${val[@]}" \
  --val-every 2000 --steps 8000 --stop-at 4000
# Leg 7: twice the share of rollout steps (60 %).
leg out/gns_leg7.pt --init-from out/gns_leg6.pt --run-dir out/gns_train_more "${grid[@]}" \
  --lr 1e-4 --lr-final 1e-5 --rollout-loss 0.6 --rollout-steps 25 "${val[@]}" \
  --val-every 1000 --steps 6000 --stop-at 3000
# Leg 8: leg 7 resumed to the end of its schedule; validation never beat leg 7's state, so this
# file is leg 7's state.
leg out/gns_leg8.pt --resume --run-dir out/gns_train_more "${grid[@]}" \
  --lr 1e-4 --lr-final 1e-5 --rollout-loss 0.6 --rollout-steps 25 "${val[@]}" \
  --val-every 1000 --steps 6000 --stop-at 6000
# Leg 9: no steps, no validation: writes leg 8's last state.
leg out/gns_leg9.pt --resume --run-dir out/gns_train_more "${grid[@]}" \
  --lr 1e-4 --lr-final 1e-5 --rollout-loss 0.6 --rollout-steps 25 --steps 6000
# Leg 10: 3,000 more steps at half the learning rate; validation picked the last state.
leg out/gns_leg10.pt --init-from out/gns_leg9.pt --run-dir out/gns_train_on "${grid[@]}" \
  --lr 5e-5 --lr-final 5e-6 --rollout-loss 0.6 --rollout-steps 25 "${val[@]}" \
  --val-every 1000 --steps 3000
# Leg 11: a second grid pass (starting as the identity), 3,000 steps: the shipped file.
leg out/gns_leg11.pt --init-from out/gns_leg10.pt --run-dir out/gns_train_passes "${grid[@]}" \
  --grid-passes 2 --lr 1e-4 --lr-final 1e-5 --rollout-loss 0.6 --rollout-steps 25 \
  "${val[@]}" --val-every 1000 --steps 3000

cp out/gns_leg11.pt "$shipped"
sha256sum "$shipped"   # the committed file: f70f3a929c4b3a6e...
$dd eval gns --n 64 --floor-eps 0 --json > out/gns_eval.json  # the figures of BENCHMARKS.md
