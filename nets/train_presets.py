"""Named training presets (``python train.py --preset NAME``); every field stays overridable.

* ``dipn-debug`` / ``gn-debug``: CPU, under 2 minutes on 2 cores, data generated on the fly with
  the cpu engine on the tiny pool (or ``--data.folder``); loss goes down, held-out metric beats
  the nothing-moves / constant baseline.
* ``dipn-paper``: VFT's DIPN (``DIPNConfig()``), SGD lr 1e-3 momentum 0.9 wd 1e-4, batch 64,
  one-epoch warm-up then cosine, 76 epochs of 200 000 pushes (anchors §3.4). GPU.
* ``gn-paper``: ``GNConfig.paper()``, SGD lr 5e-5 momentum 0.9 wd 2e-5, x0.5 every 2000 steps
  (anchors §4), batch 16. GPU.
* ``dipn-cpu`` / ``gn-cpu``: the reduced models whose weights ship in ``nets/weights``, with the
  recipes of the shipped runs (DIPN: 6,000 steps at batch 64, 71 s on one H100; about 1.8 hours
  on a 2-core CPU at the 1.1 s per step measured there since the windowed renderer and per-step
  calls on the CPU, where it was 8.4 s).
* ``dipn-gpu`` / ``gn-gpu``: GPU runs of shippable size (every weight file under 16 MiB): VFT's
  DIPN at half width (2.7 M params) and the default GN (3.1 M), Adam with a cosine schedule, for
  runs of minutes to hours (set ``--train.steps``).
"""

from __future__ import annotations

import dataclasses

from nets.dipn import DIPNConfig
from nets.gn import GNConfig
from nets.train_config import Config, DataConfig, TrainConfig


def gn_debug_config(**kw) -> GNConfig:
    """A narrow 224 px GN for CPU runs (about 30 k params, 16 rotations). The 1-channel gripper
    convs are 5 x 15 instead of VFT's 13 x 63: at 320 px those two convs dominated a CPU step
    (~9 s per batch of 8 with 13 x 63 on 2 cores)."""
    base = dict(stage_sizes=(1, 1, 1, 1), stage_features=(8, 16, 16, 32), stem_features=8, fpn_features=16,
                head_features=(16, 8, 8), gripper_kernel=(5, 15))
    return GNConfig(**{**base, **kw})


def gn_cpu_config(**kw) -> GNConfig:
    """A wider CPU GN (BasicBlock [1,1,1,1], widths 16-64, FPN 32): ~8 s per batch-8 step on
    2 contended cores, too slow for the shipped run (which uses ``gn_debug_config``)."""
    base = dict(stage_sizes=(1, 1, 1, 1), stage_features=(16, 32, 64, 64), stem_features=16, fpn_features=32,
                head_features=(32, 16, 16))
    return GNConfig(**{**base, **kw})


def dipn_cpu_config(**kw) -> DIPNConfig:
    """The shipped CPU-trained DIPN: ``DIPNConfig.small()`` widths on a 96 px (19 cm) frame."""
    base = dict(image_size=96, crop_size=40, start_px=(20, 48), push_mask_width_px=17,
                stage_features=(16, 16, 32, 32), stem_features=16, scene_features=64, obj_features=32,
                direct_features=(64, 64), interact_features=(64, 64, 64), decoder_features=(64, 32, 3, 3))
    return DIPNConfig(**{**base, **kw})


def dipn_gpu_config(**kw) -> DIPNConfig:
    """VFT's DIPN at half width: 2.7 M params (10 MiB float32) instead of 10.6 M."""
    base = dict(stage_features=(32, 64, 128, 256), stem_features=32, scene_features=256,
                direct_features=(128, 128), interact_features=(128, 128, 128), decoder_features=(128, 64, 16, 3, 3))
    return DIPNConfig(**{**base, **kw})


