"""The parallel repro driver (stages/tooling/repro.py): its plan respects the stage graph, runs
at most ``jobs`` stages at once, starts nothing after a failure and names the failed stage."""
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stages.tooling import repro

# the default DAG's shape: generate -> (train_day, pretrain_sie) -> night runs -> scores -> ...
EDGES = {
    "generate": set(),
    "train_day": {"generate"},
    "pretrain_sie": {"generate"},
    "baselines": {"pretrain_sie", "generate"},
    "train_night@md2-1": {"train_day", "pretrain_sie", "generate"},
    "train_night@md2-2": {"train_day", "pretrain_sie", "generate"},
    "score@md2-1": {"train_night@md2-1", "generate"},
    "score@md2-2": {"train_night@md2-2", "generate"},
    "evaluate": {"score@md2-1", "score@md2-2", "train_day", "generate"},
    "report": {"evaluate", "baselines", "train_day", "generate"},
    "prepare_other": set(),
}


def test_plan_orders_every_upstream_stage_after_its_deps_and_leaves_the_rest_out():
    plan = repro.plan_from_edges(EDGES, ["report"])
    assert "prepare_other" not in plan.order and plan.order[-1] == "report" and len(plan.order) == 10
    position = {s: i for i, s in enumerate(plan.order)}
    for stage in plan.order:
        assert all(position[d] < position[stage] for d in plan.needs[stage]), stage
    # the stages many others wait on start first: the night runs before their scores
    assert plan.priority["generate"] == 9 and plan.priority["report"] == 0
    assert plan.priority["train_night@md2-1"] > plan.priority["score@md2-1"]
    only = repro.plan_from_edges(EDGES, ["score@md2-1"])
    assert set(only.order) == {"generate", "train_day", "pretrain_sie", "train_night@md2-1", "score@md2-1"}


def test_plan_refuses_an_unknown_target_and_a_cycle():
    with pytest.raises(repro.ReproError, match="not a stage of dvc.yaml: reprot"):
        repro.plan_from_edges(EDGES, ["reprot"])
    with pytest.raises(repro.ReproError, match="cycle: a -> b -> a"):
        repro.plan_from_edges({"a": {"b"}, "b": {"a"}}, ["a"])


def _fake_start(tmp_path: Path, events: list, fail: str | None = None, sleep_s: float = 0.2):
    """Children that log their start and end times; ``fail`` exits 3."""
    def start(stage: str) -> repro.Child:
        log_path = tmp_path / repro._log_name(stage)
        log = open(log_path, "w")
        code = 3 if stage == fail else 0
        script = (f"import time; print(\"Running stage '{stage}':\", flush=True); time.sleep({sleep_s}); "
                  f"print('boom' if {code} else 'ok'); raise SystemExit({code})")
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=log, stderr=subprocess.STDOUT)
        events.append((stage, time.perf_counter()))
        return repro.Child(stage, proc, log_path, log)
    return start


def test_run_plan_runs_jobs_stages_at_once_after_their_deps(tmp_path):
    plan = repro.plan_from_edges(EDGES, ["report"])
    events, said = [], []
    walls = repro.run_plan(plan, 2, _fake_start(tmp_path, events), say=said.append, poll_s=0.02)
    assert set(walls) == set(plan.order)
    started = [s for s, _ in events]
    assert started[0] == "generate" and set(started[1:3]) == {"train_day", "pretrain_sie"}
    # never more than two at once: each [start] line lists what runs
    running = [ln.split("running: ")[1].rstrip(")").split(", ") for ln in said if ln.startswith("[start]")]
    assert max(len(r) for r in running) == 2
    assert any(ln.startswith("[done 10/10] report") and "Running stage 'report'" in ln for ln in said)
    # the two night runs overlapped (both wait only on what had finished)
    t = dict(events)
    assert abs(t["train_night@md2-1"] - t["train_night@md2-2"]) < 0.15


def test_run_plan_stops_starting_stages_after_a_failure_and_names_it(tmp_path):
    plan = repro.plan_from_edges(EDGES, ["report"])
    events, said = [], []
    with pytest.raises(repro.ReproError, match=r"stage\(s\) failed: train_day .*train_day.log.*not started: .*report"):
        repro.run_plan(plan, 2, _fake_start(tmp_path, events, fail="train_day"), say=said.append, poll_s=0.02)
    started = {s for s, _ in events}
    assert "evaluate" not in started and not any(s.startswith("score") for s in started)
    assert any(ln.startswith("[failed] train_day (exit 3)") and "boom" in ln for ln in said)


def test_run_plan_refuses_zero_jobs():
    with pytest.raises(repro.ReproError, match="--jobs must be at least 1, got 0"):
        repro.run_plan(repro.plan_from_edges(EDGES, ["generate"]), 0, start=lambda s: None)


def test_dvc_lines_keep_dvcs_messages_and_drop_progress(tmp_path):
    log = tmp_path / "x.log"
    log.write_text("Running stage 'a':\n> bin/run-notebook ...\nExecuting:  50%|#####     | 1/2\r"
                   "Executing: 100%|##########| 2/2\nUpdating lock file 'dvc.lock'\n")
    assert repro.dvc_lines(log) == ["Running stage 'a':", "Updating lock file 'dvc.lock'"]
