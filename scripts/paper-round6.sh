#!/usr/bin/env bash
# Reproduces release 15's last paper-preset policies (manual/results.md,
# release 15, "A sixth round" and "Depth waves and the target's name"):
# from p9 (policies/paper before them, taken from the git history), the
# 135 demonstrations, 54 rollouts of p9 weighted to the targets it misses,
# then two fine-tunes that add to the head what it lacked:
#   q14: --depth-waves 8 (the depth as Fourier features), --new-lr 2e-3
#   q15: q14 and --goal-target (the goal names its target), --new-lr 4e-4
# then a seventh DAgger round: 50 rollouts of q15 weighted to what it
# misses, and a fine-tune of q15 on everything, q17; an eighth round: 50
# rollouts of q17 weighted to P2, q18 (q17 fine-tuned on them) and q19
# (the same with --takeover-lead 4); s1718, the average of q17 and q18
# (policies/paper until round 10); a ninth round (q20, s20) that did not
# improve on it; the trials that chose and report them; on seeds 10 and 11
# more soups, a sibling of q18 (q21), ensembling, older entries and bf16;
# and a tenth round: 30 more expert demonstrations of P2, P4 and P5, q22
# (with --bifurcation-weight 3) and c3, the average of q17, q18 and q22
# (policies/paper).
#
#   scripts/paper-round6.sh WORK    # WORK: a folder with about 14 GB free (each round's cache stays)
#
# On 2 cores (AMD EPYC, AVX-512) it takes about 6 hours: the
# demonstrations 30 s, each round's rollouts 3 to 16 minutes, the feature
# cache 22 (8,998 frames), then 7, 4 and 5 more for rounds 7, 8 and 9
# (11,847, 14,256, 16,189), each fine-tune 14 to 20, each 9-run trial 2 to
# 3, each 27-run trial 4 to 14, each real-time trial 5 to 10. Every step
# skips what is already there, so a stopped run goes on where it was.
set -euo pipefail
work="${1:?usage: scripts/paper-round6.sh WORK (a folder for the dataset, its cache and the checkpoints)}"
source "$(dirname "${BASH_SOURCE[0]}")/experiment-env.sh"
mkdir -p "$work"
cd "$work"

# p9: policies/paper as commit cb1e5db shipped it (and until q15 replaced it).
[ -e p9/policy.toml ] || { git -C "$root" archive cb1e5db policies/paper | tar -x; mv policies/paper p9; rmdir policies; }
[ -e .generated ] || { "$bin" sim generate --episodes 15 --targets all --seed 31 --out demos; touch .generated; }
rollouts() {  # rollouts NAME ARGS...: relabelled rollouts into demos/NAME (its trial in t-NAME), once
  local name="$1"; shift
  [ -e ".$name" ] || { "$bin" trial "$@" --timeout-s 30 --threads 2 --takeover-after 2 --relabel "demos/$name" --out "t-$name"; touch ".$name"; }
}
recache() {  # the new frames of demos into the feature cache
  "$bin" cache --data demos --cache cache --preset paper --frame-step 12 --threads 2
}
finetune() {  # finetune OUT ARGS...: train into OUT on demos, unless OUT holds a policy
  local out="$1"; shift
  [ -e "$out/policy.toml" ] || "$bin" train --data demos --cache cache "$@" --out "$out"
}
soup() {  # soup OUT CHECKPOINT...: their average into OUT, unless OUT holds a policy
  local out="$1"; shift
  [ -e "$out/policy.toml" ] || "$bin" average-policy --checkpoint "$@" --out "$out"
}
rollouts r6a --checkpoint p9 --targets P5,P6,P7 --runs 6 --seed 170
rollouts r6b --checkpoint p9 --targets P5,P6,P7 --runs 6 --seed 171 --translation-gain 1.25
rollouts r6c --checkpoint p9 --targets all --runs 2 --seed 172
recache

base=(--preset paper --split episode --threads 2 --horizon 30 --positions --goal-query
        --history-noise 0.5 --window-stride 12 --val-stride 24
        --takeover-weight 4 --epochs 2 --patience 3 --lr 9e-5)
recipe=("${base[@]}" --takeover-lead 2)
lead4=("${base[@]}" --takeover-lead 4)  # q19's, below
finetune q14 "${recipe[@]}" --init p9 \
  --depth-waves 8 --new-lr 2e-3 --seed 6
finetune q15 "${recipe[@]}" --init q14 \
  --depth-waves 8 --goal-target --new-lr 4e-4 --seed 6
# Round 7: q15's rollouts, two thirds to the targets it missed on seeds 205-206.
rollouts r7a --checkpoint q15 --targets P2,P5,P6,P7 --runs 4 --seed 180
rollouts r7b --checkpoint q15 --targets P2,P5,P6,P7 --runs 4 --seed 181 --translation-gain 1.25
rollouts r7c --checkpoint q15 --targets all --runs 2 --seed 182
recache
finetune q17 "${recipe[@]}" --init q15 \
  --depth-waves 8 --goal-target --seed 7
# Round 8: q17's rollouts, weighted to P2 (its misses on seeds 8, 205, 208), then P4 and P7.
rollouts r8a --checkpoint q17 --targets P2 --runs 8 --seed 183
rollouts r8b --checkpoint q17 --targets P2,P4,P7 --runs 4 --seed 184 --translation-gain 1.25
rollouts r8c --checkpoint q17 --targets P2,P4,P7 --runs 4 --seed 185
rollouts r8d --checkpoint q17 --targets all --runs 2 --seed 186
recache
finetune q18 "${recipe[@]}" --init q17 \
  --depth-waves 8 --goal-target --seed 8
