#!/usr/bin/env bash
# Reproduces release 14's anatomy experiment (manual/training.md, "Anatomies
# it has never seen"; manual/results.md, release 14): demonstrations in 50
# simulated anatomies, the demo policy fine-tuned on 6, 15 and 30 of them,
# closed-loop trials on 10 held-out anatomies, and the curve of held-out
# success against the number of training anatomies.
#
#   scripts/anatomies.sh WORK      # WORK: a folder with about 12 GB free
#
# On 2 cores (AMD EPYC, AVX-512) it takes about three and a half hours:
# generation 8 minutes, the feature cache 12 to 25, the trainings 4, 9 and
# 18, each trial of 90 runs 7 to 12, the goal-patches policy 35, its DAgger
# round 9 and its fine-tune 20 (on an idle machine with release 15's
# vectorised kernel the goal-patches policy takes about 12; the round across
# all 30 anatomies about 75 minutes more, the bifurcation-weighted policy
# and its trials and evaluation 40, the no-states policy and the probes 25). Every step
# skips what is already there, so a stopped run goes on where it was.
set -euo pipefail
work="${1:?usage: scripts/anatomies.sh WORK (a folder for the datasets, caches and checkpoints)}"
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh"
mkdir -p "$work"
demos="$work/demos" cache="$work/cache" trials="$work/trials"

demonstrations "$work"

# Subsets whose anatomy split trains on the first K anatomies: K of them,
# then K/3 validation (30..) and K/3 test (40..) anatomies.
subset() {
  local k=$1 d="$work/k$1" v
  v=$(((k * 5 / 3 - k) / 2))
  mkdir -p "$d"
  for f in "$demos"/P*.mcap; do ln -sf "$f" "$d/"; done
  for a in $(seq 1 $((k - 1))) $(seq 30 $((29 + v))) $(seq 40 $((39 + v))); do
    for f in "$demos"/$(printf 'a%04d' "$a")-*.mcap; do ln -sf "$f" "$d/"; done
  done
}
subset 6
subset 15

# The recipe: the demo fine-tuned, its goal and frame statistics taken
# afresh from the training anatomies (--restat), each window's goal one of
# its own anatomy's demonstrations of the target (--goal-augment).
train() {
  local data=$1 out=$2 epochs=$3
  finished "$out" && return
  "$bin" train --data "$data" --cache "$cache" --preset demo --split anatomy --threads 2 \
    --window-stride 8 --val-stride 24 --epochs "$epochs" --patience "$epochs" --lr 3e-4 --seed 21 \
    --positions --horizon 15 --history-noise 0.5 --goal-query --goal-augment \
    --init "$root/policies/demo" --restat --out "$out"
}
train "$work/k6" "$work/m6" 3
train "$work/k15" "$work/m15" 3
train "$demos" "$work/m30" 3

# Held-out anatomies 40..49 (the anatomy split's test fifth): one run per
# target in each, seed 7.
trial() {
  local ckpt=$1 out=$2
  shift 2
  [ -e "$out/trials.csv" ] && return
  "$bin" trial --checkpoint "$ckpt" --targets all --runs 1 --seed 7 --anatomies 40..49 --timeout-s 30 --out "$out" "$@"
}
trial "$root/policies/demo" "$trials/k1-heldout"
trial "$work/m6" "$trials/k6-heldout"
trial "$work/m15" "$trials/k15-heldout"
trial "$work/m30" "$trials/k30-heldout"
# The same policy on its own training anatomies, and on fresh ones with another seed.
[ -e "$trials/k30-seen/trials.csv" ] || "$bin" trial --checkpoint "$work/m30" --targets all --runs 1 --seed 7 --anatomies 0..9 --timeout-s 30 --out "$trials/k30-seen"
[ -e "$trials/k30-fresh/trials.csv" ] || "$bin" trial --checkpoint "$work/m30" --targets all --runs 1 --seed 11 --anatomies 50..59 --timeout-s 30 --out "$trials/k30-fresh"

