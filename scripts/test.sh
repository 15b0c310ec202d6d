#!/usr/bin/env bash
# Runs the test suite with the project's libtorch on the path for build
# scripts, after the house-keeping checks: the formatting (rustfmt.toml) and
# clippy with every warning an error (Cargo.toml's [lints]: no unwrap outside
# tests). Arguments go to `cargo test`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
export VIRTUAL_ENV="$root/.venv" PATH="$root/.venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
say() { printf '\033[1mcathnav test:\033[0m %s\n' "$*" >&2; }
# The toolchain's components; a machine without them (they cannot be
# fetched here) runs the tests and says what it skipped.
if cargo fmt --version >/dev/null 2>&1; then
  say "cargo fmt --check"
  cargo fmt --check || { say "the formatting differs: run 'cargo fmt' and commit"; exit 1; }
else
  say "rustfmt is not installed: the formatting check is skipped"
fi
if cargo clippy --version >/dev/null 2>&1; then
  say "cargo clippy --all-targets -- -D warnings"
  cargo clippy --locked --all-targets --quiet -- -D warnings
else
  say "clippy is not installed: the lint check is skipped"
fi
cargo test --locked "$@"
