#!/usr/bin/env bash
# Reproduces release 15's paper-preset policy on a CPU (manual/training.md,
# "The paper preset on a CPU"; manual/results.md, release 15): DINO-CVA with
# the synthetic ViT-S/14 at 224 and the paper's head, a 50-frame window at
# 2.5 fps (every 12th frame: 20 s) and a 30-tick chunk, trained on 135
# demonstrations in the default anatomy, five DAgger rounds (p9, after the
# fourth, was policies/paper; scripts/paper-round6.sh goes on from it to
# today's), and the trials in lockstep and in real time.
#
#   scripts/paper.sh WORK      # WORK: a folder with about 15 GB free (each round leaves its own cache)
#
# On 2 cores (AMD EPYC, AVX2 and FMA, no AVX-512) it takes about 4 hours:
# generation 20 s, the feature cache 10 minutes (5,477 frames), p3 17, each
# round's rollouts 7 and their frames 3 to 5.5, p6 19, p7 about 15, p8 to
# p10 17 to 21 each, each trial of 9 runs 1.5 (30 s timeout) to 4 (60 s) in
# lockstep and 4.5 to 9 in real time. Every step skips what
# is already there, so a stopped run goes on where it was.
set -euo pipefail
work="${1:?usage: scripts/paper.sh WORK (a folder for the dataset, its cache and the checkpoints)}"
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh"
mkdir -p "$work"
cd "$work"

# 15 demonstrations per target (episode split: 9 train, 3 validate, 3 test).
[ -e .generated ] || { "$bin" sim generate --episodes 15 --targets all --seed 31 --out demos; touch .generated; }
# Every 12th frame (and each episode's last) through the paper's encoder.
"$bin" cache --data demos --cache cache --preset paper --frame-step 12 --threads 2

recipe=(--preset paper --split episode --threads 2 --horizon 30 --positions --goal-query
        --history-noise 0.5 --window-stride 12 --val-stride 24)
[ -e p3/policy.toml ] || "$bin" train --data demos --cache cache "${recipe[@]}" --window-fps 2.5 \
  --epochs 5 --patience 3 --lr 3e-4 --seed 1 --out p3

# DAgger: p3 drives, the scripted expert labels every tick and takes over 2 s
# after the tip enters a wrong branch. p3 (lr 3e-4) stays at the mean; its
# rollouts still show the way back, and p6 trains on them and the
# demonstrations at the paper's lr 9e-5.
[ -e .ro1 ] || { "$bin" trial --checkpoint p3 --targets all --runs 4 --seed 100 --timeout-s 30 --threads 2 \
  --relabel demos/ro1 --takeover-after 2 --out t-ro1; touch .ro1; }
[ -e p6/policy.toml ] || "$bin" train --data demos --cache cache "${recipe[@]}" --window-fps 2.5 \
  --takeover-weight 4 --takeover-lead 2 --epochs 4 --patience 4 --lr 9e-5 --seed 1 --out p6
# A round of p6's own rollouts, then a fine-tune on everything.
[ -e .ro2 ] || { "$bin" trial --checkpoint p6 --targets all --runs 4 --seed 110 --timeout-s 30 --threads 2 \
  --relabel demos/ro2 --takeover-after 2 --out t-ro2; touch .ro2; }
[ -e p7/policy.toml ] || "$bin" train --data demos --cache cache "${recipe[@]}" --init p6 \
  --takeover-weight 4 --takeover-lead 2 --epochs 2 --patience 3 --lr 9e-5 --seed 2 --out p7

# Three more rounds, each of the last policy's own rollouts: 18 as it drives and
# 18 with its translation a quarter faster (more wrong branches to learn the
# way back from), then a 2-epoch fine-tune on everything. Round k uses seeds
# 100+10k and 101+10k and writes p(k+5): p8, p9, p10.
last=p7
for k in 3 4 5; do
  next="p$((k + 5))"; s=$((100 + 10 * k))
  [ -e ".ro$k" ] || {
    "$bin" trial --checkpoint "$last" --targets all --runs 2 --seed "$s" --timeout-s 30 --threads 2 \
      --relabel "demos/ro$k" --takeover-after 2 --out "t-ro${k}a"
    "$bin" trial --checkpoint "$last" --targets all --runs 2 --seed "$((s + 1))" --timeout-s 30 --threads 2 \
      --relabel "demos/ro${k}g" --takeover-after 2 --translation-gain 1.25 --out "t-ro${k}b"
    touch ".ro$k"; }
  "$bin" cache --data demos --cache cache --preset paper --frame-step 12 --threads 2
  [ -e "$next/policy.toml" ] || "$bin" train --data demos --cache cache "${recipe[@]}" --init "$last" \
    --takeover-weight 4 --takeover-lead 2 --epochs 2 --patience 3 --lr 9e-5 --seed "$k" --out "$next"
  last="$next"
done

# Trials: chosen on seed 7, reported on seeds that played no part. p6 and p7
# first ran with `--timeout-s 30`; from p7 on, also with the simulator's 60 s
# (the `d` folders), as the demo's figures were.
trial() {  # trial OUT ARGS...: a trial into OUT, unless OUT already holds one
  local out="$1"; shift
  [ -e "$out/trials.csv" ] || "$bin" trial --targets all "$@" --out "$out"
}
for c in p6 p7; do trial "t-$c-s7" --checkpoint "$c" --runs 1 --seed 7 --timeout-s 30 --threads 2; done
for c in p7 p8 p9 p10; do trial "t-$c-s7d" --checkpoint "$c" --runs 1 --seed 7 --threads 2; done
[ -e s89/policy.toml ] || "$bin" average-policy --checkpoint p8 p9 --out s89
trial t-s89-s7d --checkpoint s89 --runs 1 --seed 7 --threads 2
# p9 (then policies/paper), chosen on seed 7, on fresh seeds: lockstep, and real
# time on one thread beside the simulator.
trial t-p9-s201d --checkpoint p9 --runs 3 --seed 201 --threads 2
trial t-p9-rtd --checkpoint p9 --runs 1 --seed 204 --mode realtime --threads 1
trial t-p7-s201 --checkpoint p7 --runs 3 --seed 201 --timeout-s 30 --threads 2
trial t-p7-rt --checkpoint p7 --runs 1 --seed 204 --timeout-s 30 --mode realtime --threads 1
