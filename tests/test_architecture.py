"""The package's layering (stages/tooling/architecture.py): no import goes up a layer, and the command
prints the layers, the upward edges (none), the stage table and the method table."""
from __future__ import annotations

from pathlib import Path

from stages.tooling import architecture
from stages.tooling.architecture import Edge, layer_of, upward_edges


def test_no_package_imports_one_above_it():
    up = upward_edges()
    assert not up, "upward imports:\n" + "\n".join(f"{e.file}:{e.line}: {e.importer} -> {e.imported}" for e in up)


def test_an_upward_edge_is_caught():
    # datasets (layer 1) importing the evaluation package (layer 3), as before stages/imaging.py
    fake = Edge("stages.datasets.triplets", "stages.evaluation.metrics", Path("stages/datasets/triplets.py"), 40)
    down = Edge("stages.methods.depth.steps", "stages.enhance.sie", Path("stages/methods/depth/steps.py"), 1)
    assert upward_edges([fake, down]) == [fake]
    assert layer_of("stages.imaging") == 0 and layer_of("stages.dag.train") == architecture.TOP


def test_the_command_prints_no_upward_edge_and_the_tables(capsys):
    assert architecture.main([]) == 0
    out = capsys.readouterr().out
    assert "upward edges: 0 (none)" in out
    for stage in ("generate", "train_day", "pretrain_sie", "train_night", "evaluate", "report"):
        assert f"\n  {stage} " in out
    for method in ("md2", "rnw", "steps", "sie_md2", "sie", "denoiser"):
        assert f"\n  {method} " in out
