"""Train GN or DIPN.

    python train.py --preset dipn-debug                  # CPU, < 2 min, data made on the fly
    python train.py --preset gn-debug
    python train.py --preset dipn-paper --data.folder data/push --name dipn-v1   # GPU
    python train.py --preset gn-paper --train.lr 3e-5 --sweep.seeds 0 1 2
    python train.py --preset dipn-debug --help          # every field of the config

The library is ``nets.training`` (``train(cfg)``); presets are in ``nets.train_presets``.
Outputs go to ``<out_dir>/<name>/``: config.json, metrics.jsonl, tb/, checkpoints/, export/.
Rerunning the same command resumes from ``checkpoints/latest``.
"""

from __future__ import annotations

import dataclasses
import sys


def parse(argv: list[str]):
    """(Config, preset name) from the command line: ``--preset NAME`` then tyro overrides."""
    import tyro

    from nets.train_presets import PRESETS
    from nets.training import Config

    argv = list(argv)
    preset = "dipn-debug"
    for i, a in enumerate(argv):
        if a == "--preset" and i + 1 < len(argv):
            preset = argv[i + 1]
            del argv[i:i + 2]
            break
        if a.startswith("--preset="):
            preset = a.split("=", 1)[1]
            del argv[i]
            break
    if preset not in PRESETS:
        raise SystemExit(f"unknown --preset {preset!r}; choose one of: {', '.join(PRESETS)}")
    default = PRESETS[preset]
    given = {a.split("=", 1)[0] for a in argv}
    if "--data.folder" in given and not given & {"--data.on-the-fly", "--data.no-on-the-fly"}:
        # a dataset folder replaces a preset's on-the-fly data
        default = dataclasses.replace(default, data=dataclasses.replace(default.data, on_the_fly=False))
    cfg = tyro.cli(Config, default=default, args=argv,
                   description=f"Train GN / DIPN (preset {preset}; --preset one of {', '.join(PRESETS)})")
    if not cfg.data.on_the_fly:  # the generator's settings would be ignored: say so instead
        unused = sorted(f for f in (g.replace("_", "-") for g in given)
                        if f == "--data.engine" or f.startswith("--data.gen-"))
        if unused:
            one = len(unused) == 1
            raise SystemExit(f"error: {', '.join(unused)} {'sets' if one else 'set'} the on-the-fly generator, but "
                             f"the data come from --data.folder {cfg.data.folder}: drop {'it' if one else 'them'}, "
                             f"or train with --data.on-the-fly instead")
    return cfg, preset


def main(argv: list[str] | None = None):
    cfg, preset = parse(sys.argv[1:] if argv is None else argv)
    from mjx_clutter.compile_cache import enable_compile_cache
    from nets.training import TrainError, train

    enable_compile_cache()  # a resumed run reads its compiled steps back

    try:
        res = train(cfg)
    except TrainError as e:
        raise SystemExit(f"error: {e}") from None
    rate = (f"{res.samples_per_s:.1f} samples/s" if res.samples_per_s == res.samples_per_s
            else "no rate (every step ran in the compiled first chunk)")
    print(f"{preset}: {res.step} steps, {len(res.variants)} variant(s), compile {res.compile_s:.1f} s, "
          f"train {res.train_s:.1f} s, {rate}; run in {res.run_dir}")
    for v, row in enumerate(res.eval_rows):
        keys = [k for k in row if not k.startswith("baseline_") and "baseline_" + k in row]
        print(f"  variant {v}: " + ", ".join(f"{k} {row[k]:.4g} (baseline {row['baseline_' + k]:.4g})"
                                             for k in keys))
    return res


if __name__ == "__main__":
    main()
