#!/usr/bin/env bash
# Reproduces release 15's paper-preset policy on a CPU (manual/training.md,
# "The paper preset on a CPU"; manual/results.md, release 15): DINO-CVA with
# the synthetic ViT-S/14 at 224 and the paper's head, a 50-frame window at
# 2.5 fps (every 12th frame: 20 s) and a 30-tick chunk, trained on 135
# demonstrations in the default anatomy, one DAgger round, and its trials in
# lockstep and in real time.
#
#   scripts/paper.sh WORK      # WORK: a folder with about 3 GB free
#
# On 2 cores (AMD EPYC, AVX2 and FMA, no AVX-512) it takes about 80 minutes:
# generation 20 s, the feature cache 10 minutes (5,477 frames), the first
# training 17, the rollouts 8, their frames 6, the fine-tune about 25, each
# trial of 27 runs 5 in lockstep and 14 in real time. Every step skips what
# is already there, so a stopped run goes on where it was.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:?usage: scripts/paper.sh WORK (a folder for the dataset, its cache and the checkpoints)}"
export VIRTUAL_ENV="$root/.venv" PATH="$root/.venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
bin="${CATHNAV:-$root/target/release/cathnav}"
[ -x "$bin" ] || { echo "paper.sh: $bin is not built: run 'make console' (or set CATHNAV)" >&2; exit 1; }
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
# after the tip enters a wrong branch; then fine-tune on everything.
[ -e .ro1 ] || { "$bin" trial --checkpoint p3 --targets all --runs 4 --seed 100 --timeout-s 30 --threads 2 \
  --relabel demos/ro1 --takeover-after 2 --out t-ro1; touch .ro1; }
[ -e p4/policy.toml ] || "$bin" train --data demos --cache cache "${recipe[@]}" --init p3 \
  --takeover-weight 4 --takeover-lead 2 --bifurcation-weight 4 --epochs 3 --patience 3 --lr 2e-4 --seed 2 --out p4

# Trials: chosen on seed 7, reported on seeds that played no part.
for s in 7 201 202 203; do
  [ -e "t-p4-s$s/trials.csv" ] || "$bin" trial --checkpoint p4 --targets all --runs 3 --seed "$s" --timeout-s 30 --threads 2 --out "t-p4-s$s"
done
[ -e t-p4-rt/trials.csv ] || "$bin" trial --checkpoint p4 --targets all --runs 3 --seed 204 --timeout-s 30 --mode realtime --threads 1 --out t-p4-rt
