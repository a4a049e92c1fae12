"""scripts/diagnose_depth.py: the per-region breakdown of the objective (scale 0's per-pixel
minimum error and the GT regions it is summed over)."""
import pytest
import torch
import torch.nn.functional as F

from fixtures_scripts import load_script
from stages.depth.geometry import warp
from stages.depth.nets import depth_to_disp


@pytest.fixture(scope="module")
def script():
    return load_script("diagnose_depth")


def test_regions_partition_the_pixels_at_the_cap(script):
    gt = torch.tensor([[0.0, 3.0, 7.0, 15.0], [30.0, 39.9, 40.0, 120.0]])
    regions = script.objective_regions(gt, cap_m=40.0)
    assert list(regions) == list(script.OBJECTIVE_REGIONS)
    counts = torch.stack(list(regions.values())).sum(dim=0)
    assert torch.equal(counts, torch.ones_like(counts, dtype=torch.long)), "every pixel in exactly one region"
    assert regions["sky"][0, 0] and regions["GT 0-5 m"][0, 1] and regions["GT 20-40 m"][1, 1]
    assert regions["beyond cap"][1, 2] and regions["beyond cap"][1, 3]
    # a lower cap folds the far bins into "beyond cap"
    low = script.objective_regions(gt, cap_m=10.0)
    assert list(low) == list(script.OBJECTIVE_REGIONS)
    assert low["GT 10-20 m"].sum() == 0 and low["GT 5-10 m"].sum() == 1 and low["beyond cap"].sum() == 5


def test_the_true_depth_wins_the_scale0_minimum(script):
    torch.manual_seed(0)
    h, w = 32, 48
    K = torch.tensor([[40.0, 0.0, w / 2], [0.0, 40.0, h / 2], [0.0, 0.0, 1.0]])
    source = F.interpolate(torch.rand(1, 3, h // 4, w // 4), size=(h, w), mode="bilinear", align_corners=False)
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 0.4  # the source camera 0.4 m to the side
    depth = torch.full((1, 1, h, w), 8.0)
    target = warp(source, depth, T, K)[0]  # the view the true depth and pose explain exactly
    errors = {}
    for factor in (1.0, 0.5, 2.0):
        disp = depth_to_disp(depth * factor)
        errors[factor] = script.scale0_min_error(target, [source, source], disp, [T, T], K)
    assert errors[1.0].shape == (h, w)
    inner = (slice(4, -4), slice(8, -8))  # away from the border samples
    assert errors[1.0][inner].mean() < 0.02
    assert errors[1.0][inner].mean() < 0.5 * errors[0.5][inner].mean()
    assert errors[1.0][inner].mean() < 0.5 * errors[2.0][inner].mean()
    # the identity term caps every pixel at the un-warped error (Monodepth2's automask)
    from stages.depth.losses import photometric_error
    assert torch.all(errors[2.0] <= photometric_error(source, target)[0, 0] + 1e-6)
