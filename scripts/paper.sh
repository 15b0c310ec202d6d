#!/usr/bin/env bash
# Reproduces release 15's paper-preset policy on a CPU (manual/training.md,
# "The paper preset on a CPU"; manual/results.md, release 15): DINO-CVA with
# the synthetic ViT-S/14 at 224 and the paper's head, a 50-frame window at
# 2.5 fps (every 12th frame: 20 s) and a 30-tick chunk, trained on 135
# demonstrations in the default anatomy, two DAgger rounds, and the trials in
# lockstep and in real time.
#
#   scripts/paper.sh WORK      # WORK: a folder with about 3 GB free
#
# On 2 cores (AMD EPYC, AVX2 and FMA, no AVX-512) it takes about 100 minutes:
# generation 20 s, the feature cache 10 minutes (5,477 frames), p3 17, each
# round's rollouts 7 and their frames 3, p6 19, p7 about 15, each trial of 9
# runs 1.5 in lockstep and 4.5 in real time. Every step skips what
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

# Trials: chosen on seed 7, reported on seeds that played no part.
for c in p6 p7; do
  [ -e "t-$c-s7/trials.csv" ] || "$bin" trial --checkpoint "$c" --targets all --runs 1 --seed 7 --timeout-s 30 --threads 2 --out "t-$c-s7"
done
for s in 201 202 203; do
  [ -e "t-p7-s$s/trials.csv" ] || "$bin" trial --checkpoint p7 --targets all --runs 1 --seed "$s" --timeout-s 30 --threads 2 --out "t-p7-s$s"
done
[ -e t-p7-rt/trials.csv ] || "$bin" trial --checkpoint p7 --targets all --runs 1 --seed 204 --timeout-s 30 --mode realtime --threads 1 --out t-p7-rt
