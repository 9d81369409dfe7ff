"""The committed run records under docs/results/ are what every report there rebuilds from, so git
must track them: a .gitignore rule that swallows them (as a bare ``runs/`` once did) fails here,
and so does a weight or checkpoint file among them."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from mhch.experiments.archive import RECORD_FILES

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
SMALL_FILES = set(RECORD_FILES)  # what `mhch records` copies


def _git(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=False)


@pytest.fixture(scope="module")
def in_git() -> None:
    if shutil.which("git") is None or _git("rev-parse", "--git-dir").returncode != 0:
        pytest.skip("not a git checkout")


def test_run_records_under_docs_results_are_not_ignored(in_git: None) -> None:
    probe = "docs/results/any-grid/runs/dami-clothing-fold0-seed0-abc/metrics.json"
    assert _git("check-ignore", "-q", probe).returncode == 1, f"{probe} is git-ignored"
    # the root output directory of `mhch reproduce --out runs/...` stays ignored
    assert _git("check-ignore", "-q", "runs/lfl/runs/x/metrics.json").returncode == 0


def test_committed_run_directories_hold_only_the_small_files() -> None:
    for run in RESULTS.glob("*/runs/*"):
        if run.is_dir():
            extra = {p.name for p in run.iterdir()} - SMALL_FILES
            where = run.relative_to(ROOT)
            assert not extra, f"{where} holds {sorted(extra)}: commit only {sorted(SMALL_FILES)}"


@pytest.mark.parametrize("grid", sorted(RESULTS.glob("grid-*.toml")), ids=lambda p: p.name)
def test_every_committed_grid_file_plans(grid: Path) -> None:
    """The grids docs/results.md tells readers to run parse and expand (data presence aside), so a
    typo in one fails here rather than at `mhch reproduce`."""
    from mhch.experiments.grid import expand, load_grid

    runs = expand(load_grid(grid), is_available=lambda _name: True).runs
    assert runs, f"{grid.name} plans no run"
