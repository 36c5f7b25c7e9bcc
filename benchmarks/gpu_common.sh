# Sourced by gpu_suite.sh and gpu_train.sh: the environment of a GPU run and its stage runner.
set -u
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}
export JAX_PLATFORMS=${JAX_PLATFORMS:-cuda,cpu}

# Every module a stage imports, checked once per call before the first stage: a missing wheel
# (benchmarks/gpu_wheels.sh makes .whl) stops the call in seconds instead of failing stage by stage.
gpu_preflight() {
  [ -n "${GPU_PREFLIGHT_DONE:-}" ] && return 0
  python3 - <<'PY' || { echo "preflight failed: carry the wheels of benchmarks/gpu_wheels.sh (.whl) and install them first" >&2; exit 3; }
import importlib, sys
import os
names = ["jax", "flax", "optax", "orbax.checkpoint", "numpy", "cv2", "mujoco", "mujoco.mjx", "trimesh",
         "tyro", "tqdm", "docstring_parser", "typeguard", "mjx_clutter", "nets", "search"]
if os.environ.get("GPU_NEEDS") == "fit":  # training on carried datasets alone: no simulator (.whl_fit)
    names = [n for n in names if n not in ("mujoco", "mujoco.mjx", "trimesh")]
missing = []
for n in names:
    try:
        importlib.import_module(n)
    except Exception as e:  # noqa: BLE001 - report every failure, whatever it is
        missing.append(f"{n} ({type(e).__name__}: {e})")
print("preflight:", "missing " + ", ".join(missing) if missing else f"all {len(names)} imports ok")
sys.exit(1 if missing else 0)
PY
  export GPU_PREFLIGHT_DONE=1
}
gpu_preflight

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
