# Sourced by bench scripts: `twice CMD...` runs a campaign command on two processes. The
# second starts 5 s after the first and finds the runs the first holds busy, so the two split
# the campaign's folder. Either one's error is twice's (set -e stops the calling script), and
# the other process is waited for first, never left running.
twice() {
  "$@" > /dev/null &
  local first=$! rc=0 rc_first=0
  sleep 5
  "$@" > /dev/null || rc=$?
  wait "$first" || rc_first=$?
  return $((rc ? rc : rc_first))
}
