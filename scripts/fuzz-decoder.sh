#!/usr/bin/env bash
# Fuzzes the rig protocol's decoder for a bounded time (default 60 s).
#   scripts/fuzz-decoder.sh [SECONDS]
# Needs a nightly toolchain and cargo-fuzz:
#   rustup toolchain install nightly && cargo install cargo-fuzz
# Findings land in fuzz/artifacts/decoder/; the corpus in fuzz/corpus/decoder/.
set -euo pipefail
secs="${1:-60}"
cd "$(dirname "$0")/../fuzz"
if ! cargo +nightly fuzz --help >/dev/null 2>&1; then
    echo "cargo-fuzz is not installed: rustup toolchain install nightly && cargo install cargo-fuzz" >&2
    exit 2
fi
cargo +nightly fuzz run decoder -- -max_total_time="$secs" -max_len=512
