"""`mhch records`: the record files of complete runs, and nothing else, copied so that a report
rebuilds from them and a grid resumes from them on another machine."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fake_runs import write_run
from typer.testing import CliRunner

from mhch.cli.main import app
from mhch.experiments import archive
from mhch.experiments.archive import ArchiveError, copy_records, plan_copy
from mhch.training.rundir import is_complete


def _grid_out(root: Path) -> Path:
    out = root / "out"
    for seed in (0, 1):
        run = write_run(out, "rssn", "makeup2", seed, {"f1": 0.4 + seed / 10})
        (run / "epochs.jsonl").write_text('{"epoch": 1}\n', encoding="utf-8")
        (run / "best.safetensors").write_bytes(b"weights")
        (run / "checkpoint.pt").write_bytes(b"state")
        (run / "word_vectors.npy").write_bytes(b"vectors")
    write_run(out, "rssn", "makeup2", 2, {}, complete=False)  # in flight: left out
    return out


def test_copies_only_the_records_of_complete_runs(tmp_path: Path) -> None:
    out, dest = _grid_out(tmp_path), tmp_path / "docs"
    plan = copy_records(out, dest)
    assert len(plan.copy) == 2 and plan.present == [] and len(plan.incomplete) == 1
    for name in plan.copy:
        copied = dest / "runs" / name
        assert sorted(p.name for p in copied.iterdir()) == [
            "config.json",
            "epochs.jsonl",
            "meta.json",
            "metrics.json",
        ]
        for file in copied.iterdir():
            assert file.read_bytes() == (out / "runs" / name / file.name).read_bytes()
        assert is_complete(copied)
    again = copy_records(out, dest)  # rerunning copies nothing
    assert again.copy == [] and sorted(again.present) == sorted(plan.copy)


def test_a_chosen_threshold_travels_with_its_run(tmp_path: Path) -> None:
    out = _grid_out(tmp_path)
    run = next(p for p in (out / "runs").iterdir() if is_complete(p))
    (run / "threshold.json").write_text('{"threshold": 0.3}', encoding="utf-8")
    copy_records(out, tmp_path / "docs")
    assert (tmp_path / "docs" / "runs" / run.name / "threshold.json").read_text() == '{"threshold": 0.3}'


def test_a_conflicting_complete_run_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    out, dest = _grid_out(tmp_path), tmp_path / "docs"
    last = sorted(p.name for p in (out / "runs").iterdir() if is_complete(p))[-1]
    copy_records(out, dest, names={last})
    (dest / "runs" / last / "metrics.json").write_text('{"selected_epoch": 1, "f1": 0.9}', encoding="utf-8")
    with pytest.raises(ArchiveError, match=rf"{last}.*differing: metrics.json"):
        copy_records(out, dest)
    # the conflict is the last run in order: the runs before it were not copied either
    assert sorted(p.name for p in (dest / "runs").iterdir()) == [last]


def test_a_partial_run_at_the_destination_is_superseded(tmp_path: Path) -> None:
    """Copied back into a grid's --out, a committed complete run replaces the partial one that a
    killed sitting left there (its records; its checkpoint is never read again)."""
    out, dest = _grid_out(tmp_path), tmp_path / "fresh"
    name = sorted(p.name for p in (out / "runs").iterdir() if is_complete(p))[0]
    partial = dest / "runs" / name
    partial.mkdir(parents=True)
    (partial / "epochs.jsonl").write_text('{"epoch": 0}\n', encoding="utf-8")
    for stale in ("checkpoint.pt", "best.safetensors", "threshold.json", "word_vectors.npy"):
        (partial / stale).write_bytes(b"from the killed sitting")
    (partial / "notes.txt").write_text("mine", encoding="utf-8")
    assert name in plan_copy(out, dest).copy
    copy_records(out, dest)
    assert (partial / "epochs.jsonl").read_text() == '{"epoch": 1}\n'
    # no weights or threshold of the unfinished training beside the copied metrics; others' files kept
    assert sorted(p.name for p in partial.iterdir() if p.name != ".lock") == [
        "config.json",
        "epochs.jsonl",
        "meta.json",
        "metrics.json",
        "notes.txt",
    ]


def test_a_partial_run_that_a_trainer_holds_is_not_touched(tmp_path: Path) -> None:
    from mhch.training.rundir import RunLockedError, run_lock

    out, dest = _grid_out(tmp_path), tmp_path / "fresh"
    name = sorted(p.name for p in (out / "runs").iterdir() if is_complete(p))[0]
    partial = dest / "runs" / name
    partial.mkdir(parents=True)
    (partial / "checkpoint.pt").write_bytes(b"training")
    with run_lock(partial), pytest.raises(RunLockedError):
        copy_records(out, dest, names={name})
    assert (partial / "checkpoint.pt").read_bytes() == b"training"


def test_a_copy_cut_short_leaves_an_incomplete_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out, dest = _grid_out(tmp_path), tmp_path / "docs"
    real = archive.write_bytes_atomic

    written: list[str] = []

    def record(path: Path, data: bytes) -> None:
        written.append(Path(path).name)
        real(path, data)

    monkeypatch.setattr(archive, "write_bytes_atomic", record)
    copy_records(out, tmp_path / "whole")
    assert written[-1] == "metrics.json" and written.count("metrics.json") == 2
    assert written[: written.index("metrics.json")] == ["config.json", "meta.json", "epochs.jsonl"]

    def dies_at_epochs(path: Path, data: bytes) -> None:
        if Path(path).name == "epochs.jsonl":
            raise OSError("disk full")
        real(path, data)

    monkeypatch.setattr(archive, "write_bytes_atomic", dies_at_epochs)
    with pytest.raises(OSError):
        copy_records(out, dest)
    assert not any(is_complete(p) for p in (dest / "runs").iterdir())


def test_a_complete_run_without_its_epochs_is_named(tmp_path: Path) -> None:
    out = _grid_out(tmp_path)
    run = next(p for p in (out / "runs").iterdir() if is_complete(p))
    (run / "epochs.jsonl").unlink()
    with pytest.raises(ArchiveError, match=rf"{run.name}: complete but without epochs.jsonl"):
        plan_copy(out, tmp_path / "docs")


@pytest.mark.parametrize("where", ["dest", "dest/runs", "dest/runs/RUN"])
def test_a_file_in_the_way_is_named_before_anything_is_written(tmp_path: Path, where: str) -> None:
    out = _grid_out(tmp_path)
    last = sorted(p.name for p in (out / "runs").iterdir() if is_complete(p))[-1]
    obstacle = tmp_path / where.replace("RUN", last)
    obstacle.parent.mkdir(parents=True, exist_ok=True)
    obstacle.write_text("x", encoding="utf-8")
    with pytest.raises(ArchiveError, match=rf"{obstacle} is a file"):
        copy_records(out, tmp_path / "dest")
    if where == "dest/runs/RUN":
        assert [p.name for p in (tmp_path / "dest" / "runs").iterdir()] == [last]


def test_source_and_destination_must_not_nest(tmp_path: Path) -> None:
    out = _grid_out(tmp_path)
    for dest in (out, out / "runs", out / "runs" / "deeper"):
        with pytest.raises(ArchiveError, match="same directory|inside"):
            plan_copy(out, dest)
    nested = _grid_out(tmp_path / "top" / "runs")  # top/runs/out: a "run" of top
    with pytest.raises(ArchiveError, match="inside"):
        plan_copy(nested, tmp_path / "top")
    with pytest.raises(ArchiveError, match="holds run directories itself"):
        plan_copy(out / "runs", tmp_path / "docs")


def test_records_resume_a_grid_on_a_fresh_output_directory(tmp_path: Path) -> None:
    """Train a tiny grid, keep only its records, copy them into a new --out: the grid there has
    nothing left to run, and its report holds the same metrics."""
    grid = tmp_path / "g.toml"
    grid.write_text(
        '[grid]\nname = "tiny"\ndatasets = ["synth"]\nmodels = ["logreg"]\nseeds = [0, 1]\n'
        "[overrides]\nepochs = 1\nmax_steps_per_epoch = 2\n",
        encoding="utf-8",
    )
    runner = CliRunner()
    reproduce = ["reproduce", "--grid", str(grid), "--jobs", "1", "--out"]
    first = runner.invoke(app, [*reproduce, str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    kept = runner.invoke(app, ["records", str(tmp_path / "a"), str(tmp_path / "kept"), "--grid", str(grid)])
    assert kept.exit_code == 0 and "copied 2 run(s)" in kept.output, kept.output
    back = runner.invoke(app, ["records", str(tmp_path / "kept"), str(tmp_path / "b")])
    assert back.exit_code == 0, back.output
    second = runner.invoke(app, [*reproduce, str(tmp_path / "b")])
    assert "2 runs: 2 were already complete, 0 ran here" in second.output, second.output
    for run in (tmp_path / "a" / "runs").iterdir():
        metrics = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
        assert json.loads((tmp_path / "b" / "runs" / run.name / "metrics.json").read_text()) == metrics
    other = tmp_path / "other.toml"
    other.write_text(grid.read_text().replace("seeds = [0, 1]", "seeds = [5]"), encoding="utf-8")
    none = runner.invoke(app, ["records", str(tmp_path / "a"), str(tmp_path / "c"), "--grid", str(other)])
    assert "copied 0 run(s)" in none.output, none.output  # another grid's runs stay behind
    assert "1 of the grid's runs are not under" in none.output


@pytest.mark.parametrize(
    ("content", "why"),
    [
        ('{"f1": 0.4', "not valid JSON"),
        ('{"f1": 0.4}', "no selected_epoch"),
        ("[1, 2]", "holds [1, 2], not an object"),
    ],
)
def test_a_damaged_metrics_file_is_named_not_counted_as_in_flight(
    tmp_path: Path, content: str, why: str
) -> None:
    out = _grid_out(tmp_path)
    run = sorted(p for p in (out / "runs").iterdir() if is_complete(p))[0]
    (run / "metrics.json").write_text(content, encoding="utf-8")
    plan = plan_copy(out, tmp_path / "docs")
    assert len(plan.copy) == 1 and len(plan.incomplete) == 1  # the in-flight one
    assert (
        len(plan.damaged) == 1
        and plan.damaged[0].startswith(f"{run.name}: metrics.json")
        and why in plan.damaged[0]
    )
    result = CliRunner().invoke(app, ["records", str(out), str(tmp_path / "docs")])
    assert result.exit_code == 0, result.output
    assert f"warning: {run.name}: metrics.json" in result.stderr and "1 incomplete run(s)" in result.stderr
