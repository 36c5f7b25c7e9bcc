"""Start-up cost of the networks: seconds for the first ``init_dipn`` / ``init_gn`` call.

Not a test. Each config runs in a fresh process with an empty compilation cache, so the time is
what ``python train.py`` pays before its first step (tracing + XLA compile + the draw). Prints a
table and one JSON line (``--json PATH`` also writes it to a file).

    python benchmarks/bench_init.py                      # every config below
    python benchmarks/bench_init.py --configs dipn-cpu gn-cpu
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CONFIGS = {
    "dipn-small": "dipn.init_dipn(key, dipn.DIPNConfig.small())",
    "dipn-cpu": "dipn.init_dipn(key, tp.dipn_cpu_config())",
    "dipn-vft": "dipn.init_dipn(key, dipn.DIPNConfig())",
    "gn-cpu": "gn.init_gn(key, tp.gn_debug_config())",
    "gn-default": "gn.init_gn(key, gn.GNConfig())",
    "gn-paper": "gn.init_gn(key, gn.GNConfig.paper())",
}

CHILD = """
import time, jax
from nets import dipn, gn, layers, train_presets as tp
key = jax.random.key(0)
t = time.perf_counter()
p = jax.block_until_ready({expr})
print(time.perf_counter() - t, layers.count_params(p))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--json", default="", help="also write the JSON line here")
    a = ap.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = []
    print(f"{'config':<12} {'params':>11} {'first init (s)':>15}")
    for name in a.configs:
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache, PYTHONPATH=root)
            r = subprocess.run([sys.executable, "-c", CHILD.format(expr=CONFIGS[name])], env=env,
                               capture_output=True, text=True)
        if r.returncode:
            sys.exit(f"{name}: the init failed:\n{r.stderr[-2000:]}")
        seconds, params = r.stdout.split()[-2:]
        rows.append(dict(config=name, params=int(params), init_s=round(float(seconds), 2)))
        print(f"{name:<12} {int(params):>11,} {float(seconds):>15.1f}", flush=True)
    line = json.dumps(dict(bench="init", rows=rows))
    print(line)
    if a.json:
        with open(a.json, "w") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
