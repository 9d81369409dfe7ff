"""benchmarks/bench_contention.py on tiny settings: both parts end to end (a few loop iterations;
logreg on 60 synthetic dialogues, 2 steps an epoch), the JSON it writes, and its grid file."""

from __future__ import annotations

import importlib
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="module")
def bench() -> Iterator[ModuleType]:
    # Imported by name from a sys.path entry, not from a file location: spawned workers get the
    # parent's sys.path and must import the module again to find machine_worker / timed_train.
    sys.path.insert(0, str(BENCHMARKS))
    try:
        yield importlib.import_module("bench_contention")
    finally:
        sys.path.remove(str(BENCHMARKS))
        sys.modules.pop("bench_contention", None)


def _positive(value: float) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0


def test_grid_file_is_a_valid_grid_of_two_seeds(bench: ModuleType, tmp_path: Path) -> None:
    from mhch.experiments.grid import expand, load_grid

    path = tmp_path / "g.toml"
    path.write_text(
        bench.grid_toml("rssn", "makeup2", 3, 2, 32, max_steps_per_epoch=5, params={"rnn_dim": 4}),
        encoding="utf-8",
    )
    spec = load_grid(path)
    assert spec.grid.models == ["rssn"] and spec.grid.folds == [3] and spec.grid.seeds == [0, 1]
    assert spec.overrides == {"epochs": 2, "batch_size": 32, "max_steps_per_epoch": 5}
    assert spec.params == {"rssn": {"rnn_dim": 4}}
    runs = expand(spec.narrowed(seeds=[1]), is_available=lambda _: True, original_split=lambda _: False)
    assert [r.config.seed for r in runs.runs] == [1]


def test_overlap_and_verdict(bench: ModuleType) -> None:
    assert bench.overlap([{"start": 0, "end": 10}, {"start": 0, "end": 10}]) == 1.0
    assert bench.overlap([{"start": 0, "end": 10}, {"start": 5, "end": 15}]) == 0.5
    assert bench.overlap([{"start": 0, "end": 1}, {"start": 2, "end": 3}]) == 0.0
    machine = {
        "summary": {
            "matmul": {"ratio_wall": 1.02, "ratio_cpu": 1.01},
            "memory": {"ratio_wall": 1.10, "ratio_cpu": 1.03},
        }
    }
    grid = {"summary": {"epoch_mean_s_ratio": 1.14, "cpu_s_ratio": 1.09}}
    loose = bench.verdict(machine, grid, 0.05)
    assert loose["holds"] and not loose["holds_cpu"]  # 1.14 <= 1.10 * 1.05; 1.09 > 1.03 * 1.05
    assert loose["machine_contention"] == 1.10 and loose["machine_cpu_contention"] == 1.03
    assert not bench.verdict(machine, grid, 0.0)["holds"]
    assert bench.verdict(None, grid, 0.05) is None


@pytest.mark.slow  # seven spawned processes, each importing torch (the grid's also the trainer)
def test_both_parts_end_to_end(bench: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mhch.data.readers.jsonl import write_jsonl
    from mhch.data.synth import generate_dialogues

    data = tmp_path / "tiny.jsonl"
    write_jsonl(generate_dialogues(60, seed=0), data)
    out = tmp_path / "out.json"
    argv = ["--model", "logreg", "--data", str(data), "--epochs", "1", "--batch-size", "8"]
    argv += ["--max-steps-per-epoch", "2", "--matmul-iters", "2", "--memory-iters", "2", "--memory-mb", "1"]
    argv += ["--machine-repeats", "1", "--json", str(out)]
    assert bench.main(argv) == 0
    payload = json.loads(out.read_text(encoding="utf-8"))

    for kind in ("matmul", "memory"):
        row = payload["machine"]["summary"][kind]
        for key in ("alone_wall_s", "alone_cpu_s", "concurrent_wall_s", "ratio_wall", "ratio_cpu"):
            assert _positive(row[key]), (kind, key, row[key])
        assert len(payload["machine"]["alone"][kind]) == 1
        assert len(payload["machine"]["concurrent"][kind][0]) == 2  # two processes at once

    grid = payload["grid"]
    assert [r["seed"] for r in grid["runs"]] == [0, 1]
    assert [r["jobs"] for r in grid["alone"]] == [1, 1] and [r["jobs"] for r in grid["jobs2"]] == [2, 2]
    for run in grid["runs"]:
        for key in ("epoch_mean_s_ratio", "wall_s_ratio", "cpu_s_ratio", "alone_epoch_mean_s"):
            assert _positive(run[key]), (key, run[key])
    for record in grid["alone"] + grid["jobs2"]:
        assert len(record["epoch_s"]) == 1 and record["steps_per_epoch"] == [2]
        assert record["wall_s"] >= record["epoch_s"][0] > 0  # the epoch is part of the run
    # the same cell in both setups: one run name per seed
    assert [r["run"] for r in grid["alone"]] == [r["run"] for r in grid["jobs2"]]
    assert 0.0 <= grid["summary"]["overlap"] <= 1.0
    assert {"grid_epoch_ratio", "machine_contention", "holds", "holds_cpu"} <= set(payload["verdict"])
    assert payload["load_start"] and payload["load_end"] and payload["torch"]
    assert payload["work_dir"] is None  # without --keep the run directories are removed
    printed = capsys.readouterr().out
    assert "machine contention" in printed and "grid contention" in printed and "criterion" in printed


def test_a_missing_dataset_is_an_error_not_a_traceback(
    bench: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "nothing.jsonl"
    assert bench.main(["--skip-machine", "--model", "logreg", "--data", str(missing)]) == 1
    err = capsys.readouterr().err
    assert "error:" in err and "nothing.jsonl" in err and "Traceback" not in err
