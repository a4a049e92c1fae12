"""bench/bench_train.py's --before and bench/bench_before_after.py, on tiny sizes: they run and
print the lines their readers rely on (the figures themselves are for `make bench`, never asserted)."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

import bench_before_after  # noqa: E402
import bench_train  # noqa: E402

# the matmul baseline at 64^2 too: the bf16 test forces the emulated path on CPUs without native
# bf16, where a 2048^2 bf16 matmul takes minutes, so no test's cost depends on the instruction set
TINY = ["--threads", "1", "--steps", "1", "--warmup", "0", "--batch", "1", "--height", "64", "--width", "64",
        "--matmul-size", "64"]


def test_before_times_the_pre_batching_objective_beside_the_batched_one(capsys):
    assert bench_train.main([*TINY, "--variants", "md2", "--no-flops", "--before",
                             "--set", "loss.photometric_resolution=full"]) == 0
    out = capsys.readouterr().out
    assert "measured md2:" in out and "measured md2 (before):" in out
    # bench_before_after.py reads these lines (its own, and an earlier commit's without the GFLOP)
    assert bench_before_after.MEASURED.search(out).group(1) == "md2"
    assert bench_before_after.MEASURED.search("  measured steps: 980 ms/step\n").groups() == ("steps", "980", None)


def test_amp_pair_times_each_variant_again_in_bf16_autocast(capsys, monkeypatch):
    from stages.depth import fused_inference

    # the bf16 path on any CPU (emulated where it lacks bf16: slow, but it runs)
    monkeypatch.setattr(bench_train, "bf16_supported", lambda: True)
    monkeypatch.setattr(fused_inference, "bf16_supported", lambda: True)
    assert bench_train.main([*TINY, "--variants", "md2", "--amp-pair"]) == 0
    out = capsys.readouterr().out
    assert "measured md2:" in out and "measured md2 (amp):" in out
    assert "; bf16 " in out  # the bf16 matmul baseline beside the fp32 one
    assert "md2 (amp): " in out and "x the fp32 step of this run" in out and "of this run's bf16 matmul" in out
    # without a FLOP count there is no share to print
    assert bench_train.main([*TINY, "--variants", "md2", "--no-flops", "--amp-pair"]) == 0
    out = capsys.readouterr().out
    assert "x the fp32 step of this run" in out and "bf16 matmul (" not in out
    # without native bf16 the pair is skipped, said so, and the fp32 rows still come
    monkeypatch.setattr(bench_train, "bf16_supported", lambda: False)
    assert bench_train.main([*TINY, "--variants", "md2", "--no-flops", "--amp-pair"]) == 0
    out = capsys.readouterr().out
    assert "--amp-pair skipped" in out and "measured md2:" in out and "(amp)" not in out


def test_compile_pair_trains_every_bound_network_compiled(capsys, monkeypatch):
    import torch

    compiled = []

    def fake_compile(module, **options):  # no C++ compiler needed: record, keep the module eager
        compiled.append((type(module).__name__, options))
        return module

    monkeypatch.setattr(torch, "compile", fake_compile)
    assert bench_train.main([*TINY, "--variants", "md2", "--no-flops", "--compile-pair"]) == 0
    out = capsys.readouterr().out
    assert "measured md2:" in out and "measured md2 (compiled):" in out and "first step" in out
    assert "md2 (compiled): " in out and "x the eager step of this run" in out
    # the compiled run, and only it, wrapped the depth and the pose net the engine binds
    assert sorted(name for name, _ in compiled) == ["DepthNet", "PoseNet"]
    assert all(o == {"dynamic": False, "options": {"layout_optimization": False}} for _, o in compiled)


def test_before_refuses_a_loss_the_pre_batching_code_never_had(capsys):
    # the default profile's per-scale loss has no pre-batching version: refused before any timing
    with pytest.raises(SystemExit):
        bench_train.main([*TINY, "--variants", "md2", "--no-flops", "--before"])
    err = capsys.readouterr().err
    assert "loss.photometric_resolution" in err and "per_scale_sfm" in err
    assert bench_train.pre_batching_mismatch("full", 1, False) is None
    assert "mask_out_of_view" in bench_train.pre_batching_mismatch("full", 1, True)


def test_before_after_alternates_the_arms_and_divides_by_the_ref(capsys, monkeypatch):
    """The processes replaced by fixed figures (each real one takes seconds): the arms run round by
    round in their order, and the table's speed-ups are the ref's median over each arm's."""
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    figures = {"ref": 300.0, "now": 150.0, "now, full loss": 200.0}
    calls = []

    def fake_arm(tree, args, extra):
        arm = "ref" if tree != bench_before_after.ROOT else (
            "now, full loss" if "loss.photometric_resolution=full" in extra else "now")
        assert (tree / "bench" / "bench_train.py").is_file() and (tree / args.profile).is_file()
        assert ("sie.train_frames=all" in extra) == (arm != "ref")  # --set reaches the now arms only
        calls.append(arm)
        return {"md2": (figures[arm] + len(calls), 2.0 if arm != "ref" else None)}  # the ref prints no FLOP

    monkeypatch.setattr(bench_before_after, "run_arm", fake_arm)
    monkeypatch.setattr(bench_before_after, "matmul_gflops", lambda: 100.0)
    assert bench_before_after.main(["--ref", head, "--rounds", "2", "--variants", "md2", "--threads", "1",
                                    "--set", "sie.train_frames=all"]) == 0
    assert calls == ["ref", "now", "now, full loss"] * 2
    out = capsys.readouterr().out
    rows = {line[:16].strip(): line.split() for line in out[out.index("arm "):].splitlines()[1:]}
    assert set(rows) == set(figures)
    # ref 301/304 ms -> median 302.5; now 152/155 -> 153.5; the full-loss arm's FLOP count stands for the ref's
    assert rows["now"][-1] == f"{302.5 / 153.5:.2f}x" and rows["ref"][-1] == "1.00x"
    assert rows["ref"][-4] == "2.00" and rows["ref"][-2] == f"{2.0 / 0.3025 / 100:.3f}"  # GFLOP/step, share of matmul


def test_before_after_names_a_commit_it_cannot_unpack():
    with pytest.raises(SystemExit, match="no-such-commit"):
        bench_before_after.main(["--ref", "no-such-commit", "--rounds", "1", "--threads", "1"])


def test_bench_validation_times_each_part_and_checks_the_encoder_only_statistics(tmp_path, capsys):
    import yaml

    import bench_validation
    from fixtures_tiny import make_tiny_dataset
    from stages.tooling import profiles

    data = make_tiny_dataset(tmp_path / "data")
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(profiles.render("smoke")))
    assert bench_validation.main(["--variant", "md2", "--data", str(data), "--params", str(params), "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    for part in ("read val set", "precise BN, whole net", "precise BN, encoder", "predict + metrics"):
        assert f"  {part} " in out and "ms per validation" in out
    assert "fp32 matmul" in out and "bit-identical to the whole net's: True" in out
    with pytest.raises(SystemExit):  # an SIE method needs a pretrained SIE: refused, named
        bench_validation.main(["--variant", "steps", "--data", str(data), "--params", str(params)])
    assert "--variant steps" in capsys.readouterr().err


def test_generate_bench_measures_render_rates_in_the_pinned_processes_code():
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_generate.py"), "--profile", "smoke",
                           "--frames", "1", "--skip-run"], capture_output=True, text=True, check=True, cwd=ROOT)
    assert "dispatch pinned" in done.stdout and "night + matched day" in done.stdout
