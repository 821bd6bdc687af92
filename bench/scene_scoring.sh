# Sourced by the scene-prior bench scripts (after bench/twice.sh): how a scene prior is scored.
# Every function runs campaigns through `twice` and writes records; all are resumable (a
# campaign skips complete bags, a copy skips runs already there).
#
#   copy_runs DST BAG...
#       copy each BAG folder into DST unless DST holds it already (`cp -rn` exits 1 on a
#       skipped file with some coreutils, which would stop a resumed script under set -e); a
#       copy goes to a temporary name first, so a killed copy is made again
#   score_prior FAMILY EVAL PRIOR SEED N RECORD PAIR...
#       PRIOR's diffusion_ps to 64 calls on the N scenes of FAMILY drawn with SEED, in EVAL
#       (a folder that holds the CMA-ES runs of those scenes: copy_runs), paired by scene with
#       bench/paired_bags.py (PAIR: A@N:B@M) into RECORD.json and RECORD.md
#   score_tasks PRIOR OUT TASK...
#       PRIOR's diffusion_ps (label ps_scene) on the cost-vs-calls study's goals of each TASK,
#       beside that study's task-prior (diffusion_ps) and CMA-ES records, paired by goal
#       against the task prior and against CMA-ES at 4x the calls (16 and 64) into
#       OUT/TASK.txt; ps_scene records of another prior than PRIOR are scored again; the
#       copies are removed on the way out, an error included
: "${dd:=.venv/bin/diffdesign}"

copy_runs() {
  local dst=$1 b
  shift
  mkdir -p "$dst"
  for b in "$@"; do
    if [ ! -e "$dst/${b##*/}" ]; then
      rm -rf "$dst/.${b##*/}.copy"
      cp -r "$b" "$dst/.${b##*/}.copy"
      mv "$dst/.${b##*/}.copy" "$dst/${b##*/}"
    fi
  done
}

score_prior() {
  local family=$1 eval=$2 prior=$3 seed=$4 n=$5 record=$6 p pairs=()
  shift 6
  for p in "$@"; do pairs+=(--pair "$p"); done
  twice $dd dataset generate --family "$family" --out "$eval" --scenes "$n" --seed "$seed" \
    --methods diffusion_ps --budget 64 --options "{\"diffusion_ps\": {\"weights\": \"$prior\"}}" \
    --quiet
  .venv/bin/python bench/paired_bags.py "$eval" "$record.json" "${pairs[@]}" > "$record.md"
}

_score_copies=()  # score_tasks' copies of study records, removed on exit if it fails

score_tasks() {
  local prior=$1 out=$2 task c f sha
  shift 2
  sha=$(sha256sum "$prior" | cut -c1-8)
  mkdir -p "$out/runs"
  trap 'rm -f "${_score_copies[@]}"' EXIT
  for task in "$@"; do  # the study's records as they are now (a task prior shipped since counts)
    for f in docs/figures/cost_vs_calls/runs/"$task"-{diffusion_ps,cmaes}-c0*.json; do
      cp "$f" "$out/runs/"
      _score_copies+=("$out/runs/${f##*/}")
    done
  done
  for f in "$out"/runs/*-ps_scene-*.json; do
    if [ -f "$f" ] && ! grep -q "sha256:$sha" "$f"; then rm "$f"; fi
  done
  local o="{\"ps_scene\": {\"weights\": \"$prior\"}}"
  $dd study cost-vs-calls --out "$out" --variants "$@" --quiet --methods ps_scene=diffusion_ps \
    --options "$o" > /dev/null
  $dd study cost-vs-calls --out "$out" --variants "$@" --report --quiet \
    --methods diffusion_ps ps_scene=diffusion_ps cmaes --options "$o" > /dev/null
  for task in "$@"; do
    {
      .venv/bin/python bench/paired_runs.py "$out" --variant "$task" ps_scene:diffusion_ps
      for c in 16 64; do
        .venv/bin/python bench/paired_runs.py "$out" --variant "$task" ps_scene:cmaes \
          --calls $c --baseline-calls $((4 * c)) | grep '^ps_scene - cmaes, best'
      done
    } | tee "$out/$task.txt"
  done
  rm -f "${_score_copies[@]}"
  _score_copies=()
  trap - EXIT
}
