#!/usr/bin/env bash
# Installs what cathnav needs and is missing, nothing more:
#   1. Debian packages (libudev-dev, libclang-dev, nasm, socat, tmux, pkg-config)
#   2. libtorch: torch==2.13.0 from PyPI into the project-local .venv
#   3. the build (cargo, with LIBTORCH_USE_PYTORCH=1; the binary carries an
#      rpath to .venv's libtorch, so it runs without LD_LIBRARY_PATH)
# Usage: scripts/setup.sh [release|dev]   (prints nothing to do when all is there)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
profile="${1:-release}"
TORCH_VERSION="2.13.0"
APT_PACKAGES=(libudev-dev libclang-dev nasm socat tmux pkg-config libturbojpeg0-dev)

say() { printf '\033[1mcathnav setup:\033[0m %s\n' "$*" >&2; }

# Refuses early, naming the folder, when its disk cannot hold the next step:
# a full disk otherwise fails deep inside pip or the linker, long after the start.
need_space() { # folder, GiB, what for
  local dir="$1" gib="$2" what="$3" free_kib
  while [ ! -d "$dir" ]; do dir="$(dirname "$dir")"; done
  free_kib="$(df -Pk "$dir" | awk 'NR==2 {print $4}')"
  if [ -n "$free_kib" ] && [ "$free_kib" -lt $((gib * 1024 * 1024)) ]; then
    say "$what needs about $gib GiB free on the disk of $dir; it has $((free_kib / 1024 / 1024)) GiB. Free some space (df -h $dir) and run again"
    exit 1
  fi
}

# 1. Debian packages
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  say "installing Debian packages: ${missing[*]} (about a minute)"
  sudo=""
  if [ "$(id -u)" != 0 ]; then
    command -v sudo >/dev/null || { say "need root (or sudo) to install ${missing[*]}"; exit 1; }
    sudo="sudo"
  fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# 2. libtorch from PyPI into .venv
venv="$root/.venv"
have_torch() {
  [ -x "$venv/bin/python" ] &&
    [ "$("$venv/bin/python" -c 'import torch,sys; sys.stdout.write(torch.__version__.split("+")[0])' 2>/dev/null)" = "$TORCH_VERSION" ]
}
if ! have_torch; then
  say "installing torch==$TORCH_VERSION into .venv (libtorch for tch; about 4.7 GB: 2 to 5 minutes, pip shows each download)"
  # pip unpacks its wheels in the temporary folder, then installs them into .venv.
  need_space "$venv" 6 "torch==$TORCH_VERSION in .venv"
  need_space "${TMPDIR:-/tmp}" 4 "pip's download of torch==$TORCH_VERSION (TMPDIR)"
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  # No pip cache: it would keep a second copy of the 4.7 GB.
  # Not quiet: pip's download lines (a bar on a terminal) show it is moving.
  "$venv/bin/python" -m pip install --no-cache-dir --disable-pip-version-check "torch==$TORCH_VERSION"
  have_torch || { say "torch $TORCH_VERSION did not import from $venv; remove .venv and run again"; exit 1; }
fi

# Python's MCAP reader, for the test that our recordings open outside cathnav.
if ! "$venv/bin/python" -c 'import mcap, zstandard' 2>/dev/null; then
  say "installing mcap and zstandard into .venv (the recordings' Python reader)"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check "mcap>=1.2" "zstandard>=0.22"
fi

# 3. the build
export VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
# A first build fills target/ with about 7 GB (the tests) or 3 GB (release),
# and takes about 15 minutes on 2 cores; later ones only what changed.
# Cargo's own progress shows (a bar on a terminal, a line a crate elsewhere).
case "$profile" in
  release)
    if [ ! -d "$root/target/release/deps" ]; then
      need_space "$root" 4 "the first release build (target/)"
      say "building cathnav (release; the first build compiles about 400 crates: about 15 minutes on 2 cores)"
    fi
    cargo build --release --locked ;;
  dev)
    if [ ! -d "$root/target/debug/deps" ]; then
      need_space "$root" 8 "the first build of the tests (target/)"
      say "building cathnav and its tests (the first build compiles about 400 crates: about 15 minutes on 2 cores)"
    fi
    cargo build --locked --all-targets ;;
  none) ;;
  *) say "unknown profile '$profile' (release, dev or none)"; exit 2 ;;
esac
