"""Digest of the checkpoints of a 3-step training run of every method on the tiny fixtures.

A behaviour-preserving refactor of the methods must leave these digests unchanged: run this
script before and after, and compare the printed lines (or the JSON written with ``--out``)::

    .venv/bin/python scripts/checkpoint_digests.py --out before.json      # on the old tree
    .venv/bin/python scripts/checkpoint_digests.py --compare before.json  # on the new tree

For each run it trains, in a temporary folder, on ``tests/fixtures_tiny.py``'s dataset
(64 x 96 pixels, 6 frames per sequence): the day prior (md2 on day_train, also the
``init: day`` start and the GAN prior), the SIE pretraining, then md2, he, rnw and steps
(M_uc, joint, pretrained SIE, static mask), each 3 steps of batch 2 with validation and a
checkpoint every step. The digest of a checkpoint is the SHA-256 over every entry of the
saved dict in key order (tensors by dtype, shape and bytes; other values by ``repr``): the
weights, the optimiser states, the RNG states, the extra state (static-mask threshold, GAN
pool), the stored config and the validation metrics. ``--methods`` adds variants that exist
only on one side (``sie_md2``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

SMOKE = {
    "init": "day",
    "model": {"encoder_width": 0.125, "pose_width": 0.125, "num_scales": 2, "disc_width": 0.125, "pool_size": 4},
    "data": {"height": 64, "width": 96, "max_val_images": 2},
    "sie": {"calibration_channels": 4},
    "engine": {"max_steps": 3, "batch_size": 2, "log_every": 1, "ckpt_every": 1, "val_every": 1, "device": "cpu",
               "seed": 5},
}
DAY = {"method": "md2", "init": "scratch", "data": {"train_split": "day_train", "val_split": "day_test", "day_split": ""}}
SIE = {"method": "sie"}
VARIANTS = {
    "md2": {"method": "md2"},
    "he": {"method": "md2", "input_enhancement": "he"},
    "rnw": {"method": "rnw", "input_enhancement": "mcie", "loss": {"static_mask": True}},
    "steps": {"method": "steps", "mask": "muc", "joint": True, "sie_init": "pretrained", "loss": {"static_mask": True}},
    "sie_md2": {"method": "sie_md2"},
}


def _feed(h: "hashlib._Hash", value: Any) -> None:
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, dict):
        h.update(b"{")
        for k in sorted(value, key=str):
            h.update(repr(k).encode())
            _feed(h, value[k])
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[")
        for v in value:
            _feed(h, v)
        h.update(b"]")
    else:
        h.update(repr(value).encode())


def digest(path: Path) -> str:
    h = hashlib.sha256()
    _feed(h, torch.load(path, map_location="cpu", weights_only=True))
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=["md2", "he", "rnw", "steps"], choices=sorted(VARIANTS))
    ap.add_argument("--out", type=Path, help="write the digests as JSON")
    ap.add_argument("--compare", type=Path, help="JSON of an earlier run: exit 1 unless every shared digest matches")
    args = ap.parse_args(argv)

    import stages
    from fixtures_tiny import make_tiny_dataset
    from stages.config import build, deep_merge
    from stages.methods.train_stage_config import TrainStageConfig
    from stages.dag.train import run

    print(f"stages from {Path(stages.__file__).parent}")

    def cfg(*over: dict) -> TrainStageConfig:
        merged = SMOKE
        for o in over:
            merged = deep_merge(merged, o)
        return build(TrainStageConfig, merged, "digest")

    result: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = make_tiny_dataset(tmp / "data", height=64, width=96, n_frames=6)
        runs = [("day", cfg(DAY), {}), ("sie", cfg(SIE, {"engine": {"batch_size": 2}}), {})]
        runs += [(m, cfg(VARIANTS[m]), {"day_checkpoint": tmp / "day", "sie_checkpoint": tmp / "sie"})
                 for m in args.methods]
        for name, c, ckpts in runs:
            run(c, data, tmp / name, progress=False, **ckpts)
            for kind in ("last", "best"):
                key = f"{name}/{kind}.pt"
                result[key] = digest(tmp / name / "checkpoints" / f"{kind}.pt")
                print(f"{key:16s} {result[key]}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    if args.compare:
        before = json.loads(args.compare.read_text())
        shared = sorted(set(before) & set(result))
        diff = [k for k in shared if before[k] != result[k]]
        print(f"compared {len(shared)} checkpoints with {args.compare}: "
              + ("all identical" if not diff else f"DIFFERENT: {diff}"))
        return 1 if diff or not shared else 0
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
