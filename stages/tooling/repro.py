"""Reproduce the DVC pipeline with several stages at once: the driver of ``make repro``.

``dvc repro`` runs one stage after the other. On a 2-core machine a training stage gains almost
nothing from its second thread, while a second run on that core more than doubles the work done
(``bench/bench_parallel.py``: two one-thread runs side by side make 2.3x the samples/s of one
two-thread run). The night runs of the DAG (method x seed) are independent stages, so this
driver runs up to ``--jobs`` of them at once::

    python -m stages.tooling.repro report --jobs 2 --threads 1

It reads the stage graph from DVC, and starts ``dvc --wait-for-lock repro --single-item
<stage>`` for a stage as soon as every stage it depends on has finished, each child with
``--threads`` OpenMP threads. DVC supports such parallel ``dvc repro`` calls (each releases the
repository lock while its command runs and locks it again to write dvc.lock). Every stage still
decides by itself whether it changed, and is restored from the run-cache when it can be, so the
outcome is that of ``dvc repro <targets>``; a closing serial ``dvc repro <targets>`` checks that
nothing is left to run. Stages that ``dvc status`` finds unchanged, with nothing changed
upstream, are not started at all (a second ``make repro`` only checks). A killed driver (Ctrl-C,
SIGTERM) interrupts the stages it started; the finished ones are in dvc.lock, so running it
again runs only the rest (a stage killed mid-way starts over, as under ``dvc repro``).

``-S key=value`` (the syntax of ``dvc exp run -S``) edits params.yaml first, and
``--save-experiment NAME`` records the finished workspace as a DVC experiment (``dvc exp save``),
which is how ``make ablations`` runs Table II in parallel.

Threads are part of a run's float environment: a stage run with one thread may differ in the
last bits from the same stage run with two (bitwise results hold on one machine at one thread
count). The child's log is ``.dvc/tmp/repro/<stage>.log``; the driver prints DVC's own lines of
it when the stage ends, and its tail when the stage fails.
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

LOG_DIR = Path(".dvc") / "tmp" / "repro"
# DVC's own lines of a child's log, echoed when the stage ends (progress bars and the
# notebook's output stay in the log file)
_DVC_LINE = re.compile(r"^(Running stage|Stage '|Restored stage|Updating lock file|Generating lock file|"
                       r"Data and pipelines are up to date|ERROR|WARNING)")


class ReproError(RuntimeError):
    """A stage failed, or the driver was asked for something the pipeline does not hold."""


@dataclass
class Plan:
    """The stages to run and what each waits for.

    ``order``: every stage upstream of the targets (and the targets), in an order that
    respects the dependencies; ``needs[s]``: the stages of ``order`` that ``s`` depends on;
    ``priority[s]``: larger starts first among ready stages (how many stages wait on ``s``,
    directly or not, so the day prior and the SIE start before the night runs and the night runs
    before their scores)."""

    order: list[str]
    needs: dict[str, set[str]]
    priority: dict[str, int] = field(default_factory=dict)


def plan_from_edges(deps: Mapping[str, Iterable[str]], targets: Sequence[str]) -> Plan:
    """A :class:`Plan` for ``targets`` from ``deps[stage]`` = the stages it depends on.

    Raises:
        ReproError: a target is not a stage, or the graph has a cycle.
    """
    deps = {s: set(d) for s, d in deps.items()}
    unknown = [t for t in targets if t not in deps]
    if unknown:
        raise ReproError(f"not a stage of dvc.yaml: {', '.join(unknown)} (stages: {', '.join(sorted(deps))})")
    order: list[str] = []
    state: dict[str, int] = {}  # 1: on the current path, 2: placed

    def visit(stage: str, path: list[str]) -> None:
        if state.get(stage) == 2:
            return
        if state.get(stage) == 1:
            raise ReproError(f"the stage graph has a cycle: {' -> '.join(path + [stage])}")
        state[stage] = 1
        for dep in sorted(deps[stage]):
            visit(dep, path + [stage])
        state[stage] = 2
        order.append(stage)

    for target in targets:
        visit(target, [])
    chosen = set(order)
    needs = {s: deps[s] & chosen for s in order}
    waiting_on: dict[str, set[str]] = {s: set() for s in order}
    for stage in reversed(order):  # dependents come after their deps in `order`
        for dep in needs[stage]:
            waiting_on[dep] |= {stage} | waiting_on[stage]
    return Plan(order, needs, {s: len(waiting_on[s]) for s in order})


def plan_from_dvc(targets: Sequence[str], root: str | os.PathLike = ".") -> Plan:
    """The plan of ``dvc repro targets`` in the DVC project at ``root``."""
    from dvc.repo import Repo

    with Repo(str(root)) as repo:
        graph = repo.index.graph  # edges: stage -> the stages it depends on
        deps = {s.addressing: {d.addressing for d in graph.successors(s)} for s in graph.nodes}
    return plan_from_edges(deps, targets)


def changed_stages(targets: Sequence[str], root: Path, dvc: str) -> set[str]:
    """The stages upstream of ``targets`` (and the targets) that ``dvc status`` finds changed
    (changed deps, params or outs, missing outputs, always-changed stages).

    Raises:
        ReproError: ``dvc status`` failed (its message included).
    """
    import json

    proc = subprocess.run([dvc, "status", "--with-deps", "--json", *targets], cwd=root, capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise ReproError(f"dvc status failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    text = proc.stdout.strip()
    return set(json.loads(text[text.index("{"):])) if "{" in text else set()


def up_to_date(plan: Plan, changed: set[str]) -> set[str]:
    """Stages of ``plan`` that nothing will change: unchanged themselves and every stage
    upstream of them unchanged too (a changed upstream stage may rewrite their inputs)."""
    fresh: set[str] = set()
    for stage in plan.order:  # deps come first
        if stage not in changed and plan.needs[stage] <= fresh:
            fresh.add(stage)
    return fresh


class Child:
    """A running stage: the process and its log."""

    def __init__(self, stage: str, proc: subprocess.Popen, log_path: Path, log_file):
        self.stage, self.proc, self.log_path, self._log_file = stage, proc, log_path, log_file
        self.start = time.perf_counter()

    def poll(self) -> int | None:
        return self.proc.poll()

    def close(self) -> None:
        self._log_file.close()

    def interrupt(self) -> None:
        """SIGINT to the stage's process group (dvc, its command, the notebook's kernel), as
        Ctrl-C in a terminal would send: DVC stops the command and releases its locks."""
        self._signal(signal.SIGINT)

    def stop(self, grace_s: float = 60.0) -> None:
        """Wait for the interrupted stage; SIGTERM, then SIGKILL, to a group that outstays
        ``grace_s``."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                self.proc.wait(timeout=grace_s)
                break
            except subprocess.TimeoutExpired:
                self._signal(sig)
        self.proc.wait()
        self.close()

    def _signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass


