"""The display cells of the stage notebooks: each is one import and one call of a tested
function (stages/tooling/display.py, stages.tooling.display_run.show_run), and those functions
show what they are given or fail naming the missing file."""
import ast
import json

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

import cv2  # noqa: E402
from IPython.display import Image, Markdown  # noqa: E402

from stages.tooling import display, notebooks  # noqa: E402
from stages.tooling import display_run  # noqa: E402


@pytest.fixture
def shown(monkeypatch):
    """What the display functions hand to IPython's display(), in order."""
    objects = []
    monkeypatch.setattr(display, "display", objects.append)
    import IPython.display
    monkeypatch.setattr(IPython.display, "display", objects.append)
    return objects


def _display_cells():
    for spec in notebooks.SPECS:
        for show in spec.display:
            yield spec.stage, show.source()
    nb = notebooks.build_ablation_notebook()
    yield from (("ablation", "".join(c.source)) for c in nb.cells[3:])


def test_every_display_cell_is_one_import_and_one_call_of_that_function():
    cells = list(_display_cells())
    assert len(cells) >= 10
    for stage, source in cells:
        body = ast.parse(source).body
        assert len(body) == 2, f"{stage}: display cell is not import + call:\n{source}"
        imported, call = body
        assert isinstance(imported, ast.ImportFrom) and imported.module in (
            "stages.tooling.display", "stages.tooling.display_run"), f"{stage}:\n{source}"
        assert isinstance(call, ast.Expr) and isinstance(call.value, ast.Call)
        assert call.value.func.id == imported.names[0].name, f"{stage}:\n{source}"


def test_a_show_of_an_unknown_function_is_refused_by_name():
    with pytest.raises(ValueError, match="show_imagez"):
        notebooks.Show("show_imagez", "out_dir").source()


def test_image_markdown_and_folder_helpers_show_the_files(tmp_path, shown):
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((4, 6, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a.png"), np.full((4, 6, 3), 255, np.uint8))
    (tmp_path / "table.md").write_text("| a |\n|---|\n| 1 |\n")
    assert display.show_image(tmp_path, "a.png") is None
    display.show_markdown(str(tmp_path), "table.md")
    display.show_images_in(tmp_path.parent, tmp_path.name)
    assert [type(o) for o in shown] == [Image, Markdown, Image, Image]
    assert shown[1].data.startswith("| a |")
    assert shown[2].data == (tmp_path / "a.png").read_bytes()  # name order: a before b


@pytest.mark.parametrize("function", ["show_image", "show_markdown", "show_images_in"])
def test_a_missing_file_is_named(tmp_path, shown, function):
    with pytest.raises(FileNotFoundError, match="nothing to show: .*absent"):
        getattr(display, function)(tmp_path, "absent")
    assert shown == []


def test_show_run_prints_the_summary_and_draws_the_logged_groups(tmp_path, shown, capsys):
    (tmp_path / "summary.json").write_text(json.dumps({"steps": 3, "final_val": {"abs_rel": 0.2}}))
    curve = tmp_path / "dvclive" / "plots" / "metrics" / "train" / "G.tsv"
    curve.parent.mkdir(parents=True)
    curve.write_text("step\tG\n1\t0.5\n2\t0.4\n3\t0.3\n")
    display_run.show_run(tmp_path)
    assert json.loads(capsys.readouterr().out) == {"steps": 3, "final_val": {"abs_rel": 0.2}}
    assert len(shown) == 1  # train only: nothing was logged under val
    assert [ax.get_title() for ax in shown[0].axes] == ["train/G"]
    with pytest.raises(FileNotFoundError, match="summary.json"):
        display_run.show_run(tmp_path / "elsewhere")
