#!/usr/bin/env bash
# Cold start on two scenes outside the chain16 family (docs/figures/bootstrap/):
# config/example_scene.yaml (a 12-segment tool) and bench/scenes/three_walls.yaml (three
# walls, a shifted tool). For each: `diffdesign bootstrap --up` (8 CMA-ES goals of 256 calls
# over the node graph, a prior trained on their bags, 4000 steps, written to prior_dir), then
# on held-out run seeds 100-103 (bootstrap used 0-7) CMA-ES to 1000 calls and the bootstrapped
# prior's diffusion_ps to 64, paired by seed (bench/paired_bags.py). Resumable: a scene whose
# bootstrap record exists is not bootstrapped again; campaigns skip complete bags.
#
# Usage: bash bench/bootstrap_scenes.sh
set -euo pipefail
cd "$(dirname "$0")/.."
dd=.venv/bin/diffdesign
data=data/bootstrap
out=docs/figures/bootstrap
cmaes='{"cmaes": {"population": 16, "sigma0": 0.3}}'
mkdir -p "$out" "$data"
for f in config/example_scene.yaml bench/scenes/three_walls.yaml; do
  name=$(basename "$f" .yaml)
  rec=$out/$name.json
  if [ ! -f "$rec" ]; then
    $dd bootstrap --up --task-file "$f" --runs 8 --budget 256 --prior-dir $data/priors \
      --log-dir $data/logs --json --quiet > $rec.tmp
    tail -n 1 $rec.tmp > $rec && rm $rec.tmp
  fi
  weights=$(.venv/bin/python -c "import json,sys; print(json.load(open(sys.argv[1]))['weights'])" $rec)
  $dd dataset generate --out $data/eval --task-file "$f" --seeds 4 --first-seed 100 \
    --methods cmaes --budget 1000 --options "$cmaes" --quiet
  $dd dataset generate --out $data/eval --task-file "$f" --seeds 4 --first-seed 100 \
    --methods diffusion_ps --budget 64 --options "{\"diffusion_ps\": {\"weights\": \"$weights\"}}" \
    --quiet
done
.venv/bin/python bench/paired_bags.py $data/eval $out/heldout.json \
  --pair diffusion_ps@64:cmaes@1000 --pair diffusion_ps@64:cmaes@256 \
  --pair diffusion_ps@64:cmaes@64 | tee $out/heldout.md
