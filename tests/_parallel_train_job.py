"""Run by tests/test_train_parallel.py in a subprocess (faked CPU devices or several processes):
train the tiny DIPN of test_train for 4 steps and save the flat final params and the losses.

    python tests/_parallel_train_job.py DATA OUT NAME DEVICES [COORDINATOR NUM_PROCESSES PROCESS_ID] [--stop-at 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from test_train import _flat, dipn_cfg  # noqa: E402

from nets import training  # noqa: E402
from nets.parallel import ParallelConfig, host_copy  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("data")
ap.add_argument("out")
ap.add_argument("name")
ap.add_argument("devices", type=int)
ap.add_argument("--coordinator", default="")
ap.add_argument("--num-processes", type=int, default=1)
ap.add_argument("--process-id", type=int, default=0)
ap.add_argument("--stop-at", type=int, default=None)
a = ap.parse_args()
cfg = dipn_cfg(a.data, a.out, a.name, steps=4, checkpoint_every=2, eval_every=4)
cfg = dataclasses.replace(cfg, parallel=ParallelConfig(a.devices, a.coordinator, a.num_processes, a.process_id))
res = training.train(cfg, stop_at_step=a.stop_at, log_fn=None)
params = host_copy(res.state.params)
tag = f"{a.name}-p{a.process_id}"
np.save(os.path.join(a.out, f"{tag}-params.npy"), _flat(params))
np.save(os.path.join(a.out, f"{tag}-losses.npy"), res.losses)
print("devices", res.state.step.sharding.mesh.devices.size if hasattr(res.state.step.sharding, "mesh") else 1)
