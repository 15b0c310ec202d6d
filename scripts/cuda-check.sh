#!/usr/bin/env bash
# The CUDA checks, in one run on a machine with an NVIDIA GPU, cargo and the
# project's set-up (scripts/setup.sh: torch==2.13.0 from PyPI carries CUDA 13's
# libraries, so the same build runs on the GPU). Writes JSON and logs to OUT:
#   doctor.txt          libtorch and whether it sees CUDA
#   tests.log           the policy tests (the CUDA engine test runs, not skips)
#   bench-demo.json     cathnav bench policy --preset demo --device cuda
#   bench-paper.json    the same for the paper preset (ViT-S/14 at 224)
#   bench-paper-cpu.json  the paper preset on the CPU beside it (the ratio)
#   trial-paper.json    a real-time trial of the paper preset on CUDA
#   summary.json        what ran, what passed, and the machine
# Usage: scripts/cuda-check.sh OUT [PAPER_CHECKPOINT]   (default policies/paper)
# Minutes on the GPU: about 5 for a warm build. Run it once, then give the machine back.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
out="${1:?usage: scripts/cuda-check.sh OUT [PAPER_CHECKPOINT]}"
paper="${2:-policies/paper}"
mkdir -p "$out"
export VIRTUAL_ENV="$root/.venv" PATH="$root/.venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
say() { printf '\033[1mcathnav cuda-check:\033[0m %s\n' "$*" >&2; }
status=()
step() { # name, command...: runs it, records pass or fail
  local name="$1"; shift
  say "$name"
  if "$@"; then status+=("\"$name\": \"pass\""); else status+=("\"$name\": \"fail ($?)\""); fi
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$out/gpu.txt" 2>&1 || say "nvidia-smi is missing or sees no GPU"
step build cargo build --release --locked
bin="$root/target/release/cathnav"
"$bin" doctor | tee "$out/doctor.txt"
if ! grep -q "cuda: available" "$out/doctor.txt"; then
  # libtorch_cuda.so is linked as needed; some linkers drop it: link it by name.
  say "libtorch does not see CUDA; relinking with libtorch_cuda forced in"
  RUSTFLAGS="-C link-arg=-Wl,--no-as-needed -C link-arg=-ltorch_cuda" cargo build --release --locked
  "$bin" doctor | tee "$out/doctor.txt"
fi
step policy-tests bash -c "cargo test --release --locked --lib policy:: -- --nocapture > '$out/tests.log' 2>&1"
grep -q "skipped: no CUDA" "$out/tests.log" && status+=("\"cuda-test\": \"skipped: no CUDA seen\"")
step bench-demo bash -c "'$bin' bench policy --preset demo --device cuda --steps 100 --json > '$out/bench-demo.json'"
step bench-paper bash -c "'$bin' bench policy --preset paper --device cuda --steps 100 --json > '$out/bench-paper.json'"
step bench-paper-cpu bash -c "'$bin' bench policy --preset paper --device cpu --precision f32 --steps 10 --plain-steps 1 --json > '$out/bench-paper-cpu.json'"
if [ -d "$paper" ]; then
  step trial-paper bash -c "'$bin' trial --checkpoint '$paper' --targets all --runs 1 --seed 7 --mode realtime --device cuda --out '$out/trial-paper' > '$out/trial-paper.log' 2>&1 && cp '$out/trial-paper/trials.json' '$out/trial-paper.json'"
else
  status+=("\"trial-paper\": \"no checkpoint at $paper\"")
fi
cpu="$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
gpu="$(head -1 "$out/gpu.txt" 2>/dev/null)"
( IFS=,; printf '{"gpu": "%s", "cpu": "%s", "commit": "%s", "steps": {%s}}\n' "$gpu" "$cpu" "$(git rev-parse --short HEAD 2>/dev/null)" "${status[*]}" ) > "$out/summary.json"
cat "$out/summary.json"
