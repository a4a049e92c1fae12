"""scripts/diagnose_depth.py: the per-region breakdown of the objective (scale 0's per-pixel
minimum error and the GT regions it is summed over)."""
import pytest
import torch
import torch.nn.functional as F

from fixtures_scripts import load_script
from stages.depth.geometry import warp
from stages.depth.losses import photometric_error
from stages.depth.nets import depth_to_disp
from stages.methods.depth.md2 import multiscale_photometric_loss


@pytest.fixture(scope="module")
def script():
    return load_script("diagnose_depth")


@pytest.mark.parametrize("cap_m, bins", [(40.0, ["GT 0-5 m", "GT 5-10 m", "GT 10-20 m", "GT 20-40 m"]),
                                         (10.0, ["GT 0-5 m", "GT 5-10 m"]),
                                         (60.0, ["GT 0-5 m", "GT 5-10 m", "GT 10-20 m", "GT 20-40 m", "GT 40-60 m"])])
def test_regions_partition_the_pixels_at_any_cap(script, cap_m, bins):
    gt = torch.tensor([[0.0, 3.0, 7.0, 15.0, 30.0], [39.9, 40.0, 55.0, 60.0, 120.0]])
    regions = script.objective_regions(gt, cap_m=cap_m)
    assert list(regions) == script.objective_region_names(cap_m) == [*bins, "beyond cap", "sky"]
    counts = torch.stack(list(regions.values())).sum(dim=0)
    assert torch.equal(counts, torch.ones_like(counts, dtype=torch.long)), "every pixel in exactly one region"
    assert regions["sky"][0, 0] and regions["GT 0-5 m"][0, 1]
    assert int(regions["beyond cap"].sum()) == int((gt >= cap_m).sum())
    counted = sum(int(regions[b].sum()) for b in bins)
    assert counted == int(((gt > 0) & (gt < cap_m)).sum()), "the bins hold exactly the pixels AbsRel counts"


