"""Two CPU processes (gloo) launched by torchrun train the toy GAN: both ranks end with
identical weights, the loss goes down, a resumed distributed run continues correctly, and the
result matches one process with the same global batch.

Run as a script by torchrun (``python -m torch.distributed.run ... this_file.py OUT``), it is
the worker."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def _worker(out: str) -> None:
    """Train 10 steps, then (a second Trainer, as a restarted job would) resume to 20."""
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(REPO))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from stages.training import Trainer
    from test_training_engine import ToyData, new_task

    # one process group for both jobs (the engine uses a group it finds and leaves it alone);
    # this saves a second torchrun launch
    dist.init_process_group("gloo")
    for steps, resume in ((10, False), (20, True)):
        task = new_task(dropout=0.0, pool_size=1)
        summary = Trainer(task, _cfg(steps, batch_size=3), out, ToyData(), ToyData(4, name="toy_val"),
                          resume=resume, progress=False).fit()
    rank = dist.get_rank()
    torch.save({"summary_steps": summary["steps"], "start_step": summary["start_step"],
                "world_size": summary["world_size"],
                "modules": {n: m.state_dict() for n, m in task.modules().items()}},
               Path(out) / f"rank{rank}.pt")
    dist.destroy_process_group()


def _cfg(steps: int, batch_size: int):
    from test_training_engine import make_cfg

    return make_cfg(max_steps=steps, batch_size=batch_size, lr=5e-3, step_at=[12], ckpt_every=5,
                    log_every=1, val_every=5)


def _launch(out: Path, *worker_args: str) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(Path(__file__).resolve()), str(out), *worker_args]
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.mark.slow
def test_two_gloo_processes_agree_resume_and_match_one_process(tmp_path):
    from stages.training import Trainer, load_checkpoint, read_history
    from test_training_engine import ToyData, new_task

    out = tmp_path / "ddp"
    _launch(out)
    r0 = torch.load(out / "rank0.pt", weights_only=True)
    r1 = torch.load(out / "rank1.pt", weights_only=True)
    assert r0["world_size"] == r1["world_size"] == 2
    assert (r0["start_step"], r0["summary_steps"]) == (r1["start_step"], r1["summary_steps"]) == (10, 20)
    for name, sd in r0["modules"].items():
        for k, v in sd.items():
            assert torch.equal(v, r1["modules"][name][k]), f"{name}.{k} differs across ranks"
    ck = load_checkpoint(out / "checkpoints/last.pt")
    assert ck["step"] == 20 and ck["world_size"] == 2 and len(ck["ranks"]) == 2
    recon = read_history(out / "dvclive", "train/recon")
    assert [s for s, _ in recon] == list(range(1, 21))
    assert recon[-1][1] < 0.7 * recon[0][1]

    # one process with batch 2 x 3 sees the same samples; averaged gradients make the same steps
    single = new_task(dropout=0.0, pool_size=1)
    Trainer(single, _cfg(20, batch_size=6), tmp_path / "single", ToyData(), ToyData(4, name="toy_val"), logger="none",
            progress=False).fit()
    for name, mod in single.modules().items():
        for k, v in mod.state_dict().items():
            torch.testing.assert_close(r0["modules"][name][k], v, rtol=1e-4, atol=1e-5)


def _steps_worker(out: str) -> None:
    """Two STEPS steps (joint SIE called twice per forward, GAN, M_uc) under DDP."""
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(REPO))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from stages.training import Trainer
    from test_methods_config import TinyTriplets, tiny_cfg
    from test_methods_tasks import _prior

    dist.init_process_group("gloo")
    cfg = tiny_cfg(method="steps", sie_init="scratch", engine={"max_steps": 2, "ckpt_every": 2})
    from stages.methods.depth.steps import STEPSTask

    torch.manual_seed(0)
    task = STEPSTask(cfg, day_prior=_prior(cfg))
    Trainer(task, cfg.engine, out, TinyTriplets(4, dark=0.3), logger="none", progress=False).fit()
    # parameters only: BatchNorm running statistics are broadcast from rank 0 at each forward and
    # then updated locally, so after the last step they differ by one rank-local update
    torch.save({n: dict(m.named_parameters()) for n, m in task.modules().items()},
               Path(out) / f"steps{dist.get_rank()}.pt")
    dist.destroy_process_group()


@pytest.mark.slow
def test_steps_trains_under_two_gloo_processes(tmp_path):
    """The STEPS task calls the DDP-wrapped SIE twice per forward (stage 1 on the sources, all
    stages on the target): DDP must accept it and both ranks must end identical."""
    out = tmp_path / "ddp_steps"
    _launch(out, "steps")
    r0 = torch.load(out / "steps0.pt", weights_only=True)
    r1 = torch.load(out / "steps1.pt", weights_only=True)
    initial = _fresh_sie_parameters()
    assert any(not torch.equal(v, initial[k]) for k, v in r0["sie"].items()), "the joint SIE did not train"
    for name, sd in r0.items():
        for k, v in sd.items():
            assert torch.equal(v, r1[name][k]), f"{name}.{k} differs across ranks"


def _fresh_sie_parameters() -> dict:
    from test_methods_config import tiny_cfg

    from stages.methods.depth.steps import STEPSTask
    from test_methods_tasks import _prior

    cfg = tiny_cfg(method="steps", sie_init="scratch")
    torch.manual_seed(0)
    return dict(STEPSTask(cfg, day_prior=_prior(cfg)).modules()["sie"].named_parameters())


if __name__ == "__main__":
    (_steps_worker if sys.argv[2:] == ["steps"] else _worker)(sys.argv[1])
