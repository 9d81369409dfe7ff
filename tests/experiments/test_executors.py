"""Executors and the grid runner with a fake worker: parallel processes, failures reported
per run, completed runs skipped on the next invocation. (Ray runs the real trainer in
test_end_to_end.py.)"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fake_workers import UNLUCKY_SEED, fake_train

from mhch.experiments.executors import LocalExecutor, RunEvent, RunJob
from mhch.experiments.grid import parse_grid
from mhch.experiments.progress import GridProgress
from mhch.experiments.runner import execute_plan, plan_grid
from mhch.training.config import RunConfig


def _jobs(tmp_path: Path, seeds: list[int]) -> list[RunJob]:
    return [
        RunJob(RunConfig(model="rssn", data="synth", seed=s), tmp_path / "runs" / f"rssn-seed{s}")
        for s in seeds
    ]


def test_local_executor_runs_in_worker_processes_and_reports_failures(tmp_path: Path) -> None:
    events: list[RunEvent] = []
    jobs = _jobs(tmp_path, [1, 2, UNLUCKY_SEED, 4])
    results = LocalExecutor(jobs=2, worker=fake_train).run(jobs, events.append)

    by_seed = {r.job.config.seed: r for r in results}
    assert sorted(by_seed) == [1, 2, 4, UNLUCKY_SEED]
    assert by_seed[UNLUCKY_SEED].status == "failed"
    assert "ValueError: seed 13 is unlucky" in (by_seed[UNLUCKY_SEED].error or "")
    assert [by_seed[s].metrics["f1"] for s in (1, 2, 4)] == [0.01, 0.02, 0.04]
    pids = {by_seed[s].metrics["pid"] for s in (1, 2, 4)}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2  # at most --jobs worker processes

    kinds = [e.kind for e in events if e.kind != "tick"]
    assert kinds.count("started") == 4 and kinds.count("done") == 3 and kinds.count("failed") == 1
    # never more than 2 runs in flight
    in_flight = peak = 0
    for kind in kinds:
        in_flight += {"started": 1, "done": -1, "failed": -1}[kind]
        peak = max(peak, in_flight)
    assert peak == 2


def test_progress_counts_done_running_left() -> None:
    progress = GridProgress(total=5, skipped=1, jobs=2)
    job = _jobs(Path("/x"), [0])[0]
    progress.on_update(RunEvent("started", job))
    progress.on_update(RunEvent("started", job))
    assert (progress.done, progress.running, progress.left) == (0, 2, 2)
    assert progress.remaining_seconds() is None  # nothing finished yet: no basis for a guess
    from mhch.experiments.executors import RunResult

    progress.on_update(RunEvent("done", job, RunResult(job, "done", seconds=10.0)))
    assert (progress.done, progress.running, progress.left) == (1, 1, 2)
    # mean 10 s x (2 left + 0.5 for the one in flight) / 2 workers = 12.5 s
    assert progress.remaining_seconds() == pytest.approx(12.5)
    assert progress.status_line().startswith("done 2/5 (1 already complete) | running 1 | left 2")


def test_progress_weighs_the_runs_left_by_their_expected_cost() -> None:
    from mhch.experiments.executors import RunResult

    jobs = _jobs(Path("/x"), [0, 1, 2])
    names = [j.run_dir.name for j in jobs]
    # a cheap run, then two that the cost model expects to take 50 times as long
    progress = GridProgress(
        total=3, skipped=0, jobs=1, expected=dict(zip(names, (2.0, 100.0, 100.0), strict=True))
    )
    assert progress.remaining_seconds() == pytest.approx(202.0)  # the model's figure before any run ends
    progress.on_update(RunEvent("started", jobs[0]))
    progress.on_update(RunEvent("done", jobs[0], RunResult(jobs[0], "done", seconds=4.0)))
    # the cheap run took twice its expectation, so do the others; the mean (4 s x 2 runs) would say 8 s
    assert progress.remaining_seconds() == pytest.approx(2 * 200.0)
    progress.on_update(RunEvent("started", jobs[1]))
    assert progress.remaining_seconds() == pytest.approx(
        2 * (100.0 + 0.5 * 100.0)
    )  # one in flight, half done
    progress.on_update(RunEvent("failed", jobs[1], RunResult(jobs[1], "failed", error="boom")))
    assert progress.remaining_seconds() == pytest.approx(
        2 * 100.0
    )  # a failed run leaves no work and no measure


def test_the_expected_cost_of_a_resumed_run_is_what_is_left_of_it(tmp_path: Path) -> None:
    import json

    from mhch.experiments.runner import expected_seconds

    spec = parse_grid(
        '[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\nseeds = [0, 1]\n[overrides]\nepochs = 4\n', "g.toml"
    )
    out = tmp_path / "out"
    fresh = expected_seconds(plan_grid(spec, out), 1)
    assert fresh is not None and len(fresh) == 2 and all(v > 0 for v in fresh.values())
    first = plan_grid(spec, out).runs[0].run_dir
    first.mkdir(parents=True)  # as if stopped after 3 of its 4 epochs
    (first / "epochs.jsonl").write_text(
        "".join(json.dumps({"epoch": e, "steps": 1, "seconds": 1.0}) + "\n" for e in (1, 2, 3))
    )
    resumed = expected_seconds(plan_grid(spec, out), 1)
    assert resumed is not None
    # 3 of 4 epochs are done; start-up and the test pass are still to pay (RunEstimate.seconds_left)
    from mhch.experiments.estimate import estimate_grid

    (whole, _) = estimate_grid([p.run for p in plan_grid(spec, out).runs], 1, calibrated=False).runs
    assert resumed[first.name] == pytest.approx(fresh[first.name] - 3 * whole.epoch_seconds)
    assert fresh[first.name] / 4 < resumed[first.name] < fresh[first.name]
    assert resumed[plan_grid(spec, out).runs[1].run_dir.name] == pytest.approx(
        fresh[plan_grid(spec, out).runs[1].run_dir.name]
    )


def test_progress_prints_one_plain_line_per_finished_run(capsys: pytest.CaptureFixture[str]) -> None:
    from mhch.experiments.executors import RunResult

    jobs = _jobs(Path("/x"), [0, 1])
    progress = GridProgress(total=2, skipped=0, jobs=1, plain_lines=True)
    progress.on_update(RunEvent("started", jobs[0]))
    progress.on_update(RunEvent("done", jobs[0], RunResult(jobs[0], "done", seconds=65.0)))
    progress.on_update(RunEvent("started", jobs[1]))
    progress.on_update(RunEvent("failed", jobs[1], RunResult(jobs[1], "failed", error="boom")))
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2  # "started" events print nothing
    assert lines[0].startswith(f"run {jobs[0].run_dir.name} done in 1:05 | done 1/2 | running 0 | left 1")
    assert lines[1].startswith(
        f"run {jobs[1].run_dir.name} failed | done 1/2 | running 0 | left 0 | failed 1"
    )
    # Without a display (the library default) nothing is printed.
    quiet = GridProgress(total=1, skipped=0, jobs=1)
    quiet.on_update(RunEvent("done", jobs[0], RunResult(jobs[0], "done", seconds=1.0)))
    assert capsys.readouterr().out == ""


def test_an_interrupted_grid_resumes_with_the_runs_not_complete(tmp_path: Path) -> None:
    spec = parse_grid('[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\nseeds = [0, 1, 2]\n', "g.toml")
    out = tmp_path / "out"
    plan = plan_grid(spec, out)
    assert [p.status for p in plan.runs] == ["pending"] * 3
    # As if the grid had been stopped after its first run.
    fake_train(plan.runs[0].run.config.model_dump(mode="json"), str(plan.runs[0].run_dir))
    (plan.runs[1].run_dir).mkdir(parents=True)
    (plan.runs[1].run_dir / "epochs.jsonl").write_text("{}\n", encoding="utf-8")

    again = plan_grid(spec, out)
    assert [p.status for p in again.runs] == ["complete", "partial", "pending"]
    results = execute_plan(again, LocalExecutor(jobs=2, worker=fake_train))
    assert sorted(r.job.config.seed for r in results) == [1, 2]
    assert [p.status for p in plan_grid(spec, out).runs] == ["complete"] * 3
    assert execute_plan(plan_grid(spec, out), LocalExecutor(jobs=2, worker=fake_train)) == []


GRID_PROCESS = """
import signal
import sys
from pathlib import Path
# Ctrl-C's usual handler, as a shell's foreground command has it: a test suite started in the
# background (`pytest &` in a script) passes SIGINT on ignored, and this tests mhch, not that.
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.path[:0] = {paths!r}
from fake_workers import slow_train
from mhch.experiments.executors import LocalExecutor, RunJob
from mhch.training.config import RunConfig
jobs = [RunJob(RunConfig(model="rssn", data="synth", seed=s), Path({root!r}) / f"seed{{s}}") for s in (1, 2)]
LocalExecutor(jobs=2, worker=slow_train).run(jobs)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by init) counts as gone
    with contextlib.suppress(OSError):
        if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
            return False
    return True


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="POSIX signals")
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL", "SIGINT"])
def test_local_workers_end_with_the_grid_process(tmp_path: Path, sig: str) -> None:
    """Killing `mhch reproduce` (kill, a scheduler's SIGTERM, SIGINT sent to it alone) must not
    leave its workers training on, unwatched, in run directories the next invocation resumes."""
    here = str(Path(__file__).parent)
    code = GRID_PROCESS.format(paths=[here, *sys.path], root=str(tmp_path))
    # a session of its own: a signal reaches the grid process only, as a scheduler's would
    grid = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        pid_files = [tmp_path / "seed1.pid", tmp_path / "seed2.pid"]
        deadline = time.monotonic() + 60
        while not all(f.exists() and f.read_text() for f in pid_files):
            assert time.monotonic() < deadline, "the workers never started"
            assert grid.poll() is None, "the grid process ended early"
            time.sleep(0.1)
        workers = [int(f.read_text()) for f in pid_files]
        assert all(_alive(w) for w in workers)
        grid.send_signal(getattr(signal, sig))
        grid.wait(timeout=10)
        deadline = time.monotonic() + 15
        while any(_alive(w) for w in workers):
            assert time.monotonic() < deadline, f"workers {workers} outlived the grid process"
            time.sleep(0.2)
    finally:
        if grid.poll() is None:
            grid.kill()
        for f in (tmp_path / "seed1.pid", tmp_path / "seed2.pid"):
            with contextlib.suppress(OSError, ValueError):
                os.kill(int(f.read_text()), signal.SIGKILL)


