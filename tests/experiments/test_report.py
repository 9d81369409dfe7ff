"""The report, built from fake run directories whose numbers are known."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from fake_runs import write_report_grid, write_run
from scipy import stats as scipy_stats

from mhch.experiments.report import ReportError, ReportResult, build_report, load_runs

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _row(report: str, *starts: str) -> str:
    """The first table row whose leading cells are ``starts``."""
    prefix = "| " + " | ".join(starts) + " |"
    rows = [line for line in report.splitlines() if line.startswith(prefix)]
    assert rows, f"no row starting with {prefix!r}"
    return rows[0]


def _cells(row: str) -> list[str]:
    return [c.strip() for c in row.strip("|").split("|")]


@pytest.fixture(scope="module")
def grid_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report") / "out"
    write_report_grid(out)
    return out


@pytest.fixture(scope="module")
def built(grid_out: Path) -> ReportResult:
    return build_report(grid_out)


def test_tables_hold_means_and_stds_over_runs_beside_the_paper(built: ReportResult) -> None:
    result = built
    report = result.path.read_text(encoding="utf-8")
    assert result.n_runs == 15 and result.n_incomplete == 1
    assert "1 incomplete run(s) are left out" in report

    # Table 3, Makeup2 block: n, F1, Mac.F1, GT-I, GT-II, GT-III. RSSN F1 60/62/64 -> 62.0 ± 2.0.
    rssn = _cells(_row(report, "RSSN", "ours"))
    assert rssn[2:4] == ["faithful", "public-subset"]
    assert rssn[4:12] == ["0", "–", "–", "–", "–", "–", "–", "–"]  # no Clothes runs
    # n, degenerate, selected epoch (3, 5, 7), F1, Mac.F1
    assert rssn[12:17] == ["3", "0/3", "5.0 (3-7)", "62.0 ± 2.0", "50.0 ± 0.0"]
    paper = _cells(_row(report, "RSSN", "paper"))
    assert paper[2:4] == ["as published", "original 8:1:1"]
    assert paper[12:20] == ["", "", "", "63.5", "80.2", "74.9", "76.5", "77.7"]
    # CEM-RSSN(full): only the 3 main-grid runs (eta_c = 0.01), not the sweep's F1 of 10 and 20.
    cem = _cells(_row(report, "CEM-RSSN(full)", "ours"))
    assert cem[2] == "paper preset, faithful"
    assert cem[12:17] == ["3", "0/3", "1", "64.0 ± 0.0", "50.0 ± 0.0"]
    assert _cells(_row(report, "CEM-RSSN(full)", "paper"))[15] == "64.8"

    # Table 1 uses DAMI's Macro F1 (macro_f1_dami), not sklearn's.
    dami = _cells(_row(report, "DAMI", "ours"))
    assert dami[4:9] == ["2", "0/2", "1", "66.0 ± 0.0", "80.0 ± 0.0"]
    assert _cells(_row(report, "CEM-DAMI(C)", "ours"))[4:7] == ["2", "1/2", "1"]  # one degenerate run
    assert _cells(_row(report, "CEM-DAMI(C)", "paper"))[7:12] == ["67.5", "79.7", "69.7", "77.6", "81.5"]

    # Other datasets: the synth run alone.
    synth = _cells(_row(report, "synth", "RSSN"))
    assert synth[4:8] == ["1", "0/1", "1", "30.0"]


def test_ic_table_and_ttests_match_scipy(built: ReportResult) -> None:
    report = built.path.read_text(encoding="utf-8")
    # Table 4: DAMI IC 58/60 -> 59.0 ± 1.4; paper 59.0 (Clothing) and 56.6 (Makeup1).
    ic_rows = [line for line in report.split("## Table 4")[1].splitlines() if line.startswith("| DAMI |")]
    assert _cells(ic_rows[0])[4:8] == ["2", "0/2", "1", "59.0 ± 1.4"]
    assert _cells(ic_rows[1])[4:12] == ["", "", "", "59.0", "", "", "", "56.6"]

    # Fig. 4 table: IC of RSSN (60, 62, 67) vs CEM (50, 55, 52), in %.
    fig4 = report.split("## Fig. 4")[1].split("## Fig. 3")[0]
    ic = _cells(_row(fig4, "IC"))
    student = scipy_stats.ttest_ind([60, 62, 67], [50, 55, 52], equal_var=True)
    welch = scipy_stats.ttest_ind([60, 62, 67], [50, 55, 52], equal_var=False)
    paired = scipy_stats.ttest_rel([60, 62, 67], [50, 55, 52])
    assert ic[1:4] == ["63.0 ± 3.6", "52.3 ± 2.5", "-10.7"]
    assert ic[4] == f"t = {student.statistic:.2f}, p = {student.pvalue:.3f}"
    assert ic[5] == f"t = {welch.statistic:.2f}, p = {welch.pvalue:.3f}"
    assert ic[6] == f"t = {paired.statistic:.2f}, p = {paired.pvalue:.3f}, 3 pairs"
    assert welch.pvalue != pytest.approx(student.pvalue)  # the two tests really differ here
    # GT-II is 0.5 in every run: no variance, so no test rather than a NaN
    assert _cells(_row(fig4, "GT-II"))[4:7] == ["n/a", "n/a", "n/a"]


def test_every_cem_rssn_variant_run_gets_t_tests_against_rssn(built: ReportResult) -> None:
    report = built.path.read_text(encoding="utf-8")
    section = report.split("## Table 3")[1].split("## Table 4")[0]
    # only CEM-RSSN(full) ran in the fixture: one table, with IC and Mac.F1 beside Table 3's metrics
    assert section.count("Two-sided t-tests, RSSN vs") == 1
    tests = section.split("Two-sided t-tests, RSSN vs CEM-RSSN(full) on Makeup2:")[1]
    student = scipy_stats.ttest_ind([60, 62, 67], [50, 55, 52], equal_var=True)
    assert _cells(_row(tests, "IC"))[4] == f"t = {student.statistic:.2f}, p = {student.pvalue:.3f}"
    assert _cells(_row(tests, "Mac.F1"))[1:3] == ["50.0 ± 0.0", "50.0 ± 0.0"]


def test_figures_are_written_as_png(built: ReportResult, grid_out: Path) -> None:
    result = built
    names = sorted(p.name for p in result.figures)
    assert names == ["fig3_eta_c_cem-rssn-full.png", "fig4_dami_clothing.png", "fig4_makeup2.png"]
    for path in result.figures:
        data = path.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000
        assert f"]({path.name})" in result.path.read_text(encoding="utf-8")
    assert not list(grid_out.glob(".*"))  # no temporary files left behind

    # Fig. 3 table: eta_c 0 / 0.01 / 1 with the sweep's F1.
    report = result.path.read_text(encoding="utf-8")
    sweep = report.split("## Fig. 3")[1]
    assert _cells(_row(sweep, "Makeup2", "0"))[1:6] == ["0", "2", "0/2", "1", "10.0 ± 0.0"]
    assert _cells(_row(sweep, "Makeup2", "0.01"))[2:6] == ["3", "0/3", "1", "64.0 ± 0.0"]
    assert _cells(_row(sweep, "Makeup2", "1"))[2:6] == ["2", "0/2", "1", "20.0 ± 0.0"]
    # and whether F1 moves with eta_c: 7 runs at 3 values, the values' runs equal (ANOVA F = inf)
    f1_trend = _cells(_row(sweep, "Makeup2", "F1"))
    rho = scipy_stats.spearmanr([0, 0, 0.01, 0.01, 0.01, 1, 1], [10, 10, 64, 64, 64, 20, 20])
    assert f1_trend[2:6] == ["7", "3", f"{rho.statistic:+.2f}", f"{rho.pvalue:.3f}"]
    assert f1_trend[6:8] == ["inf", "0.00e+00"]


def test_runs_in_different_settings_are_not_pooled(tmp_path: Path) -> None:
    make_run = write_run
    out = tmp_path / "out"
    make_run(out, "rssn", "makeup2", 0, {"f1": 0.2}, epochs=1)
    make_run(out, "rssn", "makeup2", 0, {"f1": 0.6}, epochs=80)
    report = build_report(out).path.read_text(encoding="utf-8")
    rows = [_cells(r) for r in report.splitlines() if re.match(r"\| RSSN \[[0-9a-f]{8}\] \| ours", r)]
    assert sorted(r[15] for r in rows) == ["20.0", "60.0"]


def test_settings_table_flags_a_reduced_epoch_budget(tmp_path: Path) -> None:
    out = tmp_path / "out"
    write_run(out, "rssn", "makeup2", 0, {"f1": 0.2}, epochs=40)
    write_run(out, "cem-rssn-full", "makeup2", 0, {"f1": 0.3}, epochs=80, params={"pre_epochs": 10})
    report = build_report(out).path.read_text(encoding="utf-8")
    settings = report.split("## Training settings", 1)[1].split("## All runs", 1)[0]
    rssn = _cells(_row(settings, "RSSN", "Makeup2"))
    assert rssn[3:10] == ["1", "**40** (documented 80)", "16", "0.001", "0", "all", "0.5"]
    assert rssn[10] == "–"
    cem = _cells(_row(settings, "CEM-RSSN(full)", "Makeup2"))
    assert cem[4] == "80" and cem[10] == "pre_epochs=10"
    assert rssn[11] == cem[11] == "–"  # dataset vectors, no extra data: nothing to say


def test_settings_table_names_the_vectors_and_extra_data(tmp_path: Path) -> None:
    out = tmp_path / "out"
    write_run(out, "rssn", "makeup2", 0, {"f1": 0.2}, word_vectors="word2vec")
    report = build_report(out).path.read_text(encoding="utf-8")
    settings = report.split("## Training settings", 1)[1].split("## All runs", 1)[0]
    assert _cells(_row(settings, "RSSN", "Makeup2"))[11] == 'word_vectors="word2vec"'


def test_table_3_says_which_rows_trained_on_extra_dialogues(tmp_path: Path) -> None:
    """A row with SSA dialogues (silver labels above all) sits beside the paper's: its Source cell
    says what it added, so it never passes for a run on the paper's data alone."""
    import json

    out = tmp_path / "out"
    for seed, (extra, labels) in enumerate(
        [(None, None), ("ssa-makeup-train", None), ("ssa-makeup-train", "silver")]
    ):
        run = write_run(out, "rssn", "makeup2", seed, {"f1": 0.2}, params={"s": seed})
        config = json.loads((run / "config.json").read_text())
        config |= {"extra_train": extra, "extra_train_labels": labels}
        (run / "config.json").write_text(json.dumps(config))
    report = build_report(out).path.read_text(encoding="utf-8")
    table3 = report.split("## Table 3", 1)[1].split("## ", 1)[0]
    sources = sorted(_cells(line)[1] for line in table3.splitlines() if line.startswith("| RSSN"))
    assert sources == [
        "ours",
        "ours, + ssa-makeup-train dialogues (no handoff labels)",
        "ours, + ssa-makeup-train dialogues (silver handoff labels)",
        "paper",
    ]


