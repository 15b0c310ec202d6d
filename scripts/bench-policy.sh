#!/usr/bin/env bash
# The paper preset's step beside PyTorch's, and its encoder beside the GEMM
# floor, in one run on one machine (never during a training or trials: the
# two would share the cores). Writes OUT/cathnav.txt, OUT/pytorch.txt and OUT/cpu.txt.
# Usage: scripts/bench-policy.sh OUT [STEPS] [THREADS]   (default 30 steps, 2 threads)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:?usage: scripts/bench-policy.sh OUT [STEPS] [THREADS]}"
steps="${2:-30}" threads="${3:-2}"
bin="${CATHNAV:-$root/target/release/cathnav}"
[ -x "$bin" ] || bin="$root/target/debug/cathnav"
mkdir -p "$out"
grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- > "$out/cpu.txt" || true
grep -m1 '^flags' /proc/cpuinfo | tr ' ' '\n' | grep -E '^(avx2|fma|avx512f|avx512_vnni|avx512_bf16|amx_bf16|amx_int8)$' | tr '\n' ' ' >> "$out/cpu.txt" || true
"$bin" bench policy --preset paper --steps "$steps" --plain-steps 2 --threads "$threads" | tee "$out/cathnav.txt"
"$root/.venv/bin/python" "$root/scripts/reference/bench_reference.py" "$steps" "$threads" 2>/dev/null | tee "$out/pytorch.txt"