def test_the_budget_gate_starts_what_ends_in_time_and_asks_again_for_shorter_runs() -> None:
    from mhch.experiments.runner import BudgetGate

    now = [100.0]
    gate = BudgetGate(30.0, start=100.0, expected={"a": 10.0, "b": 50.0, "c": 5.0}, clock=lambda: now[0])
    jobs = {name: RunJob(RunConfig(model="rssn", data="synth"), Path("/x") / name) for name in "abc"}
    assert gate(jobs["a"]) and not gate(jobs["b"]) and gate(jobs["c"])  # 50 s never fits 30
    assert gate.too_long == ["b"]
    now[0] = 126.0  # 26 s in: 5 more would end at 31
    assert not gate(jobs["c"]) and gate.too_long == ["b"]  # late, not too long
    now[0] = 125.0
    assert gate(jobs["c"])  # ends at exactly 30: in time


def test_a_resumed_run_is_priced_by_its_epochs_left_plus_what_every_run_pays() -> None:
    from mhch.experiments.estimate import RunEstimate

    # 10 epochs of 6 s, 20 s of word2vec before epoch 1, 4 s start-up + 6 s test pass = 90 s
    estimate = RunEstimate(run=None, epochs=10, steps_per_epoch=3, seconds=90.0, epoch_seconds=6.0,  # type: ignore[arg-type]
                           before_first_epoch=20.0)  # fmt: skip
    assert estimate.seconds_left(0) == 90.0
    assert estimate.seconds_left(9) == pytest.approx(16.0)  # one epoch, start-up and test: not 9.0
    assert estimate.seconds_left(12) == pytest.approx(10.0)


