# Sourced by the experiment scripts (anatomies.sh, paper.sh): the project's
# libtorch on the path, and the release binary they run in $bin ($CATHNAV
# over it), or one clear error if it is not built.
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export VIRTUAL_ENV="$root/.venv" PATH="$root/.venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
bin="${CATHNAV:-$root/target/release/cathnav}"
[ -x "$bin" ] || { echo "$(basename "$0"): $bin is not built: run 'make console' (or set CATHNAV)" >&2; exit 1; }
