# Sourced by the experiment scripts (anatomies.sh, paper.sh): the project's
# libtorch on the path, and the release binary they run in $bin ($CATHNAV
# over it), or one clear error if it is not built.
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export VIRTUAL_ENV="$root/.venv" PATH="$root/.venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
bin="${CATHNAV:-$root/target/release/cathnav}"
[ -x "$bin" ] || { echo "$(basename "$0"): $bin is not built: run 'make console' (or set CATHNAV)" >&2; exit 1; }

# The anatomy experiments' demonstrations (anatomies.sh, ceiling.sh,
# perception.sh): two per target in anatomies 0..29 (training), one in
# 30..49 (validation and test of the anatomy split), made once per WORK.
demonstrations() {
  local work=$1
  if [ ! -e "$work/.generated" ]; then
    "$bin" sim generate --episodes 2 --anatomies 0..29 --seed 1 --out "$work/demos"
    "$bin" sim generate --episodes 1 --anatomies 30..49 --seed 2 --out "$work/demos"
    touch "$work/.generated"
  fi
}

# The ceiling's head (t30, ceiling.sh), which perception.sh's two-stage
# policies train again on a perception's tokens: everything but the
# encoder, the schedule's length and the output.
T30_HEAD=(--preset demo --split anatomy --threads 2 --window-stride 8 --val-stride 24 --lr 5e-4 --seed 31
  --positions --horizon 15 --history-noise 0.5 --goal-query --goal-augment --goal-patches --goal-target)

# Whether a checkpoint folder holds a finished training.
finished() {
  [ -e "$1/policy.safetensors" ] && grep -q '^finished = true' "$1/policy.toml"
}