def test_the_dry_runs_forecast_plays_the_gate_out_on_the_estimates() -> None:
    from mhch.experiments.runner import runs_within_budget

    # 2 workers, 30 s: 10 on the first, 50 never, 5 on the second, 20 after the 5 (ends at 25)
    assert runs_within_budget([10.0, 50.0, 5.0, 20.0], 2, 30.0) == [True, False, True, True]
    assert runs_within_budget([10.0, 50.0, 5.0, 20.0], 1, 30.0) == [True, False, True, False]


def test_a_job_the_gate_refuses_is_deferred_and_never_started(tmp_path: Path) -> None:
    events: list[RunEvent] = []
    jobs = _jobs(tmp_path, [1, 2, 3])
    progress = GridProgress(total=3, skipped=0, jobs=2)

    def record(event: RunEvent) -> None:
        events.append(event)
        progress.on_update(event)

    results = LocalExecutor(jobs=2, worker=fake_train).run(
        jobs, record, may_start=lambda job: job.config.seed != 2
    )
    assert sorted(r.job.config.seed for r in results) == [1, 3]
    assert [e.job.config.seed for e in events if e.kind == "deferred" and e.job is not None] == [2]
    assert (progress.done, progress.deferred, progress.left, progress.running) == (2, 1, 0, 0)
    assert "not started (time budget) 1" in progress.status_line()