def test_a_broken_run_directory_is_reported_not_fatal(tmp_path: Path) -> None:
    make_run = write_run
    out = tmp_path / "out"
    make_run(out, "rssn", "makeup2", 0, {"f1": 0.2})
    broken = make_run(out, "rssn", "makeup2", 1, {"f1": 0.4})
    (broken / "config.json").write_text("{not json", encoding="utf-8")
    loaded = load_runs(out)
    assert len(loaded.records) == 1
    assert loaded.problems and broken.name in loaded.problems[0]
    result = build_report(out)
    report = result.path.read_text(encoding="utf-8")
    assert f"warning: {broken.name}: unreadable run directory" in report
    assert result.problems == loaded.problems  # for the command to print on stderr, not only in the file
    from typer.testing import CliRunner

    from mhch.cli.main import app

    printed = CliRunner().invoke(app, ["report", str(out)])
    assert printed.exit_code == 0 and f"warning: {broken.name}: unreadable run directory" in printed.output


def test_a_directory_without_runs_is_a_report_error(tmp_path: Path) -> None:
    with pytest.raises(ReportError):
        build_report(tmp_path / "nothing")


# ----- CEM against its like-for-like backbone (docs/design/cem.md D21) ------------------------------
KEYS = [(0, 0), (0, 1), (1, 0), (1, 1)]