def _scene(h=32, w=48):
    """A smooth random source texture at 8 m and two side-shifted views: (target, sources,
    poses, depth, K), the target explained exactly by the first source at the true depth."""
    torch.manual_seed(0)
    K = torch.tensor([[40.0, 0.0, w / 2], [0.0, 40.0, h / 2], [0.0, 0.0, 1.0]])
    depth = torch.full((1, 1, h, w), 8.0)
    sources, poses = [], []
    for shift in (0.4, -0.6):  # two different poses, so a source paired with the wrong one is seen
        src = F.interpolate(torch.rand(1, 3, h // 4, w // 4), size=(h, w), mode="bilinear", align_corners=False)
        T = torch.eye(4)[None].clone()
        T[0, 0, 3] = shift
        sources.append(src)
        poses.append(T)
    target = warp(sources[0], depth, poses[0], K)[0]
    sources[1] = warp(target, depth, torch.linalg.inv(poses[1]), K)[0]  # the second source sees the same scene
    return target, sources, poses, depth, K


def test_the_true_depth_wins_the_scale0_minimum(script):
    target, sources, poses, depth, K = _scene()
    errors = {f: script.scale0_min_error(target, sources, depth_to_disp(depth * f), poses, K) for f in (1.0, 0.5, 2.0)}
    assert errors[1.0].shape == target.shape[-2:]
    inner = (slice(4, -4), slice(10, -10))  # away from the border samples
    assert errors[1.0][inner].mean() < 0.02
    assert errors[1.0][inner].mean() < 0.5 * errors[0.5][inner].mean()
    assert errors[1.0][inner].mean() < 0.5 * errors[2.0][inner].mean()
    # pairing the sources with each other's poses loses the minimum
    swapped = script.scale0_min_error(target, sources, depth_to_disp(depth), poses[::-1], K)
    assert errors[1.0][inner].mean() < 0.5 * swapped[inner].mean()


def test_the_identity_terms_cap_the_minimum_as_in_training(script):
    target, sources, poses, depth, K = _scene()
    disp = depth_to_disp(depth * 0.5)  # far off: the un-warped frames win many pixels
    err = script.scale0_min_error(target, sources, disp, poses, K)
    identity = torch.cat([photometric_error(s, target) for s in sources], dim=1).min(dim=1).values[0]
    assert torch.all(err <= identity + 1e-5 + 1e-7)
    assert (err > identity).any(), "the tie offset is applied to the identity terms"
    # the mean of the map is the training objective at one scale, full resolution, no smoothness
    loss = multiscale_photometric_loss(target, sources, [disp], poses, K[None], smoothness=0.0, resolution="full")
    assert float(err.mean()) == pytest.approx(float(loss["photometric"]), rel=1e-5)


def _smoke_day_run(tmp_path, name: str = "day", **overrides):
    """The smoke dataset and params in ``tmp_path``, and a smoke train_day run (seed 3) with
    ``overrides`` of its section: (data, params, run folder)."""
    import yaml

    from stages.dag.generate import run as generate, smoke_config
    from stages.dag.train import run as train
    from stages.tooling import pipeline, profiles

    data, params = tmp_path / "data", tmp_path / "params.yaml"
    if not data.exists():
        generate(smoke_config(), data, tmp_path / "fig")
        params.write_text(yaml.safe_dump(profiles.render("smoke")))
    run = tmp_path / name
    train(pipeline.load_stage_config("train_day", params, overrides, seed=3), data, run, progress=False)
    return data, params, run


def test_night_statistics_scores_a_day_prior_with_its_own_and_with_night_statistics(script, tmp_path, capsys):
    import json

    from stages.datasets.schema import DatasetReader
    from stages.evaluation.scoring import split_entries

    data, params, day = _smoke_day_run(tmp_path)
    # a stand-in for a night run's score folder: the same images, AbsRel 0.25 everywhere
    rows = [{"seq": s, "frame": f, "abs_rel": 0.25} for s, f in split_entries(DatasetReader(data), "night_test")]
    (tmp_path / "scores").mkdir()
    (tmp_path / "scores" / "per_image.json").write_text(json.dumps({"night_test": {"dense": rows}}))
    args = [str(day), str(data), "--split", "night_test", "--params", str(params)]
    assert script.main(["night_statistics", *args, "--compare", str(tmp_path / "scores")]) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    own, night = (float(v) for v in first.split("own statistics ")[1].split(", statistics of night_train "))
    assert own != night  # the night frames' statistics change the prediction
    assert f"{len(rows)} frames of night_test" in out and "night statistics - own: " in out
    assert f"AbsRel 0.250; minus the day priors with night statistics: {0.25 - night:+.3f}" in out
    with pytest.raises(SystemExit, match="2 score folders for 1 day priors"):
        script.main(["night_statistics", *args, "--compare", str(tmp_path / "scores"), str(tmp_path / "scores")])


def test_features_shows_what_the_feature_net_learned(script, tmp_path, capsys):
    data, _, run = _smoke_day_run(tmp_path, "fm", loss={"feature_metric": 0.01})
    figure = tmp_path / "features.png"
    assert script.main(["features", str(run), str(data), "--out", str(figure)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "by texture quarter of the frame (flattest first)" in lines[0]
    table = [line.split() for line in lines[2:6]]
    assert [row[0] for row in table] == ["0", "1", "2", "3"]
    image_means = [float(row[1]) for row in table]
    assert image_means == sorted(image_means) and all(float(row[2]) > 0 for row in table)
    assert figure.is_file() and figure.stat().st_size > 0
    # the objective with the feature-metric term of the same feature net, for the GT and the run
    assert script.main(["objective", str(run), str(data), "--stride", "8", "--features", str(run)]) == 0
    out = capsys.readouterr().out
    assert "feature-metric term with the true poses" in out
    terms = [line for line in out.splitlines() if line.startswith("feature_metric ")]
    assert len(terms) == 2 and all(float(t.split()[-1]) > 0 for t in terms)
    _, _, plain = _smoke_day_run(tmp_path, "plain")
    with pytest.raises(SystemExit, match="no feature net"):
        script.main(["features", str(plain), str(data)])