def test_a_time_budget_too_short_for_any_run_trains_nothing(tmp_path: Path) -> None:
    from mhch.experiments.runner import BudgetGate, reproduce

    spec = parse_grid(
        '[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\nseeds = [0, 1]\n[overrides]\nepochs = 4\n', "g.toml"
    )
    out = tmp_path / "out"
    plan = plan_grid(spec, out)
    executor = LocalExecutor(jobs=2, worker=fake_train)
    short = BudgetGate(1e-6, start=time.monotonic())
    result = reproduce(plan, out, executor, with_report=False, gate=short)
    assert result.results == [] and result.deferred == [p.run_dir for p in plan.runs]
    assert result.too_long == result.deferred  # each alone is longer than the budget
    # and a budget that fits everything runs everything
    result = reproduce(plan, out, executor, with_report=False, gate=BudgetGate(1e9, start=time.monotonic()))
    assert len(result.results) == 2 and result.deferred == [] and result.too_long == []


@pytest.mark.parametrize(
    ("text", "seconds"),
    [("2h30m", 9000.0), ("90m", 5400.0), ("1.5h", 5400.0), ("45s", 45.0), ("2h 5m", 7500.0)],
)
def test_durations_read_as_seconds(text: str, seconds: float) -> None:
    from mhch.experiments.progress import parse_duration

    assert parse_duration(text) == seconds


@pytest.mark.parametrize("text", ["90", "", "1w", "0m", "m"])
def test_a_duration_without_a_unit_or_length_is_refused(text: str) -> None:
    from mhch.experiments.progress import parse_duration

    with pytest.raises(ValueError, match="duration"):
        parse_duration(text)


def test_no_bar_frame_is_printed_where_the_console_is_not_a_terminal() -> None:
    """Piped, a rich bar printed only its last frame, cut to 80 columns ("g… done 5/5 … remainin…")."""
    import io

    from rich.console import Console

    piped = io.StringIO()
    with GridProgress(total=1, skipped=0, jobs=1, console=Console(file=piped), plain_lines=False) as progress:
        progress.on_update(RunEvent("started", _jobs(Path("/x"), [0])[0]))
    assert piped.getvalue() == ""
