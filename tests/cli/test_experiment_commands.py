"""`mhch reproduce` and `mhch report`: arguments, exit codes and one-line errors (the work
itself is tested in tests/experiments)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mhch.cli.main import app

# The report tests' fake run directories (tests/ has no packages, so add their folder).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from fake_runs import write_report_grid  # noqa: E402

from mhch.experiments.report import build_report  # noqa: E402


@pytest.fixture(scope="module")
def grid_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report") / "out"
    write_report_grid(out)
    return out


def test_cli_turns_grid_errors_into_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[grid]\ndatasets = ["synth"]\nmodels = ["nosuchmodel"]\n', encoding="utf-8")
    runner = CliRunner()
    result = runner.invoke(app, ["reproduce", "--grid", str(bad), "--dry-run", "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "error:" in result.output and "bad.toml" in result.output and "nosuchmodel" in result.output
    assert "Traceback" not in result.output
    wrong = runner.invoke(app, ["reproduce", "--profile", "quick", "--seeds", "x", "--dry-run"])
    assert wrong.exit_code == 2 and "--seeds takes integers" in wrong.output
    good = tmp_path / "good.toml"
    good.write_text('[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\n', encoding="utf-8")
    executor = runner.invoke(
        app, ["reproduce", "--grid", str(good), "--executor", "slurm", "--out", str(tmp_path)]
    )
    assert executor.exit_code == 2 and "unknown executor 'slurm'" in executor.output


def test_report_command(grid_out: Path, tmp_path: Path) -> None:
    built = build_report(grid_out)
    runner = CliRunner()
    before = built.path.read_text(encoding="utf-8")
    done = runner.invoke(app, ["report", str(grid_out)])
    assert done.exit_code == 0, done.output
    assert "15 runs, 3 figures" in done.output
    assert built.path.read_text(encoding="utf-8") == before  # rebuilt from the same runs: same report
    missing = runner.invoke(app, ["report", str(tmp_path / "nothing")])
    assert missing.exit_code == 2
    assert "no runs/ directory" in missing.output
    # the runs/ folder itself, or one run, given instead of the folder above: say which to give
    runs = grid_out / "runs"
    inside = runner.invoke(app, ["report", str(runs)])
    assert inside.exit_code == 2 and f"`mhch report {grid_out}`" in inside.output
    one = runner.invoke(app, ["report", str(next(runs.iterdir()))])
    assert one.exit_code == 2 and "is one run directory" in one.output
    elsewhere = runner.invoke(app, ["report", str(grid_out), "--out", str(tmp_path / "rebuilt")])
    assert elsewhere.exit_code == 0, elsewhere.output
    assert f"report: {tmp_path / 'rebuilt' / 'report.md'} (15 runs, 3 figures)" in " ".join(
        elsewhere.output.split()
    )
    assert built.path.read_text(encoding="utf-8") == before  # the records folder's own report untouched


def test_dry_run_shows_each_setting_by_its_run_directory_hash(tmp_path: Path) -> None:
    grid = tmp_path / "g.toml"
    grid.write_text(
        '[grid]\ndatasets = ["synth"]\nmodels = ["logreg"]\nseeds = [0, 1]\n[overrides]\nepochs = 1\n',
        encoding="utf-8",
    )
    from mhch.experiments.grid import expand, load_grid
    from mhch.training.identity import config_hash, identity

    config = expand(load_grid(grid), is_available=lambda _name: True).runs[0].config
    out = tmp_path / "o"
    result = CliRunner().invoke(
        app, ["reproduce", "--grid", str(grid), "--out", str(out), "--dry-run", "--no-calibrate"]
    )
    assert result.exit_code == 0, result.output
    assert f"setting {config_hash(config)}: " + '{"epochs": 1}' in result.output
    assert identity(config) == {"epochs": 1}
    assert "2 runs to do (0 complete)" in result.output
    assert not out.exists()  # a dry run writes nothing


def test_dry_run_rows_keep_their_whole_model_names_on_an_80_column_terminal(tmp_path: Path) -> None:
    grid = tmp_path / "g.toml"
    grid.write_text(
        '[grid]\ndatasets = ["synth"]\nmodels = ["logreg", "rssn-cem-backbone"]\n[overrides]\nepochs = 1\n',
        encoding="utf-8",
    )
    args = ["reproduce", "--grid", str(grid), "--out", str(tmp_path / "o"), "--dry-run", "--no-calibrate"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "│ rssn-cem-backbone │" in result.output and "│ logreg" in result.output


def test_a_time_budget_leaves_the_runs_that_would_end_past_it(tmp_path: Path) -> None:
    grid = tmp_path / "g.toml"
    grid.write_text(
        '[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\nseeds = [0, 1]\n[overrides]\nepochs = 1\n',
        encoding="utf-8",
    )
    runner = CliRunner()
    args = ["reproduce", "--grid", str(grid), "--out", str(tmp_path / "o"), "--jobs", "1"]
    forecast = runner.invoke(app, [*args, "--dry-run", "--no-calibrate", "--time-budget", "1s"])
    assert forecast.exit_code == 0, forecast.output
    assert "within --time-budget 0:01: 0 of the 2 runs to do would start" in forecast.output
    assert "2 alone take(s) longer than the budget and never start under it" in forecast.output
    short = runner.invoke(app, [*args, "--no-calibrate", "--time-budget", "1s"])
    assert short.exit_code == 0, short.output
    assert "2 runs: 0 were already complete, 0 ran here, 0 failed, 2 not started" in short.output
    assert "2 run(s) are expected to take longer than the whole --time-budget 1s" in short.output
    assert "goes on with them" not in short.output  # a later call with this budget would not either
    assert not list((tmp_path / "o" / "runs").glob("*/metrics.json"))
    bare = runner.invoke(app, [*args, "--time-budget", "90"])
    assert bare.exit_code == 2 and "--time-budget: '90' is not a duration" in bare.output


def test_the_dry_run_says_what_is_left_of_runs_that_resume(tmp_path: Path) -> None:
    """A partial run (epochs.jsonl, no metrics.json) is priced whole in the table; the line after
    says how much of the work is left once it resumes from its last epoch."""
    grid = tmp_path / "g.toml"
    grid.write_text(
        '[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\nseeds = [0]\n[overrides]\nepochs = 4\n',
        encoding="utf-8",
    )
    args = ["reproduce", "--grid", str(grid), "--out", str(tmp_path / "o"), "--dry-run", "--no-calibrate"]
    fresh = CliRunner().invoke(app, args)
    assert fresh.exit_code == 0 and "resume from their last epoch" not in fresh.output, fresh.output
    from mhch.experiments.grid import load_grid
    from mhch.experiments.runner import plan_grid

    (planned,) = plan_grid(load_grid(grid), tmp_path / "o").runs
    planned.run_dir.mkdir(parents=True)
    (planned.run_dir / "epochs.jsonl").write_text(
        "".join(json.dumps({"epoch": e, "seconds": 1.0, "steps": 1}) + "\n" for e in (1, 2, 3))
    )
    resumed = CliRunner().invoke(app, args)
    assert resumed.exit_code == 0, resumed.output
    assert "1 of them resume from their last epoch: about" in resumed.output