def _presets() -> dict[str, Config]:
    fly = DataConfig(on_the_fly=True, engine="cpu", gen_pool="tiny", gen_batch=16, eval_samples=48)
    dipn_debug = Config(
        net="dipn", name="dipn-debug", dipn=DIPNConfig.small(), data=fly,
        train=TrainConfig(steps=150, batch_size=16, chunk_steps=10, optimizer="adam", lr=3e-3,
                          weight_decay=0.0, warmup_steps=10, schedule="cosine", eval_every=50,
                          checkpoint_every=50, eval_batch=24))
    gn_debug = Config(
        net="gn", name="gn-debug", gn=gn_debug_config(), data=dataclasses.replace(fly, gen_max_objects=4),
        train=TrainConfig(steps=40, batch_size=4, chunk_steps=10, optimizer="adam", lr=2e-3,
                          weight_decay=0.0, warmup_steps=5, schedule="cosine", eval_every=20,
                          checkpoint_every=20, eval_batch=16))
    dipn_paper = Config(
        net="dipn", name="dipn-paper", dipn=DIPNConfig(),
        data=DataConfig(folder="data/push", holdout_fraction=0.02, eval_samples=4096, engine="mjx",
                        gen_pool="vft-10"),
        train=TrainConfig(steps=237_500, batch_size=64, chunk_steps=100, optimizer="sgd", lr=1e-3,
                          momentum=0.9, weight_decay=1e-4, warmup_steps=3125, schedule="cosine",
                          min_lr_factor=1e-5, eval_every=3100, checkpoint_every=1000, eval_batch=64))
    gn_paper = Config(
        net="gn", name="gn-paper", gn=GNConfig.paper(),
        data=DataConfig(folder="data/grasp", holdout_fraction=0.05, eval_samples=2048, engine="mjx",
                        gen_pool="vft-10", gen_max_objects=10),
        train=TrainConfig(steps=20_000, batch_size=16, chunk_steps=100, optimizer="sgd", lr=5e-5,
                          momentum=0.9, weight_decay=2e-5, schedule="step", step_every=2000, step_factor=0.5,
                          eval_every=1000, checkpoint_every=1000, eval_batch=32))
    dipn_cpu = Config(
        net="dipn", name="dipn-cpu", dipn=dipn_cpu_config(),
        data=DataConfig(folder="data/push", holdout_fraction=0.1, eval_samples=400),
        train=TrainConfig(steps=6000, batch_size=64, chunk_steps=25, optimizer="adam", lr=1e-3,
                          weight_decay=0.0, warmup_steps=50, schedule="cosine", eval_every=250,
                          checkpoint_every=50, eval_batch=40))
    gn_cpu = Config(
        net="gn", name="gn-cpu", gn=gn_debug_config(),
        data=DataConfig(folder="data/grasp", holdout_fraction=0.1, eval_samples=320),
        train=TrainConfig(steps=800, batch_size=8, chunk_steps=10, optimizer="adam", lr=1e-3,
                          weight_decay=0.0, warmup_steps=10, schedule="cosine", eval_every=160,
                          checkpoint_every=80, eval_batch=16))
    dipn_gpu = Config(
        net="dipn", name="dipn-gpu", dipn=dipn_gpu_config(),
        data=DataConfig(folder="data/push", holdout_fraction=0.02, eval_samples=2048),
        train=TrainConfig(steps=20_000, batch_size=64, chunk_steps=50, optimizer="adam", lr=1e-3,
                          weight_decay=0.0, warmup_steps=200, schedule="cosine", min_lr_factor=0.01,
                          eval_every=500, checkpoint_every=500, eval_batch=128))
    gn_gpu = Config(
        net="gn", name="gn-gpu", gn=GNConfig(),
        data=DataConfig(folder="data/grasp", holdout_fraction=0.05, eval_samples=1024),
        train=TrainConfig(steps=10_000, batch_size=16, chunk_steps=50, optimizer="adam", lr=1e-4,
                          weight_decay=0.0, warmup_steps=100, schedule="cosine", min_lr_factor=0.01,
                          eval_every=500, checkpoint_every=500, eval_batch=32))
    return {"dipn-debug": dipn_debug, "gn-debug": gn_debug, "dipn-paper": dipn_paper, "gn-paper": gn_paper,
            "dipn-cpu": dipn_cpu, "gn-cpu": gn_cpu, "dipn-gpu": dipn_gpu, "gn-gpu": gn_gpu}


PRESETS: dict[str, Config] = _presets()
