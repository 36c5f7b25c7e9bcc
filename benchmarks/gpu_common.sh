# Sourced by gpu_suite.sh and gpu_train.sh: the environment of a GPU run and its stage runner.
set -u
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}
export JAX_PLATFORMS=${JAX_PLATFORMS:-cuda,cpu}

# stage NAME SECONDS CMD...: output in $OUT/NAME.txt. Skipped when SECONDS is 0 or when ONLY
# (comma-separated stage names) is set and does not list NAME. At the limit the command gets
# SIGTERM (evaluate.py then writes the episodes that had ended; train.py and datagen keep their
# checkpoints and whole shards), and SIGKILL STAGE_GRACE (30) s later.
stage() {
  local name=$1 limit=$2; shift 2
  [ "$limit" -gt 0 ] || { echo "=== $name skipped"; return 0; }
  if [ -n "${ONLY:-}" ] && [[ ",$ONLY," != *",$name,"* ]]; then echo "=== $name skipped (ONLY=$ONLY)"; return 0; fi
  echo "=== $name (limit ${limit}s) $(date -u +%T)"
  local t0=$SECONDS
  timeout -k "${STAGE_GRACE:-30}" "$limit" "$@" > "$OUT/$name.txt" 2>&1
  local rc=$?
  tail -n "${STAGE_TAIL:-25}" "$OUT/$name.txt"
  echo "=== $name rc=$rc in $((SECONDS - t0))s"
  return $rc
}
