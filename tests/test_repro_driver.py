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
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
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
    # a night run started beside another stage (it waits only on what had finished)
    assert any(len(r) == 2 and any(s.startswith("train_night") for s in r) for r in running), running


def test_run_plan_stops_starting_stages_after_a_failure_and_names_it(tmp_path):
    plan = repro.plan_from_edges(EDGES, ["report"])
    events, said = [], []
    with pytest.raises(repro.ReproError, match=r"stage\(s\) failed: train_day .*train_day.log.*not started: .*report"):
        repro.run_plan(plan, 2, _fake_start(tmp_path, events, fail="train_day"), say=said.append, poll_s=0.02)
    started = {s for s, _ in events}
    assert "evaluate" not in started and not any(s.startswith("score") for s in started)
    assert any(ln.startswith("[failed] train_day (exit 3)") and "boom" in ln for ln in said)


def test_up_to_date_stages_are_those_with_nothing_changed_upstream(tmp_path):
    plan = repro.plan_from_edges(EDGES, ["report"])
    fresh = repro.up_to_date(plan, {"train_night@md2-1"})
    assert {"generate", "train_day", "pretrain_sie", "baselines", "train_night@md2-2", "score@md2-2"} == fresh
    assert repro.up_to_date(plan, set()) == set(plan.order) and repro.up_to_date(plan, {"generate"}) == set()
    events = []
    repro.run_plan(plan, 2, _fake_start(tmp_path, events, sleep_s=0.01), say=lambda _: None, poll_s=0.01, skip=fresh)
    assert {s for s, _ in events} == set(plan.order) - fresh


def test_run_plan_refuses_zero_jobs():
    with pytest.raises(repro.ReproError, match="--jobs must be at least 1, got 0"):
        repro.run_plan(repro.plan_from_edges(EDGES, ["generate"]), 0, start=lambda s: None)


def test_dvc_lines_keep_dvcs_messages_and_drop_progress(tmp_path):
    log = tmp_path / "x.log"
    log.write_text("Running stage 'a':\n> bin/run-notebook ...\nExecuting:  50%|#####     | 1/2\r"
                   "Executing: 100%|##########| 2/2\nUpdating lock file 'dvc.lock'\n")
    assert repro.dvc_lines(log) == ["Running stage 'a':", "Updating lock file 'dvc.lock'"]


def _toy_project(root: Path) -> None:
    """A DVC project of three stages: ``left`` and ``right`` feed ``join``. Each of the first two
    marks that it started, waits (up to 60 s) for the other to start, sleeps x/10 s and writes
    whether the other had started and its param x. Like the project's prepare/dvc.yaml, a second
    pipeline file holds a stage that is never run (its output does not exist)."""
    root.mkdir()
    script = ("import pathlib, sys, time; out, x, other = sys.argv[1:4]; pathlib.Path(out + '.started').touch(); "
              "t = time.time()\n"
              "while not pathlib.Path(other + '.started').exists() and time.time() - t < 60: time.sleep(0.05)\n"
              "together = pathlib.Path(other + '.started').exists(); time.sleep(float(x) / 10); "
              "open(out, 'w').write(f'{together} {x}')")
    (root / "stage.py").write_text(script.replace("; ", "\n"))
    stage = f"{sys.executable} stage.py"
    (root / "params.yaml").write_text("left: {x: 1}\nright: {x: 2}\n")
    (root / "dvc.yaml").write_text(
        "stages:\n"
        f"  left:\n    cmd: {stage} left.txt ${{left.x}} right.txt\n    params: [left.x]\n    outs: [left.txt]\n"
        f"  right:\n    cmd: {stage} right.txt ${{right.x}} left.txt\n    params: [right.x]\n    outs: [right.txt]\n"
        f"  join:\n    cmd: cat left.txt right.txt > join.txt\n    deps: [left.txt, right.txt]\n"
        "    metrics: [{join.txt: {cache: false}}]\n")
    (root / "prepare").mkdir()
    (root / "prepare" / "dvc.yaml").write_text("stages:\n  fetch:\n    cmd: echo no > ../fetched.txt\n"
                                               "    wdir: ..\n    outs: [fetched.txt]\n")
    git = ["git", "-c", "user.email=t@t", "-c", "user.name=t"]
    subprocess.run(git + ["init", "-q"], cwd=root, check=True)
    subprocess.run([repro.dvc_executable(), "init", "-q"], cwd=root, check=True)
    subprocess.run(git + ["add", "-A"], cwd=root, check=True)
    subprocess.run(git + ["commit", "-qm", "toy"], cwd=root, check=True)