def _comparison_grid(out: Path, like_ic: list[float], cem_ic: list[float]) -> None:
    for (fold, seed), like, cem in zip(KEYS, like_ic, cem_ic, strict=True):
        write_run(out, "rssn", "makeup2", seed, {"ic": 0.90 - 0.01 * seed}, fold=fold)
        write_run(out, "rssn-cem-backbone", "makeup2", seed, {"ic": like}, fold=fold, selected_epoch=4 + seed)
        write_run(out, "cem-rssn-full", "makeup2", seed, {"ic": cem}, fold=fold)
    # a like-for-like run without a CEM partner: counted in its n, but in no pair
    write_run(out, "rssn-cem-backbone", "makeup2", 2, {"ic": 0.70}, fold=1, selected_epoch=6)


def test_cem_is_tested_against_its_like_for_like_backbone_with_the_documented_one_for_reference(
    tmp_path: Path,
) -> None:
    out = tmp_path / "out"
    like_ic, cem_ic = [0.60, 0.58, 0.66, 0.61], [0.50, 0.55, 0.52, 0.57]
    _comparison_grid(out, like_ic, cem_ic)
    report = build_report(out).path.read_text(encoding="utf-8")
    fig4 = report.split("## Fig. 4")[1].split("## Fig. 3")[0]
    assert "### RSSN (CEM backbone) vs CEM-RSSN(full) on Makeup2" in fig4
    roles = [_cells(_row(fig4, role))[:4] for role in ("CEM", "like-for-like backbone (tested)")]
    assert roles[0][1] == "CEM-RSSN(full)" and roles[0][3] == "4"
    assert roles[1][1] == "RSSN (CEM backbone)" and roles[1][3] == "5"
    reference = _cells(_row(fig4, "documented backbone (reference, not tested)"))
    assert reference[1] == "RSSN" and reference[3] == "4"
    assert "Note:" not in fig4  # the like-for-like runs exist: nothing to warn about

    # Welch over all runs (5 like-for-like, 4 CEM), paired over the 4 shared (fold, seed) keys
    ic = _cells(_row(fig4, "IC"))
    welch = scipy_stats.ttest_ind([60, 58, 66, 61, 70], [50, 55, 52, 57], equal_var=False)
    paired = scipy_stats.ttest_rel([60, 58, 66, 61], [50, 55, 52, 57])
    assert ic[1] == "63.0 ± 4.9" and ic[2] == "53.5 ± 3.1"
    assert ic[5] == f"t = {welch.statistic:.2f}, p = {format_p(welch.pvalue)}"
    assert ic[6] == f"t = {paired.statistic:.2f}, p = {format_p(paired.pvalue)}, 4 pairs"
    # Table 3's variant tests pair the same way, and the like-for-like row sits beside RSSN
    table3 = report.split("## Table 3")[1].split("## Table 4")[0]
    assert "Two-sided t-tests, RSSN (CEM backbone) vs CEM-RSSN(full) on Makeup2:" in table3
    assert "Two-sided t-tests, RSSN vs" not in report
    order = [c[0] for c in map(_cells, table3.splitlines()) if len(c) > 1 and c[1] == "ours"]
    assert order == ["RSSN", "RSSN (CEM backbone)", "CEM-RSSN(full)"]
    ours = _cells(_row(table3, "RSSN (CEM backbone)", "ours"))
    assert ours[12:15] == ["5", "0/5", "4.8 (4-6)"]  # selected epochs 4, 5, 4, 5 and 6


