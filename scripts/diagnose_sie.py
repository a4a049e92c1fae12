"""How an SIE checkpoint behaves with BatchNorm's running statistics (eval mode, what inference
and, before 2026-12-17, the SIE's validation used) against each batch's own statistics (what
training uses).

    .venv/bin/python scripts/diagnose_sie.py artifacts/pretrain_sie/seed2 data/synthnight
    .venv/bin/python scripts/diagnose_sie.py artifacts/train_night/steps/seed2 data/synthnight --checkpoint best

For ``best.pt`` and ``last.pt`` of the run (or the one named): the three-stage SIE loss
(fidelity + smoothness, as trained) in both modes on frames of night_train and night_val, and on
night_test the stage-1 illumination (the inference path) in both modes: their means and the mean
absolute difference, the enhanced frames' brightness, and the open share of Phi_E's first ReLU
(section 26).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from stages.datasets.triplets import TripletDataset  # noqa: E402
from stages.enhance.sie import batch_statistics, enhance, sie_loss_from_config  # noqa: E402
from stages.methods.upstream_checkpoints import checkpoint_config, load_sie, without_weight_files  # noqa: E402
from stages.training import load_checkpoint  # noqa: E402


def frames(data_dir: str, split: str, height: int, width: int, count: int, batch: int) -> list[torch.Tensor]:
    """``count`` grayscale frames spread over the split, in batches of ``batch``: (B, 1, H, W)."""
    ds = TripletDataset(data_dir, split, frame_ids=(0,), height=height, width=width)
    idx = torch.linspace(0, len(ds) - 1, min(count, len(ds))).round().long().tolist()
    return [torch.stack([ds[i]["gray"][0] for i in idx[k:k + batch]]) for k in range(0, len(idx), batch)]


@torch.no_grad()
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a stage output folder with checkpoints/ (pretrain_sie or a STEPS run)")
    parser.add_argument("data_dir")
    parser.add_argument("--checkpoint", choices=("best", "last"), action="append",
                        help="default: both")
    parser.add_argument("--frames", type=int, default=48, help="frames per split")
    parser.add_argument("--batch", type=int, default=8)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for kind in args.checkpoint or ["best", "last"]:
        path = Path(args.run) / "checkpoints" / f"{kind}.pt"
        state = load_checkpoint(path)
        # the config the checkpoint stores: a pretrain_sie run, or a STEPS-family night run's
        # joint SIE (the "sie" module of its checkpoint)
        cfg = without_weight_files(checkpoint_config(state, path))
        sie, step = load_sie(path, cfg, state), state.get("step")
        h, w = cfg.data.height, cfg.data.width
        print(f"{path} (step {step})")
        for split in ("night_train", "night_val"):
            batches = frames(args.data_dir, split, h, w, args.frames, args.batch)  # read once, both modes
            for mode in ("eval", "batch"):
                sums = torch.zeros(3)
                for gray in batches:
                    if mode == "eval":
                        sie.eval()
                        out = sie(gray)
                    else:
                        with batch_statistics(sie):
                            out = sie(gray)
                    losses = sie_loss_from_config(out, cfg.sie)
                    sums += torch.tensor([float(losses[k]) for k in ("loss", "fidelity", "smooth")])
                loss, fidelity, smooth = (sums / len(batches)).tolist()
                print(f"  {split:<11} {mode:<5} statistics: SIE loss {loss:.3f} (fidelity {fidelity:.3f}, "
                      f"smoothness {smooth:.3f})")
        gray = torch.cat(frames(args.data_dir, "night_test", h, w, args.batch, args.batch))
        sie.eval()
        x_eval = sie.estimate_illumination(gray)
        with batch_statistics(sie):
            x_batch = sie.estimate_illumination(gray)
        print(f"  night_test stage-1 illumination: eval {x_eval.mean():.3f}, batch {x_batch.mean():.3f}, "
              f"mean |difference| {(x_eval - x_batch).abs().mean():.3f}; enhanced mean eval "
              f"{enhance(gray, x_eval).mean():.3f}, batch {enhance(gray, x_batch).mean():.3f}")
        print(f"  night_test: Phi_E's first ReLU open on {float(sie.illumination_net.active_share(gray)):.1%} "
              f"of the pixels (active_share; near 0 = dead, x = I + const: docs/findings.md#the-sie)")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
