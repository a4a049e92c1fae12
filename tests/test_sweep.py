"""The sweep driver (stages/tooling/sweep.py): DVC's grid syntax expanded into points, each run
as `dvc exp run --temp`, a failed point named and the rest not started. The real run on the
smoke DAG is tests/test_dvc_pipeline.py::test_documented_sweep_commands."""
import os
import stat

import pytest

from stages.tooling import sweep


def test_comma_values_make_one_point_each_and_several_keys_their_product():
    assert sweep.expand(["train_night.steps.mask=mh,none"]) == [["train_night.steps.mask=mh"], ["train_night.steps.mask=none"]]
    assert sweep.expand(["a.b=1,2", "c=x,y"]) == [["a.b=1", "c=x"], ["a.b=1", "c=y"], ["a.b=2", "c=x"], ["a.b=2", "c=y"]]


def test_a_list_value_is_one_point_and_prefixes_are_kept():
    assert sweep.expand(["seeds=[1024,1]"]) == [["seeds=[1024,1]"]]
    assert sweep.expand(["+train_night.steps.loss.sie_weight=0.1,0.3"]) == [
        ["+train_night.steps.loss.sie_weight=0.1"], ["+train_night.steps.loss.sie_weight=0.3"]]
    assert sweep.expand(["other.yaml:a=1,2"]) == [["other.yaml:a=1"], ["other.yaml:a=2"]]


@pytest.mark.parametrize("values, named", [([], "no -S values"), (["train_night.steps.mask"], "'train_night.steps.mask'"),
                                           (["seeds=[1024,1"], "'seeds=[1024,1'")])
def test_bad_values_are_refused_by_name(values, named):
    with pytest.raises(sweep.SweepError, match="-S|no -S") as info:
        sweep.expand(values)
    assert named in str(info.value)


def _fake_dvc(tmp_path, fail_on: str = "") -> tuple[str, str]:
    """A `dvc` that appends its arguments to a file and fails when they contain ``fail_on``."""
    calls = tmp_path / "calls.txt"
    script = tmp_path / "dvc"
    script.write_text(f'#!/bin/sh\necho "$*" >> {calls}\n' +
                      (f'case "$*" in *"{fail_on}"*) exit 3;; esac\n' if fail_on else "") + "exit 0\n")
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return str(script), str(calls)


def test_each_point_runs_as_a_temp_experiment_then_the_table(tmp_path, monkeypatch, capsys):
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    dvc, calls = _fake_dvc(tmp_path)
    monkeypatch.setattr(sweep, "dvc_executable", lambda: dvc)
    monkeypatch.chdir(tmp_path)
    assert sweep.main(["-S", "a=1,2", "-S", "b=x"]) == 0
    assert open(calls).read().splitlines() == [
        "exp run --temp -S a=1 -S b=x", "exp run --temp -S a=2 -S b=x", " ".join(sweep.SHOW)]
    assert "[2/2] dvc exp run --temp -S a=2 -S b=x" in capsys.readouterr().out


def test_a_failed_point_stops_the_sweep_and_is_named(tmp_path, monkeypatch, capsys):
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    dvc, calls = _fake_dvc(tmp_path, fail_on="a=2")
    monkeypatch.setattr(sweep, "dvc_executable", lambda: dvc)
    monkeypatch.chdir(tmp_path)
    assert sweep.main(["-S", "a=1,2,3"]) == 3
    assert open(calls).read().splitlines() == ["exp run --temp -S a=1", "exp run --temp -S a=2"]
    assert "point 2/3 (a=2) failed with exit code 3; 1 finished before it" in capsys.readouterr().err


def test_dry_run_runs_nothing_and_a_folder_without_dvc_yaml_is_refused(tmp_path, monkeypatch, capsys):
    dvc, calls = _fake_dvc(tmp_path)
    monkeypatch.setattr(sweep, "dvc_executable", lambda: dvc)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        sweep.main(["-S", "a=1"])
    assert "no dvc.yaml in" in capsys.readouterr().err
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    assert sweep.main(["-S", "a=1,2", "--dry-run"]) == 0
    assert not os.path.exists(calls)
    assert "[2/2] dvc exp run --temp -S a=2" in capsys.readouterr().out
