#!/usr/bin/env bash
# Issue 41, item 3, two stages (manual/results.md, "A perception that
# learns"): a CNN trained on the simulator's labels of every frame
# (`train-perception`: anatomies 0..29 train, 30..39 choose the epoch), its
# tokens then fed to the ceiling's head t30 (trained on ground truth) in
# place of the truth, closed loop on held-out anatomies 40..49 (seed 7),
# fresh ones 50..59 (seed 11) and the training anatomies 0..9 (seed 100):
# seeds and anatomies that chose nothing.
#
#   scripts/perception.sh WORK [train-perception flags]   # WORK: ceiling.sh's folder (demos and t30 reused, or made)
set -euo pipefail
work="${1:?usage: scripts/perception.sh WORK [train-perception flags]}"
shift
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh"
# The demonstrations and the ceiling's head, as ceiling.sh makes them (its trials too).
[ -e "$work/t30/policy.toml" ] && grep -q '^finished = true' "$work/t30/policy.toml" || "$root/scripts/ceiling.sh" "$work"
demos="$work/demos" trials="$work/trials"
[ -e "$work/p1/report.md" ] || "$bin" train-perception --data "$demos" --split anatomy --threads 2 --out "$work/p1" "$@"
trial() {
  local out=$1
  shift
  [ -e "$out/trials.csv" ] || "$bin" trial --checkpoint "$work/t30" --perception "$work/p1" --frames-as-recorded --targets all --runs 1 --timeout-s 30 --out "$out" "$@"
}
trial "$trials/p1-heldout" --seed 7 --anatomies 40..49
trial "$trials/p1-fresh" --seed 11 --anatomies 50..59
trial "$trials/p1-seen" --seed 100 --anatomies 0..9
