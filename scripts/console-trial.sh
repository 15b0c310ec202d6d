#!/usr/bin/env bash
# A supervised trial walked in the console as a hands-off operator would
# (manual/trials.md): the console in tmux on the simulated rig, `e` `y` at
# each attempt's engage, `-` where an attempt ends without its goal (the
# time limit, a hand-back), nothing else; then `cathnav report`.
#
#   scripts/console-trial.sh TRIAL_DIR [console flags...]   # TRIAL_DIR holds plan.toml
#
# Real time: an attempt takes its own length (the demo: 10 to 30 s).
set -uo pipefail
dir="${1:?usage: scripts/console-trial.sh TRIAL_DIR [console flags...]}"
shift
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh" || exit 1
# No `set -e` in a polling loop: one failed look at the screen must not end
# the script (its exit kills the tmux server, and the console with it).
sock="cathnav-trial-$$"
t() { tmux -L "$sock" "$@"; }
cfg="$(mktemp -d)"
printf '[devices]\npad = "none"\n' > "$cfg/config.toml"
t new-session -d -s trial -x 160 -y 48 "env -u LD_LIBRARY_PATH XDG_DATA_HOME=$cfg $bin console --config $cfg/config.toml --trial $dir $*; sleep 1"
trap 't kill-server 2>/dev/null || true; rm -rf "$cfg"' EXIT
# (sed, not head: a reader that stops early would end capture-pane with SIGPIPE, and pipefail the script.)
banner() { t capture-pane -p -t trial | sed -n 1p; }
screen() { t capture-pane -p -t trial; }
last="" since=0
while t has-session -t trial 2>/dev/null; do
  b="$(banner)"
  if [[ "$b" == *"TRIAL done"* ]]; then
    sleep 1
    t send-keys -t trial q
    # The console closes what it holds and ends; the pane then ends too.
    for _ in $(seq 100); do t has-session -t trial 2>/dev/null || break; sleep 0.1; done
    break
  fi
  # One action per attempt state: engage once when it waits, mark once when it ended.
  key="$(grep -o 'TRIAL [0-9]*/[0-9]*: P[0-9] #[0-9]* [a-z]*' <<<"$b" || true)"
  # (An engage that gave up leaves the attempt waiting: asked again after 30 s.)
  if [[ "$b" == *"waiting for the engage"* && ( "$key" != "$last" || $((SECONDS - since)) -gt 30 ) && "$b" != *ENGAGING* ]]; then
    if screen | grep -c "idle in manual\|window" >/dev/null; then
      t send-keys -t trial e; sleep 0.3; t send-keys -t trial y
      last="$key" since=$SECONDS
    fi
  elif [[ "$b" == *"ended:"* && "$key" != "$last" ]]; then
    t send-keys -t trial -- -
    last="$key"
  elif [[ "$b" == *"MANUAL"* && "$b" == *" running "* ]]; then
    # Handed back before the goal (a fault): the attempt is over for a hands-off operator.
    sleep 1
    if [[ "$(banner)" == *"MANUAL"*" running "* ]]; then t send-keys -t trial -- -; fi
  fi
  sleep 0.3
done
"$bin" report "$dir" --force
