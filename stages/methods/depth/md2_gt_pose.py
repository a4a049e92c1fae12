"""``md2_gt_pose``, the photometric objective of ``md2`` with the true relative poses: one of the
two diagnostic bounds of the self-supervised depth objective, never a method (what each bound
says and how to run them: :mod:`stages.methods.depth.md2_gt_depth`).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch

from stages.methods.depth.md2 import Monodepth2Task
from stages.methods.registry import register


@register("md2_gt_pose")
class GTPoseBoundTask(Monodepth2Task):
    """md2's photometric objective with the true relative poses (see the module docstring)."""

    def relative_poses(self, target: torch.Tensor, sources: Sequence[torch.Tensor], ids: Sequence[int],
                       batch: Mapping[str, Any]) -> list[torch.Tensor]:
        """``batch["pose_gt"]`` (B, F, 4, 4) ``T_target_to_source`` of frames 1.. (frame 0 is the
        target), in the order of ``ids``."""
        if "pose_gt" not in batch:
            raise ValueError("method md2_gt_pose needs a dataset with poses (poses.txt per sequence)")
        pose_gt = batch["pose_gt"].to(target)
        return [pose_gt[:, k + 1] for k in range(len(ids))]
