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

# 1. Debian packages
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  say "installing Debian packages: ${missing[*]}"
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
  say "installing torch==$TORCH_VERSION into .venv (libtorch for tch; a few minutes, about 4.7 GB)"
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check "torch==$TORCH_VERSION"
  have_torch || { say "torch $TORCH_VERSION did not import from $venv; remove .venv and run again"; exit 1; }
fi

# Python's MCAP reader, for the test that our recordings open outside cathnav.
if ! "$venv/bin/python" -c 'import mcap, zstandard' 2>/dev/null; then
  say "installing mcap and zstandard into .venv (the recordings' Python reader)"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check "mcap>=1.2" "zstandard>=0.22"
fi

# 3. the build
export VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
case "$profile" in
  release) cargo build --release --locked --quiet ;;
  dev) cargo build --locked --quiet --all-targets ;;
  none) ;;
  *) say "unknown profile '$profile' (release, dev or none)"; exit 2 ;;
esac