def test_driver_runs_independent_stages_of_a_dvc_project_side_by_side(tmp_path, monkeypatch, capsys):
    """Real DVC: two stages overlap under the repository lock, dvc.lock records all three, a
    second run has nothing to do, and -S with --save-experiment leaves an experiment."""
    root = tmp_path / "toy"
    _toy_project(root)
    monkeypatch.chdir(root)
    monkeypatch.setenv("DVC_NO_ANALYTICS", "1")
    assert repro.main(["join", "--jobs", "2", "--threads", "1"]) == 0
    left, right = ((root / f).read_text().split() for f in ("left.txt", "right.txt"))
    assert left == ["True", "1"] and right == ["True", "2"], "left and right did not run side by side"
    status = subprocess.run([repro.dvc_executable(), "status", "join"], cwd=root, capture_output=True, text=True)
    assert "up to date" in status.stdout, status.stdout
    out = capsys.readouterr().out
    assert "[done 3/3] join" in out and "Running stage 'left'" in out and (root / repro.LOG_DIR / "left.log").is_file()
    assert repro.main(["join"]) == 0  # nothing changed: no stage is started
    out = capsys.readouterr().out
    assert "3 up to date, 0 to run" in out and "[start]" not in out, out

    assert repro.main(["join", "-S", "left.x=5", "--save-experiment", "five"]) == 0
    assert (root / "left.txt").read_text().split()[1] == "5" and "x: 5" in (root / "params.yaml").read_text()
    out = capsys.readouterr().out
    assert "1 up to date, 2 to run" in out and "[start] right" not in out, out
    exps = subprocess.run([repro.dvc_executable(), "exp", "ls", "--name-only"], cwd=root, capture_output=True,
                          text=True, check=True).stdout.split()
    assert exps == ["five"], exps


def test_killing_the_driver_stops_its_stages_and_a_rerun_finishes(tmp_path):
    """SIGTERM to the driver interrupts the running stages (none is left behind) and exits 130;
    the next run reproduces what is missing. The driver starts with SIGINT ignored, as a job
    started with `&` from a script does: its stages must still get the SIGINT it sends (were
    they to ignore it, only the SIGTERM a minute later would stop them, after communicate's
    timeout)."""
    import signal

    import psutil

    root = tmp_path / "toy"
    _toy_project(root)
    (root / "params.yaml").write_text("left: {x: 1800}\nright: {x: 1}\n")  # left sleeps 180 s
    env = {**__import__("os").environ, "DVC_NO_ANALYTICS": "1"}
    cmd = [sys.executable, "-m", "stages.tooling.repro", "join", "--jobs", "2"]
    driver = subprocess.Popen(cmd, cwd=root, env={**env, "PYTHONPATH": str(Path(repro.__file__).parents[2])},
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.time() + 60
    while not (root / "right.txt").exists():
        assert time.time() < deadline and driver.poll() is None, driver.stdout.read() if driver.poll() else "timeout"
        time.sleep(0.2)
    time.sleep(1.0)  # left is sleeping its 180 s now
    children = psutil.Process(driver.pid).children(recursive=True)
    assert children, "no stage running"
    driver.terminate()
    out, _ = driver.communicate(timeout=60)
    assert driver.returncode == 130 and "run again to go on" in out, out
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, [p.cmdline() for p in alive]
    (root / "params.yaml").write_text("left: {x: 1}\nright: {x: 1}\n")
    done = subprocess.run(cmd, cwd=root, env={**env, "PYTHONPATH": str(Path(repro.__file__).parents[2])},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and (root / "join.txt").is_file(), done.stdout + done.stderr
