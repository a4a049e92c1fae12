"""``md2_gt_depth``, one of the two diagnostic bounds of the self-supervised depth objective
(the other: :mod:`stages.methods.depth.md2_gt_pose`): never methods, never in a table of
methods (docs/findings.md#the-day-prior-and-its-bounds).

Both are Monodepth2 (:class:`~stages.methods.depth.md2.Monodepth2Task`) with one of its
self-supervised parts replaced by the ground truth, so that a run says which part limits the
day prior:

* ``md2_gt_depth`` ("supervised upper bound"): the same depth net trained on the GT depth, a
  metric log-L1 loss at every output scale (each upsampled to the training size), no pose net
  and no photometric loss. How far the net, resolution and step budget can go.
* ``md2_gt_pose``: the photometric objective of ``md2`` exactly, with the pose net's output
  replaced by the true relative poses (``batch["pose_gt"]``, metres). Whether the pose net is the
  limit. The poses are metric, so start the depth net near the scene's scale
  (``model.init_depth`` about 13.6 m on SynthNight) rather than the pose net's 1.5 m.

Run them like the day prior (``train_day``'s section, any override), e.g.::

    .venv/bin/python -m stages.tooling.pipeline train_day --seed 1024 --set method=md2_gt_depth \\
        --path data_dir=data/synthnight --path out_dir=/tmp/bounds/gt_depth

Both need a dataset with dense GT depth and poses (SynthNight has them). The checkpoints are
ordinary md2 checkpoints: ``scripts/diagnose_depth.py errors`` and :func:`load_predictor` read
them, and ``train_day --set method=md2_gt_pose --set init=day --path day_checkpoint=...``
continues one on the day frames with the photometric objective and the true poses (how
docs/findings.md#the-day-prior-and-its-bounds tested whether that objective keeps a good depth).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F

from stages.config import ConfigError
from stages.depth.nets import disp_to_depth
from stages.methods.depth.md2 import Monodepth2Task
from stages.methods.registry import register

#: GT depths used by the supervised bound, metres: SynthNight's evaluation cap (40 m) and the
#: smallest depth the renderer writes for a surface; 0 marks pixels without GT.
GT_DEPTH_RANGE_M = (0.5, 40.0)


def log_depth_l1(disps: Sequence[torch.Tensor], gt: torch.Tensor, min_depth: float, max_depth: float,
                 gt_range_m: tuple[float, float] = GT_DEPTH_RANGE_M) -> torch.Tensor:
    """Mean over scales of |log depth - log GT| on the pixels with GT inside ``gt_range_m``.

    Args:
        disps: S sigmoid disparities (B, 1, H/2^s, W/2^s) in [0, 1]; each is upsampled
            bilinearly to the size of ``gt`` before it is turned into depth.
        gt: (B, 1, H, W) GT depth, metres (0 = unknown).
        min_depth, max_depth: the net's disparity-to-depth range, metres.

    Returns:
        scalar loss (log metres).

    Raises:
        ValueError: no pixel has GT in range (nothing to learn from).
    """
    lo, hi = gt_range_m
    valid = (gt > lo) & (gt < hi)
    if not bool(valid.any()):
        raise ValueError(f"log_depth_l1: no GT depth in ({lo}, {hi}) m in this batch")
    log_gt = gt.clamp(min=lo).log()
    terms = []
    for disp in disps:
        up = F.interpolate(disp, size=gt.shape[-2:], mode="bilinear", align_corners=False)
        terms.append((disp_to_depth(up, min_depth, max_depth).log() - log_gt).abs()[valid].mean())
    return torch.stack(terms).mean()


@register("md2_gt_depth")
class GTDepthBoundTask(Monodepth2Task):
    """The supervised upper bound of the md2 depth net (see the module docstring)."""

    #: training batches carry ``depth_gt`` (stages.dag.train reads this)
    trains_on_gt = True

    @classmethod
    def validate_config(cls, cfg, section: str) -> None:
        """md2's checks, and no feature-metric term (this loss has no photometric part to add it to)."""
        super().validate_config(cfg, section)
        if cfg.loss.feature_metric > 0:
            raise ConfigError(f"{section}.loss.feature_metric: method 'md2_gt_depth' is trained on the GT depth "
                              "alone; the feature-metric term applies to the photometric objective (set it to 0)")

    def depth_loss(self, prep: Mapping[str, Any], batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """log-L1 to ``batch["depth_gt"]`` ((B, 1, H0, W0) metres, nearest-resized to the frames)."""
        target = prep["frames"][:, 0]
        disps = self.nets["depth"](target)[: self.cfg.model.num_scales]
        gt = F.interpolate(batch["depth_gt"].to(target), size=target.shape[-2:], mode="nearest")
        loss = log_depth_l1(disps, gt, self.cfg.model.min_depth, self.cfg.model.max_depth)
        return {"loss": loss, "log_l1": loss.detach(), "disps": disps}  # type: ignore[dict-item]