def format_p(p: float) -> str:
    return f"{p:.2e}" if p < 1e-3 else f"{p:.3f}"


def test_like_for_like_settings_are_matched_by_training_fields(tmp_path: Path) -> None:
    out = tmp_path / "out"
    for seed in range(2):
        write_run(out, "rssn-cem-backbone", "makeup2", seed, {"ic": 0.60 + 0.02 * seed}, epochs=2)
        write_run(out, "rssn-cem-backbone", "makeup2", seed, {"ic": 0.90 + 0.02 * seed}, epochs=5)
        write_run(out, "cem-rssn-full", "makeup2", seed, {"ic": 0.50 + 0.04 * seed}, epochs=2)
        write_run(out, "cem-rssn-full", "makeup2", seed, {"ic": 0.40 + 0.04 * seed}, epochs=9)
    report = build_report(out).path.read_text(encoding="utf-8")
    table3 = report.split("## Table 3")[1].split("## Table 4")[0]
    blocks = table3.split("and its backbones on Makeup2:")[1:]
    assert len(blocks) == 3  # epochs 2: its one match; epochs 9: no match, so each setting
    matched = [b for b in blocks if "Note:" not in b]
    assert len(matched) == 1 and _cells(_row(matched[0], "IC"))[1:3] == ["61.0 ± 1.4", "52.0 ± 2.8"]
    unmatched = [b for b in blocks if "Note:" in b]
    assert all("no rssn-cem-backbone setting ran with this setting's training fields" in b for b in unmatched)
    assert sorted(_cells(_row(b, "IC"))[1] for b in unmatched) == ["61.0 ± 1.4", "91.0 ± 1.4"]