# The kinematics-only LSTM baseline on the same data and held-out anatomies.
if [ ! -e "$work/lstm30/policy.safetensors" ]; then
  "$bin" train --data "$demos" --cache "$cache" --model lstm --preset demo --split anatomy --threads 2 \
    --window-stride 8 --val-stride 24 --epochs 3 --patience 3 --lr 3e-4 --seed 21 --out "$work/lstm30"
fi
trial "$work/lstm30" "$trials/lstm-heldout"

"$bin" curve --point 1="$trials/k1-heldout" --point 6="$trials/k6-heldout" --point 15="$trials/k15-heldout" \
  --point 30="$trials/k30-heldout" --seen 30="$trials/k30-seen" --out "$work/anatomies-curve.png"

# Goal patches (training.md, *Goal patches*): m30 again with every frame
# token reading the goal image's token at its patch (about 35 minutes),
# then one DAgger round in training anatomies 0..9 (90 relabelled rollouts,
# the expert taking over 2 s after a wrong branch) and a one-epoch fine-tune.
train_patches() {
  local out=$1 init=$2 epochs=$3 stride=$4 lr=$5 seed=$6
  shift 6
  finished "$out" && return
  "$bin" train --data "$demos" --cache "$cache" --preset demo --split anatomy --threads 2 \
    --window-stride "$stride" --val-stride 24 --epochs "$epochs" --patience "$epochs" --lr "$lr" --seed "$seed" \
    --positions --horizon 15 --history-noise 0.5 --goal-query --goal-augment --goal-patches \
    --init "$init" "$@" --out "$out"
}
train_patches "$work/m30p" "$root/policies/demo" 3 8 3e-4 21 --restat
trial "$work/m30p" "$trials/k30p-heldout"
if [ ! -e "$demos/rollouts-p1/.done" ]; then
  "$bin" trial --checkpoint "$work/m30p" --targets all --runs 1 --seed 100 --anatomies 0..9 --timeout-s 30 \
    --takeover-after 2 --relabel "$demos/rollouts-p1" --out "$trials/p1-relabel"
  touch "$demos/rollouts-p1/.done"
fi
train_patches "$work/m30p-d1" "$work/m30p" 1 12 2e-4 23
trial "$work/m30p-d1" "$trials/k30p-d1-heldout"

