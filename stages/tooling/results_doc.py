"""docs/results.md's tables, rendered from the git-tracked metrics files, and the check that the
document still says what those files hold::

    .venv/bin/python -m stages.tooling.results_doc           # rewrite the files below
    .venv/bin/python -m stages.tooling.results_doc --check   # exit 1, naming what differs

Sources, all under ``metrics/``:

- ``synthnight.json`` and ``enhancement_synthnight.json``: written by the ``evaluate`` and
  ``baselines`` stages of ``make repro``;
- ``ablation/synthnight.json``: extracted by this module from the committed report of
  ``make ablations``, ``docs/ablation_results.md`` (Table I with every column, the paired
  differences and Table II). Markdown is its only source, so the extraction is the provenance;
- ``paper_steps.json``: the paper's Tables I and II (Zheng et al., ICRA 2023), for orientation.

``docs/results.md`` holds each table between ``<!-- results_doc:NAME -->`` and
``<!-- /results_doc:NAME -->``; :func:`render_blocks` writes them, so a re-run that changes a
metrics file makes ``--check`` (and tests/test_docs.py) fail until the document is regenerated.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stages.evaluation.tables_and_figures import markdown_table
from stages.io import read_json, write_text

REPO = Path(__file__).resolve().parents[2]
RESULTS_DOC = REPO / "docs" / "results.md"
README = REPO / "README.md"
ABLATION_REPORT = REPO / "docs" / "ablation_results.md"
METRICS = REPO / "metrics" / "synthnight.json"
ENHANCEMENT = REPO / "metrics" / "enhancement_synthnight.json"
ABLATION_METRICS = REPO / "metrics" / "ablation" / "synthnight.json"
PAPER = REPO / "metrics" / "paper_steps.json"

# Table I's rows in reading order: what each is, by the name the metrics files use.
TABLE1_ROWS = (
    ("day", "day prior (Monodepth2 trained on day frames)"),
    ("day_night_bn", "day prior with night BatchNorm statistics, no training"),
    ("oracle_day_views", "oracle: day prior on the matched day views"),
    ("oracle_md2", "oracle: Monodepth2's night recipe on the day views"),
    ("md2", "Monodepth2"),
    ("he", "HE + Monodepth2"),
    ("rnw", "RNW"),
    ("steps", "STEPS"),
)
PAPER_TABLE1 = {"md2": "Monodepth2", "rnw": "RNW", "steps": "STEPS"}  # rows the paper reports too
DIFFERENCES = (
    ("md2 - oracle_md2", "the night penalty"),
    ("day_night_bn - day", "BatchNorm statistics alone"),
    ("md2 - day_night_bn", "what the night steps add"),
    ("he - md2", "HE against Monodepth2"),
    ("steps - md2", "STEPS against Monodepth2"),
    ("rnw - md2", "RNW against Monodepth2"),
    ("steps - rnw", "STEPS against RNW"),
)
ENHANCERS = ("none", "he", "clahe", "mcie", "nlm", "nlm+clahe", "sie", "sie seed 1024", "sie seed 1", "sie seed 2")

_NUMBER = r"[+-]?\d+(?:\.\d+)?"
_INTERVAL = re.compile(rf"(?:({_NUMBER})\s*)?\[({_NUMBER}),\s*({_NUMBER})\]")
_MEAN_STD = re.compile(rf"^({_NUMBER})(?:\s*±\s*({_NUMBER}))?$")


def report_tables(text: str) -> dict[str, list[dict[str, str]]]:
    """The first markdown table under each ``## `` heading of a report, as rows of
    ``{header: cell}`` (cells stripped); headings without a table are left out."""
    tables: dict[str, list[dict[str, str]]] = {}
    heading = None
    header: list[str] | None = None
    for line in text.splitlines():
        if line.startswith("## "):
            heading, header = line[3:].strip(), None
            continue
        if heading is None or heading in tables and header is None:
            continue
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if header is None:
                header = cells
                tables[heading] = []
            elif not set("".join(cells)) <= set("-: "):
                tables[heading].append(dict(zip(header, cells)))
        elif header is not None:
            header = None  # the table ended; later tables under this heading are ignored
            heading = None
    return tables


def _table(tables: Mapping[str, list], prefix: str) -> list[dict[str, str]]:
    for heading, rows in tables.items():
        if heading.startswith(prefix):
            return rows
    raise ValueError(f"{ABLATION_REPORT.name}: no table under a heading starting {prefix!r}")


def _mean_std(cell: str) -> tuple[float, float | None]:
    match = _MEAN_STD.match(cell)
    if match is None:
        raise ValueError(f"{ABLATION_REPORT.name}: not 'mean ± std': {cell!r}")
    return float(match[1]), None if match[2] is None else float(match[2])


def _interval(cell: str) -> dict[str, float]:
    match = _INTERVAL.search(cell)
    if match is None:
        raise ValueError(f"{ABLATION_REPORT.name}: no '[low, high]' interval in {cell!r}")
    out = {"low": float(match[2]), "high": float(match[3])}
    if match[1] is not None:
        out = {"mean": float(match[1]), **out}
    return out


def extract_ablation_metrics(report: str) -> dict[str, Any]:
    """The numbers of a ``make ablations`` report (stages/evaluation/tables_and_figures.py's markdown) as a
    metrics file: ``night_test.dense.<method>`` (mean and sample std over seeds of AbsRel, SqRel,
    RMSE, RMSElog, a1), ``differences`` (paired bootstrap mean and 95% interval, the Student-t
    interval over the seeds) and ``table2`` (one entry per step, in order). Values are the
    report's, rounded to 3 decimals as it prints them."""
    tables = report_tables(report)
    columns = {"AbsRel": "abs_rel", "SqRel": "sq_rel", "RMSE": "rmse", "RMSElog": "rmse_log", "a1": "a1"}
    table1: dict[str, dict[str, float]] = {}
    for row in _table(tables, "Depth on night_test, dense GT"):
        entry: dict[str, float] = {}
        for header, key in columns.items():
            mean, std = _mean_std(row[header])
            entry[key] = mean
            if std is not None:
                entry[f"{key}_std"] = std
        table1[row["Method"]] = entry
    differences = {}
    for row in _table(tables, "Are the differences real?"):
        paired = _interval(row["mean [95% interval]"])
        t = _interval(row["t over the seeds [95%]"])
        differences[row["AbsRel difference"]] = {**paired, "t_low": t["low"], "t_high": t["high"]}
    table2 = []
    for row in _table(tables, "Ablation on night_test"):
        mean, std = _mean_std(row["AbsRel"])
        step: dict[str, Any] = {"step": row["Step"], "variant": row["Variant"], "abs_rel": mean, "abs_rel_std": std}
        if row["change to the row above [95% interval]"] != "-":
            change = _interval(row["change to the row above [95% interval]"])
            t = _interval(row["t over the seeds [95%]"])
            step.update(change=change["mean"], low=change["low"], high=change["high"], t_low=t["low"], t_high=t["high"])
        table2.append(step)
    return {"source": "docs/ablation_results.md", "night_test": {"dense": table1},
            "differences": differences, "table2": table2}


def _f(value: float, signed: bool = False) -> str:
    return f"{value:+.3f}" if signed else f"{value:.3f}"


def _interval_cell(low: float, high: float) -> str:
    return f"[{_f(low, True)}, {_f(high, True)}]"


def _verdict(entry: Mapping[str, float]) -> str:
    """``yes`` when both the paired bootstrap and the t interval exclude zero."""
    excludes = all(lo > 0 or hi < 0 for lo, hi in ((entry["low"], entry["high"]), (entry["t_low"], entry["t_high"])))
    return "yes" if excludes else "no"


def render_blocks(metrics: Mapping, enhancement: Mapping, ablation: Mapping, paper: Mapping) -> dict[str, str]:
    """Markdown for each generated block of docs/results.md, by block name."""
    dense = metrics["night_test"]["dense"]
    rows = []
    for name, label in TABLE1_ROWS:
        result = dense[name]
        paper_row = paper["table1"]["nuscenes"].get(PAPER_TABLE1.get(name, ""), {})
        rows.append([label, f"`{name}`", f"{_f(result['abs_rel'])} ± {_f(result['abs_rel_std'])}", _f(result["a1"]),
                     _f(paper_row["abs_rel"]) if paper_row else "-"])
    table1 = markdown_table(["Method", "name", "AbsRel (mean ± std, 3 seeds)", "a1", "paper, nuScenes-night AbsRel"], rows)

    rows = []
    for key, label in DIFFERENCES:
        entry = ablation["differences"][key]
        rows.append([key, label, _f(entry["mean"], True), _interval_cell(entry["low"], entry["high"]),
                     _interval_cell(entry["t_low"], entry["t_high"]), _verdict(entry)])
    differences = markdown_table(["AbsRel difference", "what it is", "mean", "paired bootstrap 95%",
                                  "t over the 3 seeds 95%", "both exclude 0"], rows)

    rows = []
    paper_ablation = paper["table2"]["nuscenes"]
    for step in ablation["table2"]:
        has_change = "change" in step
        rows.append([step["step"], f"`{step['variant']}`", f"{_f(step['abs_rel'])} ± {_f(step['abs_rel_std'])}",
                     _f(step["change"], True) if has_change else "-",
                     _interval_cell(step["low"], step["high"]) if has_change else "-",
                     _interval_cell(step["t_low"], step["t_high"]) if has_change else "-",
                     _verdict(step) if has_change else "-",
                     _f(paper_ablation[step["step"]]) if step["step"] in paper_ablation else "-"])
    table2 = markdown_table(["Step", "variant", "AbsRel", "change to the row above", "paired bootstrap 95%",
                             "t over the 3 seeds 95%", "both exclude 0", "paper, nuScenes"], rows)

    rows = []
    night = enhancement["night_test"]
    for name in ENHANCERS:
        result = night[name]
        rows.append([f"`{name}`", f"{result['psnr']:.2f}", _f(result["ssim"]), f"{result['dark_lift']:.2f}", _f(result["under"])])
    enhancement_table = markdown_table(["Enhancer", "PSNR (dB)", "SSIM", "dark lift (x)", "under-exposed share"], rows)
    blocks = {"table1": table1, "differences": differences, "table2": table2, "enhancement": enhancement_table}
    blocks.update(_readme_blocks(dense, night, ablation, paper))
    return blocks


def _readme_blocks(dense: Mapping, enhancement: Mapping, ablation: Mapping, paper: Mapping) -> dict[str, str]:
    """README's compact tables and the one-sentence findings, from the same numbers."""
    paper_nuscenes = paper["table1"]["nuscenes"]
    rows = []
    for name, label in TABLE1_ROWS:
        paper_row = paper_nuscenes.get(PAPER_TABLE1.get(name, ""), {})
        rows.append([label, f"{_f(dense[name]['abs_rel'])} ± {_f(dense[name]['abs_rel_std'])}",
                     _f(paper_row["abs_rel"]) if paper_row else "-"])
    table1 = markdown_table(["Method", "AbsRel", "paper, nuScenes-night"], rows)

    diffs = ablation["differences"]
    penalty = diffs["md2 - oracle_md2"]
    against_md2 = [diffs[f"{m} - md2"] for m in ("he", "rnw", "steps")]
    best_paired = max(-d["low"] for d in against_md2)
    best_t = max(-d["t_low"] for d in against_md2)
    gain = dense["day"]["abs_rel"] - dense["md2"]["abs_rel"]
    bn_share = (dense["day"]["abs_rel"] - dense["day_night_bn"]["abs_rel"]) / gain
    lifts = [enhancement[f"sie seed {s}"]["dark_lift"] for s in (1024, 1, 2)]
    findings = "\n".join([
        f"- **The night matters**: Monodepth2 scores {_f(dense['md2']['abs_rel'])} on night frames against "
        f"{_f(dense['oracle_md2']['abs_rel'])} for the same recipe on the matched day views, "
        f"{_f(penalty['mean'], True)} {_interval_cell(penalty['low'], penalty['high'])} (paired bootstrap).",
        f"- **No night method is better than Monodepth2 by more than {best_paired:.3f} AbsRel** (paired "
        f"bootstrap; {best_t:.3f} by the t interval over the seeds): HE, RNW and STEPS are within noise of it.",
        f"- **Most of what night training gains needs no training**: BatchNorm statistics re-estimated on "
        f"night frames (`day_night_bn`) give {bn_share:.0%} of Monodepth2's gain over the day prior.",
        f"- **The SIE enhances without helping depth**: it lifts the dark pixels {min(lifts):.1f} to "
        f"{max(lifts):.1f} times (HE {enhancement['he']['dark_lift']:.1f} times), and STEPS is no better "
        f"than Monodepth2.",
    ]) + "\n"

    rows, denoise = [], None
    paper_ablation = paper["table2"]["nuscenes"]
    for step in ablation["table2"]:
        change = (f"{_f(step['change'], True)} {_interval_cell(step['low'], step['high'])}" if "change" in step else "-")
        rows.append([step["step"], f"{_f(step['abs_rel'])} ± {_f(step['abs_rel_std'])}", change,
                     _f(paper_ablation[step["step"]]) if step["step"] in paper_ablation else "-"])
        if step["variant"] == "steps_denoise":
            denoise = step
    table2 = markdown_table(["Step", "AbsRel", "change to the row above [paired 95%]", "paper, nuScenes"], rows)
    others = [s for s in ablation["table2"] if "change" in s and s is not denoise]
    widest = max(max(abs(s["low"]), abs(s["high"])) for s in others)
    verdict = (f"Only the denoiser's step is a finding: it makes the depth worse by {_f(denoise['change'])} "
               f"{_interval_cell(denoise['low'], denoise['high'])}, excluded from zero by both intervals. "
               f"No other step has an effect larger than {widest:.3f} by its paired interval.\n")
    return {"readme_table1": table1, "readme_findings": findings, "readme_table2": table2, "readme_table2_finding": verdict}


def fill_blocks(text: str, blocks: Mapping[str, str], source: str) -> str:
    """``text`` with the body of every ``<!-- results_doc:NAME -->`` block replaced by
    ``blocks[NAME]``; a block without a rendering or without its closing marker is an error
    naming it and ``source``."""
    found = set(re.findall(r"<!-- results_doc:(\w+) -->", text))
    unknown = sorted(found - set(blocks))
    if unknown:
        raise ValueError(f"{source}: generated blocks {unknown} have no rendering (known: {sorted(blocks)})")
    for name in sorted(found):
        body = blocks[name]
        pattern = re.compile(rf"(<!-- results_doc:{name} -->\n).*?(<!-- /results_doc:{name} -->)", re.S)
        if pattern.search(text) is None:
            raise ValueError(f"{source}: block {name!r} has no closing <!-- /results_doc:{name} -->")
        text = pattern.sub(lambda m: m[1] + body + m[2], text)
    return text


def expected_files() -> dict[Path, str]:
    """What the ablation metrics file and docs/results.md must hold, from their sources."""
    ablation = extract_ablation_metrics(ABLATION_REPORT.read_text())
    blocks = render_blocks(read_json(METRICS), read_json(ENHANCEMENT), ablation, read_json(PAPER))
    return {ABLATION_METRICS: json.dumps(ablation, indent=2) + "\n",
            **{doc: fill_blocks(doc.read_text(), blocks, str(doc.relative_to(REPO))) for doc in (RESULTS_DOC, README)}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stages.tooling.results_doc", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a file differs from its sources")
    args = parser.parse_args(argv)
    try:
        expected = expected_files()
    except (ValueError, FileNotFoundError, KeyError) as err:
        print(f"results_doc: {err}", file=sys.stderr)
        return 1
    stale = [path for path, text in expected.items() if not path.is_file() or path.read_text() != text]
    if args.check:
        for path in stale:
            print(f"{path.relative_to(REPO)} differs from the metrics files: run python -m stages.tooling.results_doc",
                  file=sys.stderr)
        return 1 if stale else 0
    for path in stale:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, expected[path])
        print(f"wrote {path.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