def test_like_for_like_pairs_share_their_word_vectors(tmp_path: Path) -> None:
    """A run on word2vec vectors is never tested against a backbone without them."""
    out = tmp_path / "out"
    w2v = "word2vec"
    for seed in range(2):
        write_run(out, "dami-cem-backbone", "clothing", seed, {"ic": 0.60 + 0.02 * seed})
        write_run(out, "dami-cem-backbone", "clothing", seed, {"ic": 0.90 + 0.02 * seed}, word_vectors=w2v)
        write_run(out, "cem-dami-c", "clothing", seed, {"ic": 0.50 + 0.04 * seed})
        write_run(out, "cem-dami-c", "clothing", seed, {"ic": 0.40 + 0.04 * seed}, word_vectors=w2v)
    report = build_report(out).path.read_text(encoding="utf-8")
    table4 = report.split("## Table 4")[1].split("## Fig. 4")[0]
    blocks = table4.split("and its backbones on Clothing:")[1:]
    assert len(blocks) == 2 and not any("Note:" in b for b in blocks)  # one match each
    pairs = sorted(tuple(_cells(_row(b, "IC"))[1:3]) for b in blocks)
    assert pairs == [("61.0 ± 1.4", "52.0 ± 2.8"), ("91.0 ± 1.4", "42.0 ± 2.8")]


def test_missing_like_for_like_runs_fall_back_to_the_documented_backbone_and_say_so(
    built: ReportResult,
) -> None:
    report = built.path.read_text(encoding="utf-8")
    table4 = report.split("## Table 4")[1].split("## Fig. 4")[0]
    assert _cells(_row(table4, "documented backbone (tested: no like-for-like runs)"))[1] == "DAMI"
    assert "Note: no like-for-like runs (dami-cem-backbone) on this dataset" in table4
    assert "Two-sided t-tests, DAMI vs CEM-DAMI(C) on Clothing:" in table4


def test_degenerate_runs_are_counted_and_listed(built: ReportResult, tmp_path: Path) -> None:
    report = built.path.read_text(encoding="utf-8")
    table4 = report.split("## Table 4")[1].split("## Fig. 4")[0]
    assert _cells(_row(table4, "CEM-DAMI(C)", "ours"))[4:8] == ["2", "1/2", "1", "52.0 ± 2.8"]
    assert _cells(_row(table4, "CEM", "CEM-DAMI(C)"))[4] == "1/2"
    runs = report.split("## All runs")[1]
    flags = sorted(_cells(r)[7] for r in runs.splitlines() if r.startswith("| `cem-dami-c-clothing"))
    assert flags == ["never_transfers", "no"]
    # a metrics.json from before the flag existed is not counted as sound
    out = tmp_path / "out"
    write_run(out, "rssn", "makeup2", 0, {"f1": 0.2}, flags=False)
    write_run(out, "rssn", "makeup2", 1, {"f1": 0.2}, degenerate="always_transfers")
    old = build_report(out).path.read_text(encoding="utf-8")
    assert _cells(_row(old, "RSSN", "ours"))[12:14] == ["2", "1/2 (1 unrecorded)"]
    assert "| unrecorded |" in old.split("## All runs")[1]


def test_row_labels_show_a_settings_model_params(tmp_path: Path) -> None:
    out = tmp_path / "out"
    for seed in range(2):
        write_run(out, "cem-dami-c", "clothing", seed, {"f1": 0.3})
        write_run(out, "cem-dami-c", "clothing", seed, {"f1": 0.5}, params={"pretrain_nll_weight": 0.1})
    report = build_report(out).path.read_text(encoding="utf-8")
    rows = [_cells(r) for r in report.split("## Table 1")[1].split("## Table 3")[0].splitlines()]
    ours = {r[0]: r[7] for r in rows if len(r) > 1 and r[1] == "ours"}  # label -> Clothing F1
    plain = [k for k in ours if re.fullmatch(r"CEM-DAMI\(C\) \[[0-9a-f]{8}\]", k)]
    remedy = [
        k for k in ours if re.fullmatch(r"CEM-DAMI\(C\) \(pretrain_nll_weight=0\.1\) \[[0-9a-f]{8}\]", k)
    ]
    assert len(ours) == 2 and len(plain) == len(remedy) == 1
    assert (ours[plain[0]], ours[remedy[0]]) == ("30.0 ± 0.0", "50.0 ± 0.0")


