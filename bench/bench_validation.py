"""What one validation of a night run costs, part by part (the engine's ``Trainer._validate``).

A depth run validates every ``engine.val_every`` steps: precise BN re-estimates the depth net's
BatchNorm statistics over ``engine.bn_recalibration_batches`` fixed training batches, then the
net predicts every validation frame and the metrics are computed. This script builds the
stage's task exactly as ``train_night`` does (``init: scratch``, so no checkpoint is needed) and
times, over ``--rounds`` rounds, median milliseconds per validation of:

* ``read val set``: reading and resizing the validation frames (what the engine now does at the
  first validation only, when they fit in ``engine.VALIDATION_CACHE_BYTES``);
* ``precise BN, whole net``: the calibration forward passes through the whole depth net (what
  the engine did before 2026-12-24);
* ``precise BN, encoder``: the same through the encoder alone (the engine now), and whether the
  two give bit-identical statistics;
* ``predict + metrics``: ``task.validate`` on the batches in memory.

It prints the fp32 matmul baseline of the same run beside them. Only the method's own
preprocessing (HE, MCIE) runs in front of the net: SIE methods need a pretrained SIE and are
refused.

    .venv/bin/python bench/bench_validation.py                       # md2, data/synthnight, params.yaml
    .venv/bin/python bench/bench_validation.py --variant he --rounds 5
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP (see bench_train.py)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from stages.methods.training_data import build_datasets  # noqa: E402
from stages.datasets.schema import DatasetReader  # noqa: E402
from stages.evaluation.scoring import DepthProtocol  # noqa: E402
from stages.methods.factory import build_task  # noqa: E402
from stages.methods.registry import method_class  # noqa: E402
from stages.tooling import pipeline  # noqa: E402
from stages.training.batchnorm import batchnorm_layers, recalibrated_batchnorm  # noqa: E402
from stages.training.data import build_calibration_loader, build_eval_loader  # noqa: E402

from bench_train import matmul_gflops  # noqa: E402


def _ms(fn) -> float:
    t = time.perf_counter()
    fn()
    return 1000.0 * (time.perf_counter() - t)


def _statistics(depth: torch.nn.Module) -> list[torch.Tensor]:
    return [t.clone() for bn in batchnorm_layers(depth) for t in (bn.running_mean, bn.running_var)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="md2", help="train_night variant without an SIE (md2, he, oracle_md2)")
    parser.add_argument("--data", default="data/synthnight", help="dataset root (default data/synthnight)")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as make repro runs a stage)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = pipeline.load_stage_config("train_night", args.params, {"init": "scratch"}, variant=args.variant)
    if "sie" in method_class(cfg.method).inference_modules(cfg):
        parser.error(f"--variant {args.variant}: method {cfg.method!r} needs a pretrained SIE; "
                     "take one without (md2, he, oracle_md2)")
    if not cfg.engine.bn_recalibration_batches:
        parser.error(f"{args.params}: engine.bn_recalibration_batches is 0 for {args.variant}: no precise BN to time")
    train_ds, val_ds = build_datasets(cfg, args.data)
    if val_ds is None:
        parser.error(f"{args.params}: data.val_split of {args.variant} is empty: nothing to validate")
    task = build_task(cfg, protocol=DepthProtocol(cap_m=DatasetReader(args.data).info.depth_cap_m))
    modules = task.modules()
    for m in modules.values():
        m.eval()
    task.bind(modules)
    depth = modules["depth"]
    eng = cfg.engine
    calibration = list(build_calibration_loader(train_ds, eng.bn_recalibration_batches, eng.batch_size, eng.seed))
    val_batch = eng.val_batch_size or eng.batch_size

    figures: dict[str, list[float]] = {k: [] for k in ("read val set", "precise BN, whole net",
                                                       "precise BN, encoder", "predict + metrics")}
    same = True
    with torch.no_grad():
        for _ in range(args.rounds):
            batches: list = []
            figures["read val set"].append(_ms(lambda: batches.extend(build_eval_loader(val_ds, val_batch, 0, eng.seed))))
            inputs = [task.batchnorm_inputs(b)["depth.encoder"] for b in calibration]
            stats = {}
            for label, name, module in (("precise BN, whole net", "depth", depth),
                                        ("precise BN, encoder", "depth.encoder", depth.encoder)):
                def recalibrate() -> None:
                    with recalibrated_batchnorm({name: module}, ({name: x} for x in inputs)):
                        stats[label] = _statistics(depth)
                figures[label].append(_ms(recalibrate))
            same = same and all(torch.equal(a, b) for a, b in zip(stats["precise BN, whole net"],
                                                                  stats["precise BN, encoder"]))
            figures["predict + metrics"].append(_ms(lambda: task.validate(batches)))
    matmul = matmul_gflops()
    print(f"validation of train_night {args.variant}: {len(val_ds)} frames at {cfg.data.height}x{cfg.data.width}, "
          f"batch {val_batch}; precise BN over {len(calibration)} batches of {eng.batch_size}; "
          f"{args.threads} thread(s), {args.rounds} round(s); fp32 matmul {matmul:.1f} GFLOP/s")
    for label, values in figures.items():
        print(f"  {label:<24} {statistics.median(values):8.1f} ms per validation (median)")
    print(f"  encoder-only statistics bit-identical to the whole net's: {same}")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
