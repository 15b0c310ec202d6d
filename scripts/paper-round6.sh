#!/usr/bin/env bash
# Reproduces release 15's last paper-preset policies (manual/results.md,
# release 15, "A sixth round" and "Depth waves and the target's name"):
# from p9 (policies/paper before them, taken from the git history), the
# 135 demonstrations, 54 rollouts of p9 weighted to the targets it misses,
# then two fine-tunes that add to the head what it lacked:
#   q14: --depth-waves 8 (the depth as Fourier features), --new-lr 2e-3
#   q15: q14 and --goal-target (the goal names its target), --new-lr 4e-4
# (q15 is policies/paper), and the trials that chose and report them.
#
#   scripts/paper-round6.sh WORK    # WORK: a folder with about 3 GB free
#
# On 2 cores (AMD EPYC, AVX-512) it takes about 2 hours 20 minutes: the
# demonstrations 30 s, the rollouts 16 minutes, the feature cache 22
# (8,998 frames), each fine-tune 14, each 9-run trial 3, each fresh
# 27-run trial 14, the real-time trial 10. Every step skips what is
# already there, so a stopped run goes on where it was.
set -euo pipefail
work="${1:?usage: scripts/paper-round6.sh WORK (a folder for the dataset, its cache and the checkpoints)}"
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh"
mkdir -p "$work"
cd "$work"

# p9: policies/paper as commit cb1e5db shipped it (and until q15 replaced it).
[ -e p9/policy.toml ] || { git -C "$root" archive cb1e5db policies/paper | tar -x; mv policies/paper p9; rmdir policies; }
[ -e .generated ] || { "$bin" sim generate --episodes 15 --targets all --seed 31 --out demos; touch .generated; }
T=(--timeout-s 30 --threads 2 --takeover-after 2)
[ -e .r6a ] || { "$bin" trial --checkpoint p9 --targets P5,P6,P7 --runs 6 --seed 170 "${T[@]}" --relabel demos/r6a --out t-r6a; touch .r6a; }
[ -e .r6b ] || { "$bin" trial --checkpoint p9 --targets P5,P6,P7 --runs 6 --seed 171 "${T[@]}" --relabel demos/r6b --translation-gain 1.25 --out t-r6b; touch .r6b; }
[ -e .r6c ] || { "$bin" trial --checkpoint p9 --targets all --runs 2 --seed 172 "${T[@]}" --relabel demos/r6c --out t-r6c; touch .r6c; }
"$bin" cache --data demos --cache cache --preset paper --frame-step 12 --threads 2

recipe=(--preset paper --split episode --threads 2 --horizon 30 --positions --goal-query
        --history-noise 0.5 --window-stride 12 --val-stride 24
        --takeover-weight 4 --takeover-lead 2 --epochs 2 --patience 3 --lr 9e-5 --seed 6)
[ -e q14/policy.toml ] || "$bin" train --data demos --cache cache "${recipe[@]}" --init p9 \
  --depth-waves 8 --new-lr 2e-3 --out q14
[ -e q15/policy.toml ] || "$bin" train --data demos --cache cache "${recipe[@]}" --init q14 \
  --depth-waves 8 --goal-target --new-lr 4e-4 --out q15

trial() {  # trial OUT ARGS...: a trial into OUT, unless OUT already holds one
  local out="$1"; shift
  [ -e "$out/trials.csv" ] || "$bin" trial --targets all "$@" --out "$out"
}
# Chosen on seed 7, reported on seeds that played no part in choosing.
for c in p9 q14 q15; do trial "t-$c-s7d" --checkpoint "$c" --runs 1 --seed 7 --threads 2; done
for s in 205 206; do trial "t-q15-s$s" --checkpoint q15 --runs 3 --seed "$s" --threads 2; done
trial t-q14-s205 --checkpoint q14 --runs 3 --seed 205 --threads 2
trial t-q15-s207rt --checkpoint q15 --runs 1 --seed 207 --mode realtime --threads 1