def dvc_executable() -> str:
    """The dvc beside this interpreter (the project's .venv), else the one on PATH."""
    beside = Path(sys.executable).parent / "dvc"
    if beside.is_file():
        return str(beside)
    import shutil

    found = shutil.which("dvc")
    if not found:
        raise ReproError(f"no dvc executable beside {sys.executable} nor on PATH (run `make venv`)")
    return found


def _log_name(stage: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", stage) + ".log"


def start_stage(stage: str, threads: int, root: Path, dvc: str) -> Child:
    """``dvc --wait-for-lock repro --single-item <stage>`` with ``threads`` OpenMP threads,
    its output to ``<root>/.dvc/tmp/repro/<stage>.log``."""
    log_path = root / LOG_DIR / _log_name(stage)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_file = open(log_path, "w")
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    # its own process group: the driver decides when a stage is interrupted (Child.interrupt)
    proc = subprocess.Popen([dvc, "--wait-for-lock", "repro", "--single-item", stage], cwd=root, env=env,
                            stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    return Child(stage, proc, log_path, log_file)


def dvc_lines(log_path: Path) -> list[str]:
    """DVC's own lines of a stage log (what ``dvc repro`` would have printed about the stage)."""
    text = log_path.read_text(errors="replace") if log_path.is_file() else ""
    return [ln.strip() for ln in text.replace("\r", "\n").splitlines() if _DVC_LINE.match(ln.strip())]


def _tail(log_path: Path, lines: int = 40) -> str:
    text = log_path.read_text(errors="replace") if log_path.is_file() else ""
    return "\n".join(text.replace("\r", "\n").splitlines()[-lines:])


def run_plan(plan: Plan, jobs: int, start: Callable[[str], Child], say: Callable[[str], None] = print,
             poll_s: float = 0.5, skip: Iterable[str] = ()) -> dict[str, float]:
    """Run ``plan`` with at most ``jobs`` stages at once; returns each stage's wall time (s).
    Stages in ``skip`` (up to date, :func:`up_to_date`) count as done without starting.

    Raises:
        ReproError: a stage failed (after the running ones have finished; nothing new starts).
        KeyboardInterrupt: after interrupting the running stages and waiting for them.
    """
    if jobs < 1:
        raise ReproError(f"--jobs must be at least 1, got {jobs}")
    done: set[str] = set(skip) & set(plan.order)
    pending = [s for s in plan.order if s not in done]
    running: list[Child] = []
    failed: list[Child] = []
    walls: dict[str, float] = {}
    rank = {s: i for i, s in enumerate(plan.order)}
    try:
        while pending or running:
            if not failed:
                ready = sorted((s for s in pending if plan.needs[s] <= done),
                               key=lambda s: (-plan.priority.get(s, 0), rank[s]))
                for stage in ready[:max(0, jobs - len(running))]:
                    pending.remove(stage)
                    running.append(start(stage))
                    say(f"[start] {stage} (running: {', '.join(c.stage for c in running)})")
            elif not running:
                break
            for child in list(running):
                rc = child.poll()
                if rc is None:
                    continue
                running.remove(child)
                child.close()
                walls[child.stage] = time.perf_counter() - child.start
                if rc == 0:
                    done.add(child.stage)
                    lines = "; ".join(dvc_lines(child.log_path)) or "(no DVC output)"
                    say(f"[done {len(done)}/{len(plan.order)}] {child.stage} in {walls[child.stage]:.0f} s: {lines}")
                else:
                    failed.append(child)
                    say(f"[failed] {child.stage} (exit {rc}) after {walls[child.stage]:.0f} s; log: {child.log_path}\n"
                        f"{_tail(child.log_path)}")
            if running:
                time.sleep(poll_s)
    except BaseException:
        for child in running:
            child.interrupt()
        for child in running:
            child.stop()
        raise
    if failed:
        names = ", ".join(f"{c.stage} ({c.log_path})" for c in failed)
        raise ReproError(f"stage(s) failed: {names}; not started: {', '.join(pending) or 'none'}")
    return walls


def save_experiment(root: Path, dvc: str, name: str | None, stages: Sequence[str]) -> None:
    """``dvc exp save`` of the workspace, with the untracked metrics and curves it wrote (the
    git-tracked outputs of new variants), as ``dvc exp run`` would have kept them. ``stages``
    (the driver's targets) limit what it commits to the DVC cache: without them it commits every
    stage of every pipeline file, and fails on prepare/dvc.yaml's, whose real-data outputs are
    absent. The targets suffice, since every stage the driver ran was committed by its own
    ``dvc repro``; naming all of them made ``dvc exp save`` rehash the data for each (over 12
    minutes for the 63 stages of ``make ablations``)."""
    out = subprocess.run(["git", "ls-files", "--others", "--exclude-standard", "metrics", "artifacts"],
                         cwd=root, capture_output=True, text=True, check=True).stdout.split()
    include = sorted({p for p in out if p.startswith("metrics/")} |
                     {p.split("/dvclive/")[0] + "/dvclive" for p in out if "/dvclive/" in p})
    cmd = [dvc, "exp", "save", "--force"] + (["-n", name] if name else [])
    for path in include:
        cmd += ["-I", path]
    subprocess.run(cmd + list(stages), cwd=root, check=True)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stages.tooling.repro", description=__doc__.split("\n\n")[0])
    parser.add_argument("targets", nargs="*", default=["report"], help="stages to reproduce (default: report)")
    parser.add_argument("--jobs", "-j", type=int, default=2, help="stages at once (default 2)")
    parser.add_argument("--threads", type=int, default=0,
                        help="OpenMP threads per stage (default: CPU cores // jobs, at least 1)")
    parser.add_argument("-S", "--set-param", action="append", default=[], metavar="KEY=VALUE",
                        help="edit params.yaml first, as `dvc exp run -S` does (repeatable)")
    parser.add_argument("--save-experiment", metavar="NAME", nargs="?", const="", default=None,
                        help="afterwards, record the workspace as a DVC experiment (`dvc exp save`)")
    args = parser.parse_args(argv)
    root = Path.cwd()
    if not (root / "dvc.yaml").is_file():
        parser.error(f"no dvc.yaml in {root}: run from the repository root")
    threads = args.threads or max(1, (os.cpu_count() or 1) // max(1, args.jobs))
    dvc = dvc_executable()
    if args.set_param:
        from dvc.utils.hydra import apply_overrides

        apply_overrides(root / "params.yaml", list(args.set_param))
        print(f"params.yaml: {' '.join(args.set_param)}")
    plan = plan_from_dvc(args.targets, root)
    try:
        fresh = up_to_date(plan, changed_stages(args.targets, root, dvc))
    except ReproError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"{len(plan.order)} stages for {' '.join(args.targets)}: {len(fresh)} up to date, "
          f"{len(plan.order) - len(fresh)} to run, {args.jobs} at once, {threads} thread(s) each; logs in {LOG_DIR}/")
    t0 = time.perf_counter()
    # `kill <driver>` stops the stages it started too, as Ctrl-C does (run_plan interrupts them)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    # A job started with `&` from a script inherits SIGINT ignored, and so would every stage it
    # starts: the stages would then only stop at the SIGTERM a minute later. A handler (unlike
    # SIG_IGN) is reset to the default by exec, so the stages get the default back.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        walls = run_plan(plan, args.jobs, lambda s: start_stage(s, threads, root, dvc), skip=fresh)
    except ReproError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: finished stages are in dvc.lock; run again to go on", file=sys.stderr)
        return 130
    # The closing serial check: everything must be up to date now (it runs whatever is not).
    final = subprocess.run([dvc, "repro", *args.targets], cwd=root)
    if final.returncode != 0:
        return final.returncode
    busiest = sorted(walls.items(), key=lambda kv: -kv[1])[:5]
    if walls:
        print(f"pipeline done in {time.perf_counter() - t0:.0f} s wall ({sum(walls.values()):.0f} s of stage time); "
              f"longest: {', '.join(f'{s} {w:.0f} s' for s, w in busiest)}")
    if args.save_experiment is not None:
        save_experiment(root, dvc, args.save_experiment or None, args.targets)
    return 0


if __name__ == "__main__":
    from stages.config import run_cli

    raise SystemExit(run_cli(main))
