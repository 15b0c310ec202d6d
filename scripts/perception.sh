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

# One perception (train-perception's extra flags after its name), what it
# sees drawn, and t30's head trained on its cached tokens (4 epochs).
two_stages() {
  local p=$1 head=$2
  shift 2
  [ -e "$work/$p/report.md" ] || "$bin" train-perception --data "$demos" --split anatomy --threads 2 "$@" --out "$work/$p"
  [ -e "$work/$p-seen.png" ] || "$bin" show-perception --data "$demos" --perception "$work/$p" --out "$work/$p-seen.png"
  finished "$work/$head" || "$bin" train --data "$demos" --cache "$cache" --encoder "perception:$work/$p" "${T30_HEAD[@]}" --epochs 4 --patience 4 --out "$work/$head"
}
# A head's trials on held-out anatomies 40..49 (seed 7) and fresh ones 50..59
# (seed 11), with trial's extra flags after its name.
trials_of() {
  local head=$1 out
  shift
  local extra=("$@")
  for run in "heldout --seed 7 --anatomies 40..49" "fresh --seed 11 --anatomies 50..59"; do
    set -- $run
    out="$trials/$head-$1"
    shift
    [ -e "$out/trials.csv" ] || "$bin" trial --checkpoint "$work/$head" --frames-as-recorded --targets all --runs 1 --timeout-s 30 --out "$out" "$@" "${extra[@]}"
  done
}
two_stages p1 s30
trials_of s30
# p3: twelve epochs, the epoch chosen on the features alone (R2 0.84 on 40..49).
two_stages p3 s30p3 --epochs 12 --choose-by features
trials_of s30p3 --threads 2
python3 "$root/scripts/junction-choices.py" "s30=$trials/s30-heldout" "s30p3=$trials/s30p3-heldout"
"$bin" report "$trials/s30p3-heldout" --against "$trials/s30-heldout" --force

# Item 4, data at scale: 70 more training anatomies (100..169, one
# demonstration per target each) beside the 30 of the demonstrations, the
# held-out ones kept by the folder's splits.toml; p100 sees their frames,
# s100 is t30's head (on the 720 demonstrations, as s30p3) on its tokens.
scale="$work/scale"
mkdir -p "$scale"
[ -e "$scale/base" ] || ln -s "$demos" "$scale/base"
printf '# Anatomies 30..39 choose (the epoch), 40..49 test; every other anatomy trains.\n[anatomy]\nval = "30..39"\ntest = "40..49"\n' > "$scale/splits.toml"
[ -e "$scale/.generated" ] || { "$bin" sim generate --episodes 1 --anatomies 100..169 --seed 3 --out "$scale/more" && touch "$scale/.generated"; }
[ -e "$work/p100/report.md" ] || "$bin" train-perception --data "$scale" --split anatomy --threads 2 --epochs 12 --choose-by features --out "$work/p100"
two_stages p100 s100
trials_of s100 --threads 2


# The cross-fitting test: t30's head on p100's tokens of anatomies p100
# never trained on (200..229, two demonstrations per target each), beside
# the held-out ones (links to 30..49 of the demonstrations), so the head
# learns on tokens as noisy as those it meets in a new anatomy.
xfit="$work/xfit"
mkdir -p "$xfit/held"
for f in "$demos"/a00[34]?-*.mcap; do ln -sf "$f" "$xfit/held/"; done
printf '# The head trains on anatomies p100 never saw (200..229); 30..39 choose, 40..49 test.\n[anatomy]\nval = "30..39"\ntest = "40..49"\n' > "$xfit/splits.toml"
[ -e "$xfit/.generated" ] || { "$bin" sim generate --episodes 2 --anatomies 200..229 --seed 4 --out "$xfit/new" && touch "$xfit/.generated"; }
finished "$work/x100" || "$bin" train --data "$xfit" --cache "$cache" --encoder "perception:$work/p100" "${T30_HEAD[@]}" --epochs 4 --patience 4 --out "$work/x100"
trials_of x100 --threads 2
