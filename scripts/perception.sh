#!/usr/bin/env bash
# Issue 41, item 3, two stages (manual/results.md, "A perception that
# learns"): a CNN trained on the simulator's labels of every frame
# (`train-perception`: anatomies 0..29 train, 30..39 choose the epoch), then
# the ceiling's head and schedule trained on its cached tokens
# (`--encoder perception:p1`), closed loop on held-out anatomies 40..49
# (seed 7) and fresh ones 50..59 (seed 11): anatomies and seeds that chose
# nothing.
#
#   scripts/perception.sh WORK   # WORK: ceiling.sh's folder (its demos reused, or made)
#
# On 2 cores: the perception 7 minutes, its cache 7, the head 12 to 20,
# each trial of 90 runs about 10. Then p3 (12 epochs, the epoch chosen on
# the features alone: the probe's mark passed) and s30p3, its head.
set -euo pipefail
work="${1:?usage: scripts/perception.sh WORK}"
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh"
mkdir -p "$work"
demos="$work/demos" cache="$work/cache" trials="$work/trials"
demonstrations "$work"
[ -e "$work/p1/report.md" ] || "$bin" train-perception --data "$demos" --split anatomy --threads 2 --out "$work/p1"
[ -e "$work/p1-seen.png" ] || "$bin" show-perception --data "$demos" --perception "$work/p1" --out "$work/p1-seen.png"
if ! { [ -e "$work/s30/policy.safetensors" ] && grep -q '^finished = true' "$work/s30/policy.toml"; }; then
  "$bin" train --data "$demos" --cache "$cache" --preset demo --encoder "perception:$work/p1" --split anatomy --threads 2 \
    --window-stride 8 --val-stride 24 --epochs 4 --patience 4 --lr 5e-4 --seed 31 \
    --positions --horizon 15 --history-noise 0.5 --goal-query --goal-augment --goal-patches --goal-target \
    --out "$work/s30"
fi
trial() {
  local out=$1
  shift
  [ -e "$out/trials.csv" ] || "$bin" trial --checkpoint "$work/s30" --frames-as-recorded --targets all --runs 1 --timeout-s 30 --out "$out" "$@"
}
trial "$trials/s30-heldout" --seed 7 --anatomies 40..49
trial "$trials/s30-fresh" --seed 11 --anatomies 50..59
python3 "$root/scripts/junction-choices.py" "s30=$trials/s30-heldout"

# p3: twelve epochs, the epoch chosen on the features alone (R2 0.84 on 40..49).
[ -e "$work/p3/report.md" ] || "$bin" train-perception --data "$demos" --split anatomy --threads 2 --epochs 12 --choose-by features --out "$work/p3"
[ -e "$work/p3-seen.png" ] || "$bin" show-perception --data "$demos" --perception "$work/p3" --out "$work/p3-seen.png"
if ! { [ -e "$work/s30p3/policy.safetensors" ] && grep -q '^finished = true' "$work/s30p3/policy.toml"; }; then
  "$bin" train --data "$demos" --cache "$cache" --preset demo --encoder "perception:$work/p3" --split anatomy --threads 2 \
    --window-stride 8 --val-stride 24 --epochs 4 --patience 4 --lr 5e-4 --seed 31 \
    --positions --horizon 15 --history-noise 0.5 --goal-query --goal-augment --goal-patches --goal-target \
    --out "$work/s30p3"
fi
[ -e "$trials/s30p3-heldout/trials.csv" ] || "$bin" trial --checkpoint "$work/s30p3" --frames-as-recorded --targets all --runs 1 --timeout-s 30 --seed 7 --anatomies 40..49 --threads 2 --out "$trials/s30p3-heldout"
"$bin" report "$trials/s30p3-heldout" --against "$trials/s30-heldout" --force
