"""The documentation: no development narration in any tracked file, every reference between
files resolves, and docs/results.md and README.md state what the metrics files hold."""
import copy
import functools
import re
import subprocess
from pathlib import Path

import pytest

from stages.io import read_json
from stages.tooling import results_doc

ROOT = Path(__file__).resolve().parent.parent

# How the project was developed is no part of it. Dates and commits name a run, a target is stated
# as its value, an upstream issue is written owner/repo#N. The datasets' own words stay: RobotCar's
# recording sessions (`<session>/`, `day_session: 2014-12-09-...`) carry no number after the word.
DEVELOPMENT_WORDS = re.compile(
    r"\bsessions?[ _]*\d+"           # the word, a blank or underscore, a number; any case
    r"|\bissues?[ _#]*\d+"           # the same, or with a '#'
    r"|\bstops? \d+"
    r"|\bissue's\b|\b(?:results|code) issue\b",
    re.IGNORECASE)
# The words the check must catch, spelt in two parts so that this file does not hold them.
SESSION, ISSUE, STOP = "sess" "ion", "iss" "ue", "st" "op"
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".toml", ".txt", ".cfg", ".cff", ".ipynb", ".lock", ".json", ""}


def tracked_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / p for p in out if (ROOT / p).is_file()]


def text_files() -> list[Path]:
    files = []
    for path in tracked_files():
        if path.suffix not in TEXT_SUFFIXES:
            continue
        try:
            path.read_text()
        except UnicodeDecodeError:
            continue
        files.append(path)
    return files


def development_words(text: str) -> list[tuple[int, str]]:
    """(line number, matched text) of every development word in ``text``."""
    return [(text.count("\n", 0, m.start()) + 1, m.group(0)) for m in DEVELOPMENT_WORDS.finditer(text)]


def test_the_development_word_check_catches_narration_and_spares_the_datasets_words():
    caught = development_words(f"measured in {SESSION} 12 and {SESSION}s 24-25\n{ISSUE.upper()}9_COMMIT, {STOP} 35, "
                               f"the results {ISSUE}\n# {ISSUE} #7\nthe {ISSUE}'s target")
    assert [word.lower() for _, word in caught] == [f"{SESSION} 12", f"{SESSION}s 24", f"{ISSUE}9", f"{STOP} 35",
                                                    f"results {ISSUE}", f"{ISSUE} #7", f"{ISSUE}'s"]
    spared = ("robotcar/<session>/train_split.txt, <session>_<k>, day_session: 2014-12-09-13-21-02, "
              "treeverse/dvc#10427, a quarter stop away, the recording sessions of RobotCar")
    assert development_words(spared) == []


def test_no_tracked_file_narrates_the_development():
    found = [f"{path.relative_to(ROOT)}:{line}: {word!r}"
             for path in text_files() for line, word in development_words(path.read_text())]
    assert found == [], "state the date and commit of a run, or the target's value, instead:\n" + "\n".join(found)


# --- references between files ---------------------------------------------------------------

MARKDOWN_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
# docs/findings.md#the-sie, docs/performance.md#the-training-step (in prose, comments and docstrings)
ANCHOR_REFERENCE = re.compile(r"((?:[\w.-]+/)*[\w.-]+\.md)#([\w-]+)")
# docs/method.md section 4, a markdown link to it followed by "section 4", "sections 2 and 3"
SECTION_REFERENCE = re.compile(r"((?:[\w.-]+/)*[\w.-]+\.md)\)?,? sections? (\d+)")
# docs/release_configs.md, *The SIE's loss*
HEADING_REFERENCE = re.compile(r"((?:[\w.-]+/)*[\w.-]+\.md),? \*([^*\n]+)\*")


@functools.lru_cache(maxsize=None)
def headings(path: Path) -> list[str]:
    lines, fenced = [], False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,6} ", line):
            lines.append(line.lstrip("#").strip())
    return lines


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def resolve(source: Path, target: str) -> Path | None:
    """The file a reference in ``source`` names: relative to ``source``'s folder, else to the
    repository root (comments cite ``docs/x.md`` from anywhere); None when neither exists."""
    for base in (source.parent, ROOT):
        candidate = (base / target).resolve()
        if candidate.exists():
            return candidate
    return None


