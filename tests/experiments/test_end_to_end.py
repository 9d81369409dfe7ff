"""`mhch reproduce` end to end with the real trainer on a tiny grid (60 synthetic dialogues
in a JSONL file, 2 models x 2 seeds, 1 epoch of 2 steps), through local worker processes
and through a local Ray instance: both must write the same report, holding the runs' own
numbers."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mhch.cli.main import app

TINY = {"embedding_dim": 8, "rnn_dim": 4, "dense_dim": 8, "attention_size": 4, "heads": 1, "ff_dim": 8}
GRID = f"""
[grid]
name = "tiny"
datasets = ["DATA"]
models = ["rssn", "cem-rssn-full"]
folds = [0]
seeds = [0, 1]

[overrides]
epochs = 1
batch_size = 8
max_steps_per_epoch = 2

[params.rssn]
{chr(10).join(f"{k} = {v}" for k, v in TINY.items())}

[params.cem-rssn-full]
pre_epochs = 0
backbone = {{ {", ".join(f"{k} = {v}" for k, v in TINY.items())} }}
"""


def _reproduce(grid: Path, out: Path, *extra: str) -> str:
    # One worker: on the shared 2-core machine a second one costs more (imports) than it saves;
    # parallel workers are tested with a fake worker in test_executors.py.
    args = ["reproduce", "--grid", str(grid), "--out", str(out), "--jobs", "1", *extra]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mhch.data.readers.jsonl import write_jsonl
    from mhch.data.synth import generate_dialogues

    folder = tmp_path_factory.mktemp("grid")
    # Few dialogues keep the evaluation passes short; synthetic ones need no data directory.
    write_jsonl(generate_dialogues(60, seed=0), folder / "tiny.jsonl")
    path = folder / "tiny.toml"
    path.write_text(GRID.replace("DATA", str(folder / "tiny.jsonl")), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def local_out(grid_file: Path) -> Path:
    out = grid_file.parent / "local"
    output = _reproduce(grid_file, out)
    assert "4 runs: 0 were already complete, 4 ran here, 0 failed" in output
    # CliRunner's stdout is no terminal: one plain progress line per finished run.
    finished = [line for line in output.splitlines() if line.startswith("run ") and " done in " in line]
    assert len(finished) == 4 and {line.split()[1] for line in finished} == {
        run.name for run in (out / "runs").iterdir()
    }
    assert finished[-1].split(" | ")[1] == "done 4/4"
    return out


def _metrics(out: Path) -> dict[str, dict[str, float]]:
    return {
        run.name: json.loads((run / "metrics.json").read_text(encoding="utf-8"))
        for run in sorted((out / "runs").iterdir())
    }


def test_report_holds_the_numbers_of_the_runs(local_out: Path) -> None:
    runs = _metrics(local_out)
    assert len(runs) == 4 and all(m["selected_epoch"] == 1 for m in runs.values())
    report = (local_out / "report.md").read_text(encoding="utf-8")
    assert (local_out / "fig4_tiny.jsonl.png").read_bytes()[:4] == b"\x89PNG"

    # Every run's F1 and IC (in %) in the list of runs, and the per-model mean in the summary table.
    for name, m in runs.items():
        row = next(line for line in report.splitlines() if line.startswith(f"| `{name}` |"))
        assert f"| {100 * m['f1']:.1f} |" in row and row.endswith(f"| {100 * m['ic']:.1f} |")
    for model, label in (("rssn", "RSSN"), ("cem-rssn-full", "CEM-RSSN(full)")):
        f1 = [100 * m["f1"] for name, m in runs.items() if name.startswith(f"{model}-tiny")]
        mean = sum(f1) / 2
        # the label names the grid's model params, e.g. "RSSN (attention_size=4, ...)"
        row = next(line for line in report.splitlines() if line.startswith(f"| tiny.jsonl | {label} ("))
        assert re.search(rf"\| 2 \| [0-2]/2 \| 1 \| {mean:.1f}", row)  # n, degenerate, selected epoch

    # CEM records its backbone's mode, so the report labels both rows with it.
    metas = [json.loads((run / "meta.json").read_text()) for run in (local_out / "runs").iterdir()]
    assert {m["model_mode"] for m in metas} == {"faithful"}
    cem_row = next(line for line in report.splitlines() if line.startswith("| tiny.jsonl | CEM-RSSN(full) ("))
    assert "pre_epochs=0) | paper preset, faithful |" in cem_row

    # Fig. 4 table: RSSN vs CEM-RSSN(full), IC means from the runs.
    ic = {
        model: [100 * m["ic"] for n, m in runs.items() if n.startswith(f"{model}-tiny")]
        for model in ("rssn", "cem-rssn-full")
    }
    fig4 = report.split("## Fig. 4")[1]
    ic_row = next(line for line in fig4.splitlines() if line.startswith("| IC |"))
    assert f"| {sum(ic['rssn']) / 2:.1f}" in ic_row and f"| {sum(ic['cem-rssn-full']) / 2:.1f}" in ic_row


def test_a_second_invocation_skips_the_complete_runs(grid_file: Path, local_out: Path) -> None:
    before = _metrics(local_out)
    output = _reproduce(grid_file, local_out)
    assert "4 runs: 4 were already complete, 0 ran here" in output
    assert _metrics(local_out) == before
    # OUT/reproduce-log.jsonl: what the call that ran something was asked, and how each run ended
    # (the second call ran nothing, so it adds no line)
    (logged,) = [json.loads(line) for line in (local_out / "reproduce-log.jsonl").read_text().splitlines()]
    assert logged["grid_source"] == str(grid_file) == logged["options"]["grid"]
    assert logged["options"]["jobs"] == 1 and logged["options"]["profile"] is None
    assert logged["grid"]["grid"]["models"] == ["rssn", "cem-rssn-full"]
    assert logged["runs"] == 4 and logged["already_complete"] == 0 and logged["code_version"]
    assert sorted(r["run"] for r in logged["ran"]) == sorted(before)
    assert {r["status"] for r in logged["ran"]} == {"done"}


def test_a_setting_that_cannot_start_stops_the_grid_before_any_run(grid_file: Path, tmp_path: Path) -> None:
    """Without pre_epochs = 0, CEM's one epoch is all pretraining: every run of it would fail
    after the others trained; the whole grid is refused at once, dry run included."""
    bad = tmp_path / "bad.toml"
    bad.write_text(grid_file.read_text().replace("pre_epochs = 0\n", ""), encoding="utf-8")
    for extra in ((), ("--dry-run", "--no-calibrate")):
        args = ["reproduce", "--grid", str(bad), "--out", str(tmp_path / "o"), "--jobs", "1", *extra]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 2, result.output
        assert "1 setting(s) or run(s) cannot start, nothing was run" in result.output
        assert "cem-rssn-full (backbone=" in result.output and "all are pretraining" in result.output
    assert not (tmp_path / "o" / "runs").exists() or not any((tmp_path / "o" / "runs").iterdir())


def test_dry_run_lists_the_grid_and_its_cost(grid_file: Path, tmp_path: Path) -> None:
    output = _reproduce(grid_file, tmp_path / "dry", "--dry-run", "--no-calibrate")
    assert "grid" in output and "4 runs to do (0 complete), 8 training steps" in output
    assert "estimate source: table" in output
    assert not (tmp_path / "dry").exists()  # a dry run writes nothing


def test_ray_executor_writes_the_same_report(grid_file: Path, local_out: Path) -> None:
    ray_out = grid_file.parent / "ray"
    output = _reproduce(grid_file, ray_out, "--executor", "ray")
    assert "4 ran here, 0 failed" in output
    assert _metrics(ray_out) == _metrics(local_out)
    assert (ray_out / "report.md").read_text(encoding="utf-8") == (local_out / "report.md").read_text(
        encoding="utf-8"
    )


def test_a_run_directory_trained_on_other_data_stops_the_grid(
    grid_file: Path, local_out: Path, tmp_path: Path
) -> None:
    """A complete run whose data file was edited since would be reported beside new runs."""
    import shutil

    out = tmp_path / "edited"
    shutil.copytree(local_out / "runs", out / "runs")
    victim = sorted((out / "runs").iterdir())[0]
    meta = json.loads((victim / "meta.json").read_text())
    args = ["reproduce", "--grid", str(grid_file), "--out", str(out), "--dry-run", "--no-calibrate"]
    # other bytes, the same dialogues (the file saved again with CRLF, say): still the run's data
    (victim / "meta.json").write_text(json.dumps(meta | {"data_fingerprint": "0" * 64}))
    resaved = CliRunner().invoke(app, args)
    assert resaved.exit_code == 0 and "trained on other data" not in resaved.output, resaved.output
    edited = meta | {"data_fingerprint": "0" * 64, "data_content_digest": "1" * 64}
    (victim / "meta.json").write_text(json.dumps(edited))
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert f"{victim.name}: its complete run trained on other data" in result.output
    assert "000000000000 -> " in result.output
