#!/usr/bin/env bash
# The ceiling of issue 41 (manual/results.md, "The ceiling"): the same head
# as m30p, reading the simulator's ground truth of each frame in place of an
# encoder's tokens (`--encoder truth`), trained on the same 720
# demonstrations (anatomies 0..29; validation 30..39) and run closed loop on
# the same held-out anatomies 40..49 (seed 7), the training anatomies 0..9
# (seed 100) and fresh ones 50..59 (seed 11). What it reaches is what
# perfect perception buys this head; what it misses is control's.
#
#   scripts/ceiling.sh WORK     # WORK: anatomies.sh's folder (its demos are reused, or made)
#
# On 2 cores: generation 8 minutes (skipped if anatomies.sh made them), the
# ground-truth cache about a minute (no frame is decoded), the training
# about 20, each trial of 90 runs 2 to 5.
set -euo pipefail
work="${1:?usage: scripts/ceiling.sh WORK (the folder of anatomies.sh, or a new one)}"
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh"
mkdir -p "$work"
demos="$work/demos" cache="$work/cache" trials="$work/trials"

demonstrations "$work"

# m30p's head and inputs, from scratch (the demo's statistics are an
# encoder's tokens'), with the no-states policy's from-scratch schedule.
finished "$work/t30" || "$bin" train --data "$demos" --cache "$cache" --encoder truth "${T30_HEAD[@]}" --epochs 5 --patience 5 --out "$work/t30"

trial() {
  local out=$1
  shift
  [ -e "$out/trials.csv" ] || "$bin" trial --checkpoint "$work/t30" --targets all --runs 1 --timeout-s 30 --out "$out" "$@"
}
trial "$trials/t30-heldout" --seed 7 --anatomies 40..49
trial "$trials/t30-seen" --seed 100 --anatomies 0..9
trial "$trials/t30-fresh" --seed 11 --anatomies 50..59
python3 "$root/scripts/junction-choices.py" "t30=$trials/t30-heldout"