def broken_references(path: Path) -> list[str]:
    text = path.read_text()
    problems = []
    if path.suffix == ".md":
        for target in MARKDOWN_LINK.findall(text):
            if re.match(r"[a-z]+:", target):  # http(s):, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            linked = resolve(path, file_part) if file_part else path
            if linked is None:
                problems.append(f"link to {target}: no such file")
            elif anchor and anchor not in {slug(h) for h in headings(linked)}:
                problems.append(f"link to {target}: no heading with that anchor")
    prose = MARKDOWN_LINK.sub("", text) if path.suffix == ".md" else text  # links are checked above
    for target, anchor in ANCHOR_REFERENCE.findall(prose):
        linked = resolve(path, target)
        if linked is None:
            problems.append(f"{target}#{anchor}: no such file")
        elif anchor not in {slug(h) for h in headings(linked)}:
            problems.append(f"{target}#{anchor}: no heading with that anchor")
    for target, number in SECTION_REFERENCE.findall(text):
        linked = resolve(path, target)
        if linked is None or not any(h.startswith(f"{number}. ") for h in headings(linked)):
            problems.append(f"{target} section {number}: no such section")
    for target, title in HEADING_REFERENCE.findall(prose):
        linked = resolve(path, target)
        if linked is None or not any(title in h for h in headings(linked)):
            problems.append(f"{target}, *{title}*: no such heading")
    return [f"{path.relative_to(ROOT)}: {p}" for p in problems]


def test_reference_checks_catch_a_missing_file_anchor_and_section(tmp_path, monkeypatch):
    doc = tmp_path / "docs" / "a.md"
    doc.parent.mkdir()
    (tmp_path / "docs" / "b.md").write_text("# B\n\n## 1. First part\n\n## The SIE\n")
    doc.write_text("[ok](b.md#the-sie) [gone](c.md) [bad](b.md#nothing) b.md section 1, b.md section 9, "
                   "docs/b.md#the-sie, docs/b.md#gone, b.md, *The SIE*, b.md, *Missing*\n")
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    problems = broken_references(doc)
    assert [p.split(": ", 1)[1] for p in problems] == [
        "link to c.md: no such file", "link to b.md#nothing: no heading with that anchor",
        "docs/b.md#gone: no heading with that anchor", "b.md section 9: no such section",
        "b.md, *Missing*: no such heading"]


def test_every_reference_between_files_resolves():
    # this file's own examples name a folder the unit test above builds, not files of the repository
    problems = [p for path in text_files() if path.suffix in {".md", ".py", ".yaml", ".toml", ""}
                and path != Path(__file__).resolve() for p in broken_references(path)]
    assert problems == [], "\n".join(problems)


# --- the committed run's numbers ------------------------------------------------------------


def test_results_doc_and_readme_are_rendered_from_the_metrics_files():
    stale = [str(path.relative_to(ROOT)) for path, text in results_doc.expected_files().items()
             if path.read_text() != text]
    assert stale == [], f"{stale} differ from metrics/: run .venv/bin/python -m stages.tooling.results_doc"


def test_a_changed_metric_changes_the_rendered_tables():
    metrics, enhancement = read_json(results_doc.METRICS), read_json(results_doc.ENHANCEMENT)
    ablation, paper = read_json(results_doc.ABLATION_METRICS), read_json(results_doc.PAPER)
    before = results_doc.render_blocks(metrics, enhancement, ablation, paper)
    changed = copy.deepcopy(metrics)
    changed["night_test"]["dense"]["steps"]["abs_rel"] += 0.01
    after = results_doc.render_blocks(changed, enhancement, ablation, paper)
    assert before["table1"] != after["table1"] and before["readme_table1"] != after["readme_table1"]


def test_the_ablation_report_describes_the_committed_run():
    # docs/ablation_results.md restored the committed run's rows from the DVC cache: its Table I
    # must give the committed metrics file's numbers, as the report rounds them
    committed = read_json(results_doc.METRICS)["night_test"]["dense"]
    reported = read_json(results_doc.ABLATION_METRICS)["night_test"]["dense"]
    for method, result in committed.items():
        for key in ("abs_rel", "abs_rel_std", "a1"):
            assert reported[method][key] == pytest.approx(result[key], abs=5e-4 + 1e-9), (method, key)


def test_results_doc_states_no_number_outside_its_generated_tables():
    text = (ROOT / "docs" / "results.md").read_text()
    prose = re.sub(r"<!-- results_doc:(\w+) -->.*?<!-- /results_doc:\1 -->", "", text, flags=re.S)
    decimals = re.findall(r"(?<![\w.])[+-]?\d+\.\d+\b", prose)
    assert decimals == [], f"docs/results.md states {decimals} outside the generated tables"


def test_fill_blocks_names_a_block_without_rendering_or_end():
    with pytest.raises(ValueError, match="x.md: generated blocks \\['nope'\\]"):
        results_doc.fill_blocks("<!-- results_doc:nope -->\n<!-- /results_doc:nope -->\n", {"table1": ""}, "x.md")
    with pytest.raises(ValueError, match="no closing"):
        results_doc.fill_blocks("<!-- results_doc:table1 -->\n", {"table1": ""}, "x.md")


def test_extract_names_a_report_without_the_table():
    with pytest.raises(ValueError, match="no table under a heading starting 'Depth on night_test"):
        results_doc.extract_ablation_metrics("# report\n\n## Something else\n\n| a |\n|---|\n| 1 |\n")