# q19: the same with the weighting's lead at 4 s (the recipe's 2 s cover only the ticks
# inside the wrong branch, as the expert takes over 2 s after the turn that missed).
finetune q19 "${lead4[@]}" --init q17 \
  --depth-waves 8 --goal-target --seed 8
soup s1718 q17 q18

trial() {  # trial OUT ARGS...: a trial into OUT, unless OUT already holds one
  local out="$1"; shift
  [ -e "$out/trials.csv" ] || "$bin" trial --targets all "$@" --out "$out"
}
# Chosen on seed 7 (and q15 against q17, tied there, on seed 8), reported
# on seeds that played no part in choosing.
for c in p9 q14 q15 q17; do trial "t-$c-s7d" --checkpoint "$c" --runs 1 --seed 7 --threads 2; done
for c in q15 q17; do trial "t-$c-s8" --checkpoint "$c" --runs 2 --seed 8 --threads 2; done
for s in 205 206; do trial "t-q15-s$s" --checkpoint q15 --runs 3 --seed "$s" --threads 2; done
# q17's round chose its rollouts' targets by q15's misses on 205 and 206,
# so q17's fresh seed is 208; 205 is beside q15's.
for s in 208 205; do trial "t-q17-s$s" --checkpoint q17 --runs 3 --seed "$s" --threads 2; done
trial t-q14-s205 --checkpoint q14 --runs 3 --seed 205 --threads 2
trial t-q15-s207rt --checkpoint q15 --runs 1 --seed 207 --mode realtime --threads 1
trial t-q17-s209rt --checkpoint q17 --runs 1 --seed 209 --mode realtime --threads 1
# Round 8, chosen on seeds 7 and 8 (27 runs each policy): s1718 (policies/paper).
for c in q18 q19 s1718; do trial "t-$c-s7d" --checkpoint "$c" --runs 1 --seed 7 --threads 2; done
for c in q18 q19 s1718; do trial "t-$c-s8" --checkpoint "$c" --runs 2 --seed 8 --threads 2; done
for s in 210 211; do trial "t-s1718-s$s" --checkpoint s1718 --runs 3 --seed "$s" --threads 2; done
trial t-s1718-s212rt --checkpoint s1718 --runs 2 --seed 212 --mode realtime --threads 1
# Round 9 from s1718 (it did not improve on it: s20 tied s1718 on seed 9).
rollouts r9a --checkpoint s1718 --targets P2,P5 --runs 6 --seed 187
rollouts r9b --checkpoint s1718 --targets P2,P5 --runs 4 --seed 188 --translation-gain 1.25
rollouts r9c --checkpoint s1718 --targets all --runs 2 --seed 189
recache
finetune q20 "${recipe[@]}" --init s1718 \
  --depth-waves 8 --goal-target --seed 9
soup s20 s1718 q20
for c in s20 q20 s1718; do trial "t-$c-s9" --checkpoint "$c" --runs 2 --seed 9 --threads 2; done
# Two more fresh seeds for s1718, run last.
trial t-s1718-s213rt --checkpoint s1718 --runs 2 --seed 213 --mode realtime --threads 1
trial t-s1718-s214 --checkpoint s1718 --runs 3 --seed 214 --threads 2
# Seeds 10 and 11 (results.md, "Seeds 10 and 11"): more soups, q17's sibling q21, ensembling, a plan every
# 24 ticks and bf16, against s1718; none beat it.
soup a3 q17 q18 q20
soup a4 q17 q18 q19 q20
finetune q21 "${recipe[@]}" --init q17 \
  --depth-waves 8 --goal-target --seed 10
soup b3 q17 q18 q21
soup b2 q17 q21
for c in a3 a4 b3 b2 s1718; do trial "t-$c-s10" --checkpoint "$c" --runs 3 --seed 10 --threads 2; done
trial t-s1718-s11 --checkpoint s1718 --runs 3 --seed 11 --threads 2
for s in 10 11; do
  for m in 0.1 0.03; do trial "t-s1718-e$m-s$s" --checkpoint s1718 --ensemble "$m" --runs 3 --seed "$s" --threads 2; done
  trial "t-s1718-rp24-s$s" --checkpoint s1718 --replan-every 24 --runs 3 --seed "$s" --threads 2
done
trial t-s1718-bf-s10 --checkpoint s1718 --precision bf16 --runs 3 --seed 10 --threads 2
trial t-s1718-bf-s10rt --checkpoint s1718 --precision bf16 --mode realtime --runs 2 --seed 10 --threads 1
trial t-s1718-s10rt --checkpoint s1718 --mode realtime --runs 2 --seed 10 --threads 1
# Round 10: 10 more expert demonstrations each of P2, P4 and P5 (demos/x10), q22 = q17 fine-tuned on all 357
# episodes with --bifurcation-weight 3, and c3 = the average of q17, q18 and q22 (policies/paper): 52 of 54 on
# seeds 10 and 11, then reported on fresh seeds 215 to 218.
[ -e .x10 ] || { "$bin" sim generate --episodes 10 --targets P2,P4,P5 --seed 32 --out demos/x10; touch .x10; }
recache
finetune q22 "${recipe[@]}" --init q17 \
  --depth-waves 8 --goal-target --bifurcation-weight 3 --seed 11
soup c2 q17 q22
soup c3 q17 q18 q22
for c in c3 c2; do trial "t-$c-s10" --checkpoint "$c" --runs 3 --seed 10 --threads 2; done
trial t-c3-s11 --checkpoint c3 --runs 3 --seed 11 --threads 2
for s in 215 216 217; do trial "t-c3-s$s" --checkpoint c3 --runs 3 --seed "$s" --threads 2; done
trial t-c3-s218rt --checkpoint c3 --runs 2 --seed 218 --mode realtime --threads 1