def test_a_model_without_a_mode_switch_is_labelled_by_its_causality() -> None:
    from mhch.experiments.records import _preset

    assert _preset({"model": "hrn"}, {"model_mode": None, "model_causal": True}) == "causal"
    assert _preset({"model": "x"}, {"model_mode": None, "model_causal": False}) == "faithful"
    # a mode, where the model has one, says it already
    assert _preset({"model": "hec"}, {"model_mode": "faithful", "model_causal": False}) == "faithful"
    assert _preset({"model": "hrn"}, {}) == "default"  # runs recorded before the flag


def test_every_row_of_the_papers_tables_names_a_registered_model() -> None:
    from mhch.catalog import model_names
    from mhch.experiments.paper_numbers import TABLE1, TABLE3

    for table in (TABLE1, TABLE3):
        for label, (name, _) in table.rows.items():
            assert name in model_names(), f"Table {table.number} row {label!r}: {name!r} is not registered"


def test_a_sweep_compares_eta_c_values_on_the_folds_they_share(tmp_path: Path) -> None:
    from mhch.experiments.records import load_runs, sweep_groups
    from tests.experiments.fake_runs import write_run

    for fold in range(3):  # the paper's eta_c on three folds, the swept value on fold 0 only
        write_run(tmp_path, "cem-rssn-full", "makeup2", 0, {"f1": 0.4 + fold / 10}, fold=fold)
    write_run(tmp_path, "cem-rssn-full", "makeup2", 0, {"f1": 0.3}, params={"eta_c": 0.5})
    (sweep,) = sweep_groups(load_runs(tmp_path).records).values()
    assert {eta: [r.fold for r in g.runs] for eta, g in sweep.items()} == {0.01: [0], 0.5: [0]}


def test_a_grid_rerun_at_other_epochs_pairs_each_cem_setting_with_its_own(tmp_path: Path) -> None:
    """Without like-for-like runs, CEM is tested against the documented backbone; where that ran
    in the same training settings as each CEM setting (the grid at 2 and then 3 epochs), only
    those pairs are tested, not every CEM setting against every backbone setting."""
    out = tmp_path / "out"
    for epochs in (2, 3):
        for seed in (0, 1):
            write_run(out, "rssn", "makeup2", seed, {"f1": 0.4 + seed / 100}, epochs=epochs)
            write_run(out, "cem-rssn-full", "makeup2", seed, {"f1": 0.5 + seed / 100}, epochs=epochs)
    report = build_report(out).path.read_text(encoding="utf-8")
    titles = {line for line in report.splitlines() if line.startswith("Two-sided t-tests, RSSN")}
    assert len(titles) == 2, titles  # 2 epochs with 2, 3 with 3 (before: all 4 crossings)
    assert all(len(set(re.findall(r"\[(\w{8})\]", t))) == 1 for t in titles), titles  # one setting a side


def test_a_report_written_elsewhere_leaves_the_records_folder_untouched(
    grid_out: Path, tmp_path: Path
) -> None:
    before = sorted(p.relative_to(grid_out) for p in grid_out.rglob("*"))
    dest = tmp_path / "report"
    result = build_report(grid_out, dest)
    assert sorted(p.relative_to(grid_out) for p in grid_out.rglob("*")) == before
    assert result.path == dest / "report.md" and all(p.parent == dest for p in result.figures)
    text = result.path.read_text(encoding="utf-8")
    source = Path(os.path.relpath(grid_out.resolve(), dest.resolve()))  # from the report's folder
    assert f"under `{source / 'runs'}/`" in text and f"`mhch report {source} --out DIR`" in text
    assert (dest / source / "runs").resolve() == (grid_out / "runs").resolve()
    same = build_report(grid_out, grid_out / "runs" / "..")  # OUT itself, spelt otherwise
    assert "under `runs/`" in same.path.read_text(encoding="utf-8")
    for path in result.figures:
        assert f"]({path.name})" in text  # the links resolve beside report.md
    with pytest.raises(ReportError, match="would read as a run directory"):
        build_report(grid_out, grid_out / "runs" / "report")
    (tmp_path / "file").write_text("x", encoding="utf-8")
    with pytest.raises(ReportError, match="a file is in the way"):
        build_report(grid_out, tmp_path / "file")