# One DAgger round across all 30 training anatomies (results.md, release 14,
# "A DAgger round across all 30 anatomies"): m30p's rollouts in two
# processes side by side (one core each), into a dataset of the 720
# demonstrations and those rollouts alone; the fine-tune (r1), the same with
# the goal named by its target (r1s: --goal-target, one epoch); the held-out
# trials of each in two halves, and r1s on its training anatomies. About 75
# minutes.
r1data="$work/r1data"
mkdir -p "$r1data"
for f in "$demos"/*.mcap; do ln -sf "$f" "$r1data/"; done
if [ ! -e "$r1data/.rolled-out" ]; then
  "$bin" trial --checkpoint "$work/m30p" --targets all --runs 1 --seed 200 --anatomies 0..14 --timeout-s 30 \
    --takeover-after 2 --relabel "$r1data/ro-r1-a" --out "$trials/r1-relabel-a" &
  "$bin" trial --checkpoint "$work/m30p" --targets all --runs 1 --seed 201 --anatomies 15..29 --timeout-s 30 \
    --takeover-after 2 --translation-gain 1.25 --relabel "$r1data/ro-r1-b" --out "$trials/r1-relabel-b" &
  wait
  touch "$r1data/.rolled-out"
fi
round() {
  local out=$1 epochs=$2
  shift 2
  finished "$out" && return
  "$bin" train --data "$r1data" --cache "$cache" --preset demo --split anatomy --threads 2 \
    --window-stride 12 --val-stride 24 --epochs "$epochs" --patience 2 --lr 2e-4 --seed 200 \
    --positions --horizon 15 --history-noise 0.5 --goal-query --goal-augment --goal-patches \
    --takeover-weight 4 --takeover-lead 2 --init "$work/m30p" "$@" --out "$out"
}
halves() {
  local ckpt=$1 out=$2 seed=$3 a=$4 b=$5
  [ -e "$out-b/trials.csv" ] && return
  "$bin" trial --checkpoint "$ckpt" --targets all --runs 1 --seed "$seed" --anatomies "$a" --timeout-s 30 --out "$out-a" &
  "$bin" trial --checkpoint "$ckpt" --targets all --runs 1 --seed "$seed" --anatomies "$b" --timeout-s 30 --out "$out-b" &
  wait
}
round "$work/r1" 2
round "$work/r1s" 1 --goal-target
halves "$work/r1" "$trials/r1-heldout" 7 40..44 45..49
halves "$work/r1s" "$trials/r1s-heldout" 7 40..44 45..49
halves "$work/r1s" "$trials/r1s-seen" 100 0..4 5..9
python3 "$root/scripts/junction-choices.py" "m30p-rollouts=$trials/r1-relabel-a,$trials/r1-relabel-b" \
  "r1=$trials/r1-heldout-a,$trials/r1-heldout-b" "r1s=$trials/r1s-heldout-a,$trials/r1s-heldout-b" "r1s-seen=$trials/r1s-seen-a,$trials/r1s-seen-b"

# Bifurcation weighting (results.md, release 14, "Bifurcation weighting"):
# m30p's recipe with the windows before each bifurcation of the route
# weighed 4 (about 14 minutes), its trials held out and on training
# anatomies, where its runs leave the way, and the knob where the goal
# decides (eval's last table; 9 minutes with --free-running).
train_patches "$work/m30pb" "$root/policies/demo" 3 8 3e-4 21 --restat --bifurcation-weight 4
halves "$work/m30pb" "$trials/m30pb-heldout" 7 40..44 45..49
halves "$work/m30pb" "$trials/m30pb-seen" 100 0..4 5..9
python3 "$root/scripts/junction-choices.py" "m30pb=$trials/m30pb-heldout-a,$trials/m30pb-heldout-b" \
  "m30pb-seen=$trials/m30pb-seen-a,$trials/m30pb-seen-b"
[ -e "$work/eval-m30pb/table.csv" ] || "$bin" eval --checkpoint "$work/m30pb" --data "$demos" --cache "$cache" \
  --split anatomy --stride 8 --ablations --free-running --out "$work/eval-m30pb"

# Without its history, and what the frames show of the way ahead
# (results.md, release 14, the same subsection): the recipe from scratch
# with no states (10 minutes); every route's bifurcations (junctions.csv);
# a probe of the distance to the next one, from both synthetic encoders'
# tokens on one demonstration per target (a frame every 60 ticks: the
# paper preset's cache 6 minutes) and from the demo encoder's on all 720.
if [ ! -e "$work/ns/policy.safetensors" ]; then
  "$bin" train --data "$demos" --cache "$cache" --preset demo --split anatomy --threads 2 \
    --window-stride 8 --val-stride 24 --epochs 5 --patience 5 --lr 5e-4 --seed 31 \
    --horizon 15 --goal-query --goal-augment --goal-patches --goal-target --variant no-states --out "$work/ns"
fi
[ -e "$work/eval-ns/table.csv" ] || "$bin" eval --checkpoint "$work/ns" --data "$demos" --cache "$cache" \
  --split anatomy --stride 8 --ablations --out "$work/eval-ns"
"$bin" sim anatomies --from 0 --count 50 --out "$work/junctions" > /dev/null
sub="$work/probe-subset"
mkdir -p "$sub"
for f in "$demos"/P?-ep000.mcap "$demos"/a00[0-2]?-P?-ep000.mcap "$demos"/a004?-P?-ep000.mcap; do ln -sf "$f" "$sub/"; done
for preset in demo paper; do
  c=$("$bin" cache --data "$sub" --cache "$work/probe-cache" --preset "$preset" --frame-step 60 --threads 2 | tail -1)
  "$root/.venv/bin/python" "$root/scripts/token-probe.py" "$c" "$work/junctions/junctions.csv"
done
for c in "$cache"/*-720; do "$root/.venv/bin/python" "$root/scripts/token-probe.py" "$c" "$work/junctions/junctions.csv"; done
