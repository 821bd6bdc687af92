# Sourced by bench scripts: `twice CMD...` runs a campaign command on two processes. The
# second starts 5 s after the first and finds the runs the first holds busy, so the two split
# the campaign's folder; the first one's error stops the calling script too (set -e).
twice() {
  "$@" > /dev/null &
  local first=$!
  sleep 5
  "$@" > /dev/null
  wait "$first"
}
