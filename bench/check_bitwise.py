"""Are two runs of the same training bit-identical on one host? Trains each variant twice
through the real engine (bench_train's synthetic batches, 64x192, batch 2, 3 steps, the
profile's seed) and compares every weight and buffer with torch.equal.

    .venv/bin/python bench/check_bitwise.py                # both runs at 2 threads
    .venv/bin/python bench/check_bitwise.py --threads 1,2  # the first at 1 thread, the second at 2

The second form asks whether a stage run by `make repro` (one thread per stage) gives what the
same stage gives under a plain `dvc repro` (all cores).
"""
import argparse
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import bench_train as bt  # noqa: E402
from stages.config import read_params  # noqa: E402
from stages.training import Trainer  # noqa: E402
from stages.training.engine import seed_everything  # noqa: E402

cli = argparse.ArgumentParser(description="two training runs, compared tensor by tensor")
cli.add_argument("--threads", default="2,2", help="intra-op threads of the two runs, e.g. 1,2 (default 2,2)")
threads = [int(t) for t in cli.parse_args().threads.split(",")]
if len(threads) != 2 or min(threads) < 1:
    cli.error(f"--threads takes two positive counts such as 1,2, got {threads}")
args = bt.argparse.Namespace(warmup=0, steps=2, device="cpu", batch=2, height=64, width=192, engine=[])
params = read_params(ROOT / "profiles" / "default.yaml")
for variant in ("steps", "rnw"):
    states = []
    for run in range(2):
        torch.set_num_threads(threads[run])
        cfg = bt.variant_config(params, variant, args)
        seed_everything(cfg.engine.seed)
        task = bt.build_task_for(cfg)
        with tempfile.TemporaryDirectory() as tmp:
            Trainer(task, cfg.engine, tmp, bt.SyntheticTriplets(cfg), logger=bt.StepClock(), progress=False).fit()
        states.append({f"{n}.{k}": v.clone() for n, m in task.modules().items() for k, v in m.state_dict().items()})
    a, b = states
    diff = [k for k in a if not torch.equal(a[k], b[k])]
    print(variant, f"threads {threads[0]} vs {threads[1]}:", "bit-identical" if not diff else f"DIFFER in {len(diff)} tensors, e.g. {diff[:3]}", len(a), "tensors")
