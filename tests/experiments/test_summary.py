"""mhch.experiments.summary (`mhch summarise`): setting rows, tests against a reference, and the
paper's layout with our rows beside the paper's, ranked by F1 on both sides."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from types import ModuleType

import pytest
from typer.testing import CliRunner

import mhch.experiments.summary
from mhch.cli.main import app
from tests.experiments.fake_runs import write_run

# fake_runs writes lr 1e-3 and L2 0, not the models' documented ones: every row's params show them
FAKE = "lr=0.001, weight_decay=0.0"


@pytest.fixture(scope="module")
def summarise() -> ModuleType:
    return mhch.experiments.summary


def test_paper_table_ranks_ours_against_the_papers(summarise: ModuleType, tmp_path: Path) -> None:
    # paper F1 on Clothing: HRN 57.3 < HAN 58.2 < DialogueRNN 59.0 < DAMI 67.3; ours reverses HRN and HAN
    ours = {"hrn": 0.50, "han": 0.40, "dialoguernn": 0.55, "dami": 0.60, "logreg": 0.45}
    for model, f1 in ours.items():
        for seed, shift in ((0, -0.01), (1, 0.01)):
            write_run(tmp_path, model, "clothing", seed, {"f1": f1 + shift})
    lines = summarise.paper_table(summarise.load([str(tmp_path)]), 1, "clothing")
    cells = [line.split(" | ") for line in lines[2:] if line.startswith("| ")]
    rows = {row[0].strip("| "): row for row in cells}
    assert rows["DAMI"][7] == "1 / 1" and rows["HRN"][7] == "3 / 4" and rows["HAN"][7] == "5 / 3"
    assert rows["LogReg"][7] == "4 / –"  # no paper number: ranked among ours only
    assert rows["HRN"][8:10] == ["50.0 ± 1.4", "57.3"]
    assert rows["HRN"][2:5] == ["clothing", "dataset", "causal"]  # fake_runs marks non-RSSN models causal
    # four models with a paper number: one discordant pair (HRN/HAN) of six -> tau = 4/6
    assert "Kendall tau = 0.67" in lines[-1] and "Spearman rho = 0.80" in lines[-1]


def test_tied_f1_shares_the_better_rank(summarise: ModuleType, tmp_path: Path) -> None:
    """The paper's DialogueRNN and HBLSTM-CRF both have 59.0 F1 on Clothing; ours tie too here."""
    for model, f1 in {"dialoguernn": 0.5, "hblstm-crf": 0.5, "dami": 0.6, "hrn": 0.4}.items():
        for seed in (0, 1):
            write_run(tmp_path, model, "clothing", seed, {"f1": f1})
    lines = summarise.paper_table(summarise.load([str(tmp_path)]), 1, "clothing")
    ranks = {
        row.split(" | ")[0].strip("| "): row.split(" | ")[7] for row in lines[2:] if row.startswith("| ")
    }
    assert ranks == {"DAMI": "1 / 1", "DialogueRNN": "2 / 2", "HBLSTM-CRF": "2 / 2", "HRN": "4 / 4"}


def test_the_command_line_prints_both_layouts(tmp_path: Path) -> None:
    for seed in (0, 1):
        write_run(tmp_path, "dami", "clothing", seed, {"f1": 0.5 + seed / 100})
        write_run(tmp_path, "hrn", "clothing", seed, {"f1": 0.4 + seed / 50})
    for argv in ([str(tmp_path)], [str(tmp_path), "--paper", "1"]):
        result = CliRunner().invoke(app, ["summarise", *argv])
        assert result.exit_code == 0, result.output
        assert "| dami" in result.output.lower()
        # the plain table says which Mac.F1 it holds (the paper layout of Table 1 holds DAMI's)
        assert ("sklearn's macro" in result.output) == (len(argv) == 1), result.output
    result = CliRunner().invoke(app, ["summarise", str(tmp_path), "--reference", "dami"])
    assert result.exit_code == 0, result.output
    f1 = [
        line
        for line in result.output.splitlines()
        if line.startswith(f"| clothing | dataset | hrn | {FAKE} | f1 |")
    ]
    assert len(f1) == 1 and f1[0].split(" | ")[5] == "-9.5", result.output  # 41.0 - 50.5, paired over 2


def test_the_reference_setting_option_takes_two_values(tmp_path: Path) -> None:
    for seed in (0, 1):
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.4 + seed / 100})
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.5 + seed / 100}, word_vectors="word2vec")
    args = ["summarise", str(tmp_path), "--reference-setting", "makeup2", "dataset"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert f"| makeup2 | word2vec | rssn | {FAKE} | f1 | +10.0 | " in result.output
    wrong = CliRunner().invoke(app, [*args[:-1], "glove"])
    assert wrong.exit_code != 0 and "no run at makeup2 / 'glove'" in wrong.output
    assert "makeup2 'word2vec'" in wrong.output  # the labels there are, to copy from


def test_the_metrics_option_chooses_the_tested_rows(tmp_path: Path) -> None:
    """--metrics: the t-test tables show those metrics in that order; a Mac.F1 row on a Table-1
    corpus gets no paper number (the paper's is DAMI's form, not the one tested); typos and a
    --metrics without tests are refused in one line."""
    for seed in (0, 1):
        for vectors, base in ((None, 0.4), ("word2vec", 0.5)):
            for data in ("makeup2", "clothing"):
                write_run(tmp_path, "rssn", data, seed, {"f1": base + seed / 100}, word_vectors=vectors)
    args = ["summarise", str(tmp_path), "--reference-setting", "makeup2", "dataset"]
    result = CliRunner().invoke(app, [*args, "--metrics", "gt_3,macro_f1", "--metrics", "f1"])
    assert result.exit_code == 0, result.output

    def tested(output: str) -> list[str]:  # the metric column of the t-test rows (10 cells)
        rows = [line.split(" | ") for line in output.splitlines() if line.startswith("| makeup2 | word2vec")]
        return [row[4] for row in rows if len(row) == 10]

    assert tested(result.output) == ["gt_3", "macro_f1", "f1"]
    assert tested(CliRunner().invoke(app, args).output) == ["f1", "gt_1", "ic", "auc"]
    assert mhch.experiments.summary._paper_value("rssn", "makeup2", "macro_f1") == 80.2  # Table 3's form
    assert (
        mhch.experiments.summary._paper_value("dami", "clothing", "macro_f1") is None
    )  # Table 1's is DAMI's
    assert mhch.experiments.summary._paper_value("dami", "clothing", "f1") is not None
    typo = CliRunner().invoke(app, [*args, "--metrics", "f1,gt4"])
    assert typo.exit_code != 0 and "gt4 is not a metric" in typo.output and "macro_f1" in typo.output
    alone = CliRunner().invoke(app, ["summarise", str(tmp_path), "--metrics", "f1"])
    assert alone.exit_code != 0 and "give --reference, --reference-setting or --against" in alone.output


def test_too_few_runs_and_an_unlike_only_reference_are_said(summarise: ModuleType, tmp_path: Path) -> None:
    """A row with one run gets a note instead of silently no test rows; a batch-5 row whose only
    reference setting is at batch 16 is tested, with a note naming the difference; a default
    batch in a lengthened label shows its resolved value, not null."""
    write_run(tmp_path, "rssn", "makeup2", 0, {"f1": 0.4}, word_vectors="word2vec")
    for seed in (0, 1):
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.3 + seed / 100})
        write_run(tmp_path, "dami", "makeup2", seed, {"f1": 0.2 + seed / 100}, batch_size=5)
        write_run(tmp_path, "dami", "makeup2", seed, {"f1": 0.25 + seed / 100}, params={"x": 1})
    lines = summarise.summary_lines([str(tmp_path)], reference_setting=("makeup2", "dataset"))
    assert any(
        "on makeup2 / word2vec was not tested" in line and "1 run(s) against 2" in line for line in lines
    )
    lines = summarise.summary_lines([str(tmp_path)], reference="rssn")
    notes = [line for line in lines if line.startswith("note:")]
    assert any("dami" in n and "differs in batch_size 5 vs 16" in n for n in notes), notes
    assert not any("x=1" in n for n in notes)  # same batch: nothing to say
    assert any(" | dami | " in line and " | f1 | " in line and "batch_size" not in line for line in lines)


def test_a_default_field_in_a_lengthened_label_shows_its_value(summarise: ModuleType, tmp_path: Path) -> None:
    for seed, batch in ((0, 16), (0, 5)):
        run = write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.3}, batch_size=batch)
        if batch == 16:  # as `mhch train` writes it: the default batch resolved in config.json
            config = json.loads((run / "config.json").read_text())
            (run / "config.json").write_text(json.dumps(config | {"batch_size": 128}))
    labels = sorted(k[3] for k in summarise.load([str(tmp_path)]))
    assert labels == [f"{FAKE}, batch_size=128", f"{FAKE}, batch_size=5"]  # RSSN's default is 128, not null


def test_against_tests_each_setting_against_its_twin_with_that_value(tmp_path: Path) -> None:
    """--against batch_size=16: the batch-5 rows against the batch-16 rows of the same model,
    data, vectors and other fields, paired by seed; a setting that also differs in lr has no twin."""
    for seed in (0, 1, 2):
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.40 + seed / 100})  # batch 16
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.45 + seed / 50}, batch_size=5)
        write_run(tmp_path, "dami", "makeup2", seed, {"f1": 0.3}, batch_size=5, params={"x": 1})
    result = CliRunner().invoke(
        app, ["summarise", str(tmp_path), "--against", "batch_size=16", "--metrics", "f1"]
    )
    assert result.exit_code == 0, result.output
    rows = [line.split(" | ") for line in result.output.splitlines() if " | f1 | " in line]
    assert len(rows) == 1 and rows[0][2] == "rssn" and "batch_size=5" in rows[0][3]
    assert rows[0][5] == "+6.0" and rows[0][6].endswith("(3)")  # 45, 47, 49 against 40, 41, 42
    assert "mean diff vs the same setting with batch_size=16" in result.output
    none = CliRunner().invoke(app, ["summarise", str(tmp_path), "--against", "batch_size=64"])
    assert none.exit_code == 0 and "no setting here has a twin with batch_size=64" in none.output
    typo = CliRunner().invoke(app, ["summarise", str(tmp_path), "--against", "batch=16"])
    assert typo.exit_code != 0 and "no run here has a config field or model parameter 'batch'" in typo.output
    bare = CliRunner().invoke(app, ["summarise", str(tmp_path), "--against", "batch_size"])
    assert bare.exit_code != 0 and "give FIELD=VALUE" in bare.output


def test_runs_of_two_settings_never_pool(summarise: ModuleType, tmp_path: Path) -> None:
    """Rows were keyed by params, lr, data and vectors only: a batch-size rerun shared the row of
    the default and, at the same fold and seed, silently replaced it."""
    write_run(tmp_path, "logreg", "clothing", 0, {"f1": 0.4}, batch_size=16)
    write_run(tmp_path, "logreg", "clothing", 0, {"f1": 0.6}, batch_size=4)
    groups = summarise.load([str(tmp_path)])
    assert sorted(params for _d, _v, _m, params in groups) == [
        f"{FAKE}, batch_size=16",
        f"{FAKE}, batch_size=4",
    ]
    assert all(len(runs) == 1 for runs in groups.values())


def test_two_runs_of_one_setting_at_one_fold_and_seed_are_refused(
    summarise: ModuleType, tmp_path: Path
) -> None:
    import shutil

    write_run(tmp_path / "a", "logreg", "clothing", 0, {"f1": 0.4})
    write_run(tmp_path / "b", "logreg", "clothing", 0, {"f1": 0.5})
    with pytest.raises(summarise.SummaryError, match="two runs of one setting at fold 0, seed 0"):
        summarise.load([str(tmp_path / "a"), str(tmp_path / "b")])
    shutil.rmtree(tmp_path / "b")
    shutil.copytree(tmp_path / "a", tmp_path / "b")  # the same run in two folders: counted once
    assert [len(r) for r in summarise.load([str(tmp_path / "a"), str(tmp_path / "b")]).values()] == [1]


def test_one_run_directory_and_the_incomplete_ones(tmp_path: Path) -> None:
    run = write_run(tmp_path, "logreg", "clothing", 0, {"f1": 0.4})
    write_run(tmp_path, "logreg", "clothing", 1, {"f1": 0.4}, complete=False)
    alone = CliRunner().invoke(app, ["summarise", str(run)])
    assert alone.exit_code == 0 and f"| clothing | dataset | logreg | {FAKE} | 1 |" in alone.output
    both = CliRunner().invoke(app, ["summarise", str(tmp_path)])
    assert both.exit_code == 0 and "1 incomplete run(s) left out" in both.output


def test_the_paper_layout_refuses_another_corpus(tmp_path: Path) -> None:
    """Makeup2 runs were printed beside Table 1's Clothing numbers; Table 3 without --data was empty."""
    for seed in (0, 1):
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.4})
    wrong = CliRunner().invoke(app, ["summarise", str(tmp_path), "--paper", "1", "--data", "makeup2"])
    assert wrong.exit_code != 0 and "Table 1 has clothing and makeup1, not makeup2" in wrong.output
    for args in (["--paper", "1"], ["--paper", "3", "--data", "clothes"]):
        result = CliRunner().invoke(app, ["summarise", str(tmp_path), *args])
        assert result.exit_code != 0 and "runs here are on makeup2" in result.output, result.output
    chosen = CliRunner().invoke(app, ["summarise", str(tmp_path), "--paper", "3"])  # the runs' own dataset
    assert chosen.exit_code == 0 and f"| RSSN | {FAKE} | makeup2 |" in chosen.output, chosen.output


def test_a_reference_that_is_missing_or_ambiguous_is_said(tmp_path: Path) -> None:
    for seed in (0, 1):
        write_run(tmp_path, "hrn", "clothing", seed, {"f1": 0.4})  # batch 16
        write_run(tmp_path, "hrn", "clothing", seed, {"f1": 0.3}, batch_size=8)
        write_run(tmp_path, "dami", "clothing", seed, {"f1": 0.5}, batch_size=16)
        write_run(tmp_path, "dami", "clothing", seed, {"f1": 0.5}, batch_size=4)
    missing = CliRunner().invoke(app, ["summarise", str(tmp_path), "--reference", "dmai"])
    assert (
        missing.exit_code != 0 and "--reference dmai: no run of it here (models: dami, hrn)" in missing.output
    )
    two = CliRunner().invoke(app, ["summarise", str(tmp_path), "--reference", "dami"])
    assert two.exit_code == 0, two.output
    f1_rows = [r.split(" | ") for r in two.output.splitlines() if " | f1 | " in r]
    # the batch-16 row is tested against dami at batch 16; the batch-8 one has no dami to agree with
    assert len(f1_rows) == 1 and "batch_size=16" in f1_rows[0][3] and f1_rows[0][5] == "-10.0", two.output
    assert "dami has 2 settings there" in two.output and "none of them agree with it in batch_size" in (
        two.output
    )


def test_the_claims_pair_each_cem_row_with_the_backbone_at_its_own_batch(tmp_path: Path) -> None:
    """A batch-5 control beside the batch-32 grid: each CEM setting meets the backbone setting
    that shares its batch, never the other, and nothing is skipped silently."""
    for seed in range(3):
        for batch, gain in ((32, 0.05), (5, -0.05)):
            base = {"gt_1": 0.6, "gt_2": 0.62, "gt_3": 0.64, "ic": 0.4, "f1": 0.5 + batch / 1000}
            base = {k: v + 0.01 * seed for k, v in base.items()}
            write_run(tmp_path, "rssn-cem-backbone", "makeup2", seed, base, batch_size=batch)
            cem = {k: v + (gain + 0.002 * seed if k.startswith("gt") else 0) for k, v in base.items()}
            write_run(tmp_path, "cem-rssn-full", "makeup2", seed, cem, batch_size=batch)
    result = CliRunner().invoke(
        app, ["summarise", str(tmp_path), "--reference", "rssn-cem-backbone", "--claims"]
    )
    assert result.exit_code == 0, result.output
    claim_rows = [r.split(" | ") for r in result.output.splitlines() if "cem-rssn-full" in r and ": " in r]
    by_batch = {("batch_size=5" in r[3]): r for r in claim_rows}
    assert len(claim_rows) == 2 and set(by_batch) == {True, False}, result.output
    assert by_batch[False][5].startswith("yes: +5.2") and by_batch[True][5].startswith("no: -4.8")
    f1_rows = [r.split(" | ") for r in result.output.splitlines() if " | f1 | " in r]
    assert [r[5] for r in f1_rows] == ["+0.0", "+0.0"], result.output  # each against its own batch
    assert "note:" not in result.output


def test_a_metric_that_is_no_number_is_named(summarise: ModuleType, tmp_path: Path) -> None:
    import json

    run = write_run(tmp_path, "logreg", "clothing", 0, {"f1": 0.4})
    metrics = json.loads((run / "metrics.json").read_text()) | {"auc": "high"}
    (run / "metrics.json").write_text(json.dumps(metrics))
    with pytest.raises(
        summarise.SummaryError, match="metrics.json: the test metrics holds no number for auc"
    ):
        summarise.load([str(tmp_path)])
    # null is how mhch writes an undefined metric (an AUC on one class): read as NaN, not refused
    (run / "metrics.json").write_text(json.dumps(metrics | {"auc": None}))
    [runs] = summarise.load([str(tmp_path)]).values()
    assert math.isnan(runs[0, 0]["auc"]) and runs[0, 0]["f1"] == 0.4
    copy = tmp_path / "copy"
    shutil.copytree(tmp_path / "runs", copy / "runs")  # the same run in two folders counts once
    [runs] = summarise.load([str(tmp_path), str(copy)]).values()
    assert list(runs) == [(0, 0)]


def test_bad_input_is_one_clear_line(tmp_path: Path) -> None:
    for args, message in (
        ([str(tmp_path / "nowhere")], "nowhere: no such directory"),
        ([str(tmp_path)], "no complete run"),
        ([str(tmp_path), "--paper", "2"], "--paper takes 1 or 3"),
    ):
        result = CliRunner().invoke(app, ["summarise", *args])
        assert result.exit_code != 0 and message in result.output, result.output
    run = write_run(tmp_path, "dami", "clothing", 0, {"f1": 0.5})
    (run / "metrics.json").write_text("{not json")
    result = CliRunner().invoke(app, ["summarise", str(tmp_path)])
    assert result.exit_code != 0 and "metrics.json: unreadable test metrics" in result.output
    assert "Traceback" not in result.output


def test_a_rerun_at_another_learning_rate_is_its_own_row(summarise: ModuleType, tmp_path: Path) -> None:
    import json

    from mhch.catalog import get_spec

    training = get_spec("lstmlca").training
    documented = training.lr
    for seed, lr, f1 in ((0, documented, 0.0), (1, documented, 0.0), (0, 1.5e-3, 0.5), (1, 1.5e-3, 0.52)):
        run = write_run(
            tmp_path, "lstmlca", "makeup2", seed, {"f1": f1}, params={"x": lr} if lr != documented else None
        )
        config = json.loads((run / "config.json").read_text())
        config |= {"lr": lr, "weight_decay": training.weight_decay, "model_params": {}}
        (run / "config.json").write_text(json.dumps(config))
    lines = summarise.paper_table(summarise.load([str(tmp_path)]), 3, "makeup2")
    rows = [line.split(" | ") for line in lines[2:] if line.startswith("| LSTMLCA")]
    assert sorted((r[1], r[8]) for r in rows) == [("-", "0.0 ± 0.0"), ("lr=0.0015", "51.0 ± 1.4")]


def test_each_extra_data_step_is_tested_against_the_same_model_without_it(
    summarise: ModuleType, tmp_path: Path
) -> None:
    """--reference-setting: issue 15's rows (extra text, extra dialogues, silver labels) each
    against the same model and params on the plain data, paired by fold and seed."""
    import json

    steps = {  # (extra text, extra dialogues, labels) -> F1 per seed
        (None, None, None): (0.40, 0.42, 0.44),
        ("ssa-makeup-train", None, None): (0.45, 0.48, 0.49),
        ("ssa-makeup-train", "ssa-makeup-train", "silver"): (0.50, 0.52, 0.56),
    }
    for (text, extra, labels), f1s in steps.items():
        for seed, f1 in enumerate(f1s):
            tag = {"t": int(text is not None), "x": int(extra is not None)}
            run = write_run(
                tmp_path, "rssn", "makeup2", seed, {"f1": f1}, params=tag, word_vectors="word2vec"
            )
            config = json.loads((run / "config.json").read_text())
            config |= {"model_params": {"sentiment_loss_weight": 0.3}, "word2vec_extra_text": text,
                       "extra_train": extra, "extra_train_labels": labels}  # fmt: skip
            (run / "config.json").write_text(json.dumps(config))
    groups = summarise.load([str(tmp_path)])
    assert {(d, v) for d, v, _, _ in groups} == {
        ("makeup2", "word2vec"),
        ("makeup2", "word2vec+ssa-makeup-train text"),
        ("makeup2+ssa-makeup-train (silver)", "word2vec+ssa-makeup-train text"),
    }
    lines = summarise.setting_tests(groups, "makeup2", "word2vec")
    f1_rows = {row.split(" | ")[0].strip("| "): row.split(" | ") for row in lines[2:] if " | f1 | " in row}
    assert set(f1_rows) == {"makeup2", "makeup2+ssa-makeup-train (silver)"}  # the reference is not tested
    assert f1_rows["makeup2"][5] == "+5.3" and f1_rows["makeup2+ssa-makeup-train (silver)"][5] == "+10.7"
    assert f1_rows["makeup2"][6].endswith("(3)")  # paired over the three seeds
    # the paper's RSSN F1 on Makeup2 is 63.5: the reference's gap of 21.5 points, closed by 5.3 and 10.7
    assert f1_rows["makeup2"][8:] == ["63.5", "+25% |"]
    assert f1_rows["makeup2+ssa-makeup-train (silver)"][8:] == ["63.5", "+50% |"]
    ic_row = next(row for row in lines if " | ic | " in row)
    assert ic_row.endswith("| – | – |")  # no paper number for IC
    assert summarise.load([str(tmp_path)], folds={1}) == {}  # --folds 1: these runs are fold 0
    assert len(summarise.load([str(tmp_path)], folds={0})) == 3


def _write_rssn_runs(out: Path, *settings: tuple[int, str | None, str | None, tuple[float, ...]]) -> None:
    """RSSN runs on Makeup2 with word2vec vectors, one per (batch size, word2vec extra text, extra
    training data, F1 per seed) setting and seed."""
    for batch, text, extra, f1s in settings:
        for seed, f1 in enumerate(f1s):
            tag = {"b": batch, "t": int(text is not None), "x": int(extra is not None)}
            run = write_run(
                out,
                "rssn",
                "makeup2",
                seed,
                {"f1": f1},
                word_vectors="word2vec",
                batch_size=batch,
                params=tag,
            )
            config = json.loads((run / "config.json").read_text())
            config |= {"model_params": {}, "word2vec_extra_text": text, "extra_train": extra}
            (run / "config.json").write_text(json.dumps(config))


def test_a_step_is_tested_against_its_reference_when_a_sibling_setting_lengthens_its_label(
    summarise: ModuleType, tmp_path: Path
) -> None:
    """The SSA-text rows at batch 16 and at batch 5 share their labels, so both get batch_size in
    their params label; the batch-16 one is still tested against the batch-16 row without extra text."""
    _write_rssn_runs(
        tmp_path,
        (16, None, None, (0.40, 0.42)),
        (16, "ssa-makeup-train", None, (0.45, 0.48)),
        (5, "ssa-makeup-train", None, (0.30, 0.31)),
    )
    groups = summarise.load([str(tmp_path)])
    text_rows = sorted(k[3] for k in groups if k[1] == "word2vec+ssa-makeup-train text")
    assert len(text_rows) == 2 and all("batch_size=" in p for p in text_rows)  # lengthened labels
    lines = summarise.summary_lines([str(tmp_path)], reference_setting=("makeup2", "word2vec"))
    f1_rows = [row.split(" | ") for row in lines if " | f1 | " in row]
    assert len(f1_rows) == 1, lines  # the batch-5 row has no batch-5 reference, so it is not tested
    assert "batch_size=16" in f1_rows[0][3] and f1_rows[0][5] == "+5.5"
    # ... and is named, not dropped unseen
    assert lines[-1].startswith("note: not tested, no setting on the same model on makeup2 / word2vec")
    assert "batch_size=5" in lines[-1] and "batch_size=16" not in lines[-1]


def test_each_step_is_tested_against_a_control_that_differs_in_one_more_field(
    summarise: ModuleType, tmp_path: Path
) -> None:
    """--reference-with batch_size=5: the SSA-dialogue step (batch 16) and the SSA-text row at
    batch 16 against the batch-5 control on the SSA text, paired by seed; the control is not tested
    against itself."""
    _write_rssn_runs(
        tmp_path,
        (16, "ssa-makeup-train", None, (0.45, 0.48, 0.47)),
        (5, "ssa-makeup-train", None, (0.44, 0.46, 0.49)),
        (16, "ssa-makeup-train", "ssa-makeup-train", (0.54, 0.55, 0.58)),
    )
    control = ("makeup2", "word2vec+ssa-makeup-train text")
    lines = summarise.summary_lines([str(tmp_path)], reference_setting=control, reference_with="batch_size=5")
    header = "mean diff vs the same model on makeup2 / word2vec+ssa-makeup-train text with batch_size=5 |"
    assert any(header in row for row in lines)
    f1_rows = {row.split(" | ")[0].strip("| "): row.split(" | ") for row in lines if " | f1 | " in row}
    assert set(f1_rows) == {"makeup2", "makeup2+ssa-makeup-train"}, lines
    assert "batch_size=16" in f1_rows["makeup2"][3] and f1_rows["makeup2"][5] == "+0.3"
    assert f1_rows["makeup2+ssa-makeup-train"][5] == "+9.3" and f1_rows["makeup2+ssa-makeup-train"][
        6
    ].endswith("(3)")
    # without --reference-with, the control has no batch-5 row on the plain data to be tested against
    plain = summarise.summary_lines([str(tmp_path)], reference_setting=control)
    assert not [
        row for row in plain if " | f1 | " in row and "batch_size=16" in row and row.startswith("| makeup2 |")
    ]

    lonely = tmp_path / "lonely"
    _write_rssn_runs(lonely, (5, "ssa-makeup-train", None, (0.44, 0.46)))
    assert summarise.summary_lines([str(lonely)], reference_setting=control, reference_with="batch_size=5")[
        -1
    ] == (
        "note: no setting here has a reference on the same model on makeup2 / word2vec+ssa-makeup-train text "
        "with batch_size=5 (every other field equal) to be tested against"
    )
    runner = CliRunner()
    missing = runner.invoke(app, ["summarise", str(tmp_path), "--reference-setting", *control,
                                  "--reference-with", "batch_size=8"])  # fmt: skip
    assert missing.exit_code == 2
    assert (
        "--reference-with batch_size=8: no run at makeup2 / 'word2vec+ssa-makeup-train text' has "
        in missing.output
    )
    assert "batch_size=8 (its batch_size here: 16, 5)" in missing.output
    alone = runner.invoke(app, ["summarise", str(tmp_path), "--reference-with", "batch_size=5"])
    assert alone.exit_code == 2 and "give --reference-setting" in alone.output
    malformed = runner.invoke(app, ["summarise", str(tmp_path), "--reference-setting", *control,
                                    "--reference-with", "batch_size"])  # fmt: skip
    assert malformed.exit_code == 2 and "--reference-with 'batch_size': give FIELD=VALUE" in malformed.output


def test_the_vectors_column_names_word2vec_epochs_that_are_not_the_default(summarise: ModuleType) -> None:
    meta = {"word_vectors": {"source": "word2vec"}}
    assert summarise.vectors_label({"word_vectors": "word2vec"}, meta) == "word2vec"
    config = {"word_vectors": "word2vec", "word2vec_epochs": 50}
    assert summarise.vectors_label(config, meta) == "word2vec 50 ep"
    # a model without a table (logreg) keeps the label of the models beside it
    assert summarise.vectors_label(config, {"word_vectors": {"source": "none"}}) == "word2vec 50 ep"


def test_the_paper_layout_tells_settings_apart_by_data_and_vectors(
    summarise: ModuleType, tmp_path: Path
) -> None:
    import json

    for text in (None, "ssa-makeup-train"):
        for seed in (0, 1):
            tag = {"t": int(text is not None)}
            run = write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.4}, params=tag, word_vectors="w2v")
            config = json.loads((run / "config.json").read_text()) | {"word2vec_extra_text": text}
            (run / "config.json").write_text(json.dumps(config))
    lines = summarise.paper_table(summarise.load([str(tmp_path)]), 3, "makeup2")
    rows = [line.split(" | ") for line in lines[2:] if line.startswith("| RSSN")]
    assert sorted(r[3] for r in rows) == ["w2v", "w2v+ssa-makeup-train text"]


@pytest.mark.parametrize("causal_first", [True, False])
def test_the_rank_correlation_takes_a_models_documented_setting(
    summarise: ModuleType, tmp_path: Path, causal_first: bool
) -> None:
    """A baseline run in its default mode and again with mode="causal" counts once, as its default
    setting, whichever directory sorts first (the pick once hung on the run directory's name)."""
    # paper F1 on Clothing: DAMI 67.3 > HAN 58.2 > HRN 57.3
    settings = [({"slots": 30}, 0.50), ({"mode": "causal", "slots": 30}, 0.30)]
    if causal_first:
        settings.reverse()
    for index, (params, f1) in enumerate(settings):
        for seed in (0, 1):
            write_run(tmp_path, "han", "clothing", seed, {"f1": f1}, params={"a": index, **params})
    for model, f1 in (("dami", 0.55), ("hrn", 0.40)):
        for seed in (0, 1):
            write_run(tmp_path, model, "clothing", seed, {"f1": f1})
    # "a" (in both labels) decides which directory sorts first
    lines = summarise.paper_table(summarise.load([str(tmp_path)]), 1, "clothing")
    assert "3 models with a paper number" in lines[-1] and "Kendall tau = 1.00" in lines[-1]


def test_a_folder_of_train_run_directories_is_read_without_runs(
    summarise: ModuleType, tmp_path: Path
) -> None:
    """`mhch train --out DIR/name` folders (no runs/ level) summarise like a grid's output."""
    for seed in (0, 1):
        write_run(tmp_path, "dami", "clothing", seed, {"f1": 0.5})
    flat = tmp_path / "flat"
    (tmp_path / "runs").rename(flat)
    groups = summarise.load([str(flat)])
    assert [len(runs) for runs in groups.values()] == [2]


def test_the_rank_correlation_does_not_hang_on_the_order_of_the_folders(
    summarise: ModuleType, tmp_path: Path
) -> None:
    """Rows that differ only in their vectors tied, and the folder given first won."""
    for seed in (0, 1):
        write_run(tmp_path / "a", "han", "clothing", seed, {"f1": 0.30}, word_vectors="word2vec")
        write_run(tmp_path / "b", "han", "clothing", seed, {"f1": 0.50})
        for model, f1 in (("dami", 0.55), ("hrn", 0.40)):
            write_run(tmp_path / "c", model, "clothing", seed, {"f1": f1})
    for order in (["a", "b", "c"], ["b", "a", "c"]):
        lines = summarise.paper_table(summarise.load([str(tmp_path / f) for f in order]), 1, "clothing")
        assert "Kendall tau = 1.00" in lines[-1], (order, lines[-1])  # the default vectors' row


def test_the_claims_table_says_which_of_the_papers_claims_hold(tmp_path: Path) -> None:
    # per seed: the backbone's metrics, then CEM-RSSN(full)'s (GT-T up and IC down by about 5 points
    # in every pair; F1 down by about 2 points, with a spread that leaves it unproven)
    for seed, noise in enumerate((0.0, 0.01, -0.01, 0.02)):
        base = {"gt_1": 0.60 + noise, "gt_2": 0.62 + noise, "gt_3": 0.64 + noise, "ic": 0.40 + noise}
        write_run(tmp_path, "rssn-cem-backbone", "makeup2", seed, base | {"f1": 0.50 + noise})
        cem = {
            k: v + (0.05 + noise / 5 if k.startswith("gt") else -0.05 - noise / 5) for k, v in base.items()
        }
        write_run(
            tmp_path, "cem-rssn-full", "makeup2", seed, cem | {"f1": 0.50 + noise + (-0.06, 0.02)[seed % 2]}
        )
        write_run(tmp_path, "rssn", "makeup2", seed, base | {"f1": 0.40})  # not a CEM model: no row
    result = CliRunner().invoke(
        app, ["summarise", str(tmp_path), "--reference", "rssn-cem-backbone", "--claims"]
    )
    assert result.exit_code == 0, result.output
    rows = [line for line in result.output.splitlines() if line.startswith("| makeup2") and "GT" not in line]
    claim_rows = [r for r in rows if "yes" in r or "no:" in r]
    assert len(claim_rows) == 1 and "cem-rssn-full" in claim_rows[0], result.output
    cells = claim_rows[0].split(" | ")
    assert cells[4] == "4"  # pairs
    assert cells[5].startswith("yes: +5.") and cells[6].startswith("yes: -5.")  # GT-T rises, IC falls
    assert cells[7].startswith("yes: -2.0") and cells[8] == "yes |"  # F1 lower, but not at p < 0.05
    # a significant F1 loss breaks the third claim
    for seed in range(4):
        path = next((tmp_path / "runs").glob(f"cem-rssn-full-makeup2-fold0-seed{seed}-*")) / "metrics.json"
        metrics = json.loads(path.read_text())
        path.write_text(json.dumps(metrics | {"f1": metrics["f1"] - 0.10 - 0.001 * seed}))
    result = CliRunner().invoke(
        app, ["summarise", str(tmp_path), "--reference", "rssn-cem-backbone", "--claims"]
    )
    row = next(
        r
        for r in result.output.splitlines()
        if r.startswith("| makeup2") and "cem-rssn-full" in r and "no:" in r
    )
    assert row.split(" | ")[7].startswith("no: -12.") and row.endswith("| no |")
    refused = CliRunner().invoke(app, ["summarise", str(tmp_path), "--claims"])
    assert refused.exit_code != 0 and "--reference" in refused.output


def test_differences_without_variance_are_no_evidence(tmp_path: Path) -> None:
    """Degenerate runs on both sides give the same metrics at every seed: t is infinite and scipy's
    p is 0, which made the claims table say "yes". The p is undefined (n/a), and no claim holds."""
    for seed in (0, 1, 2):
        write_run(
            tmp_path, "rssn-cem-backbone", "makeup2", seed, {"gt_1": 0.5, "gt_2": 0.5, "gt_3": 0.5, "ic": 1.0}
        )
        write_run(
            tmp_path, "cem-rssn-full", "makeup2", seed, {"gt_1": 0.6, "gt_2": 0.6, "gt_3": 0.6, "ic": 0.0}
        )
    result = CliRunner().invoke(
        app, ["summarise", str(tmp_path), "--reference", "rssn-cem-backbone", "--claims"]
    )
    assert result.exit_code == 0, result.output
    gt_row = next(line for line in result.output.splitlines() if " | gt_1 | " in line)
    assert gt_row.split(" | ")[5:8] == ["+10.0", "n/a (3)", "n/a |"]
    claim = next(line for line in result.output.splitlines() if "cem-rssn-full" in line and "(p " in line)
    cells = claim.split(" | ")
    assert cells[5].startswith("no: +10.0") and cells[6].startswith("no: -100.0") and claim.endswith("| no |")


def test_a_reference_without_an_embedding_table_pairs_across_vectors_labels(
    summarise: ModuleType, tmp_path: Path
) -> None:
    """logreg keeps its vectors option as its label ("dataset") while RSSN on Makeup2 is labelled
    where its table started ("random"): logreg has no table, so RSSN is still tested against it.
    DAMI has a table, so a DAMI reference on another label is not borrowed."""
    for seed in (0, 1):
        run = write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.5 + seed / 100})
        meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
        meta["word_vectors"] = {"source": "random"}
        (run / "meta.json").write_text(json.dumps(meta), encoding="utf-8")
        write_run(tmp_path, "logreg", "makeup2", seed, {"f1": 0.4 + seed / 50})
        write_run(tmp_path, "dami", "makeup2", seed, {"f1": 0.45})
    lines = summarise.summary_lines([str(tmp_path)], reference="logreg")
    f1 = [line for line in lines if line.startswith(f"| makeup2 | random | rssn | {FAKE} | f1 |")]
    assert len(f1) == 1 and f1[0].split(" | ")[5] == "+9.5", lines  # 50.5 - 41.0, paired over 2
    assert any("tested against logreg on makeup2 / dataset, which has no embedding table" in x for x in lines)
    lines = summarise.summary_lines([str(tmp_path)], reference="dami")
    assert not any(line.startswith(f"| makeup2 | random | rssn | {FAKE} | f1 |") for line in lines), lines


def test_welch_compares_runs_at_the_folds_both_have(summarise: ModuleType, tmp_path: Path) -> None:
    """A fold-0 row against a reference over two folds: Welch tested fold 0's runs against the
    mean of both folds, so a fold-1 shift in the reference read as a difference of the row."""
    for seed in (0, 1, 2):
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.50 + seed / 100})
        write_run(tmp_path, "rssn", "makeup2", seed, {"f1": 0.30 + seed / 100}, fold=1)
        write_run(tmp_path, "dami", "makeup2", seed, {"f1": 0.50 + seed / 100 + (0.01 if seed else 0)})
    lines = summarise.summary_lines([str(tmp_path)], reference="rssn")
    (row,) = [line.split(" | ") for line in lines if " | dami | " in line and " | f1 | " in line]
    assert row[5] == "+0.7" and row[6].endswith("(3)")
    # fold 0 only: 0.50, 0.52, 0.53 against 0.50, 0.51, 0.52 (p ~ 0.6), not against folds 0-1 (p < 0.05)
    assert float(row[7].strip(" |")) > 0.3


def test_a_p_value_under_a_thousandth_is_written_in_exponent_form(
    summarise: ModuleType, tmp_path: Path
) -> None:
    """Differences of +8.1, +8.6 and +8.4 points (issue 15's silver step) have a paired p of about 3e-4:
    printed to 3 places it read 0.000, as if certain."""
    for seed, (f1, ref) in enumerate([(0.612, 0.531), (0.607, 0.521), (0.628, 0.544)]):
        write_run(tmp_path, "cem-rssn-full", "makeup2", seed, {"f1": f1})
        write_run(tmp_path, "rssn-cem-backbone", "makeup2", seed, {"f1": ref})
    lines = summarise.summary_lines([str(tmp_path)], reference="rssn-cem-backbone")
    (row,) = [line.split(" | ") for line in lines if " | cem-rssn-full | " in line and " | f1 | " in line]
    paired = float(row[6].split()[0])
    assert row[5] == "+8.4" and row[6].endswith("(3)") and "e-04" in row[6] and 1e-4 < paired < 1e-3


def test_a_fold_without_runs_is_refused_with_the_folds_there_are(tmp_path: Path) -> None:
    for fold in (0, 2):
        write_run(tmp_path, "rssn", "makeup2", 0, {"f1": 0.5}, fold=fold)
    result = CliRunner().invoke(app, ["summarise", str(tmp_path), "--folds", "7"])
    assert result.exit_code == 2, result.output
    assert "no complete run at fold 7; the complete runs here are at fold 0, 2" in " ".join(
        result.output.split()
    )
    assert "Traceback" not in result.output


def test_against_a_model_parameter_pairs_each_mode_with_the_models_default(tmp_path: Path) -> None:
    """--against mode=faithful: a causal run against the same model at its default mode, which its
    config.json leaves unset (model_params {}); the default is read from the model's config class."""
    for seed in (0, 1, 2):
        write_run(tmp_path, "han", "makeup2", seed, {"f1": 0.50 + seed / 100})  # mode unset: faithful
        write_run(tmp_path, "han", "makeup2", seed, {"f1": 0.46 + seed / 50}, params={"mode": "causal"})
        write_run(tmp_path, "logreg", "makeup2", seed, {"f1": 0.4})  # no mode parameter: no twin
    result = CliRunner().invoke(
        app, ["summarise", str(tmp_path), "--against", "mode=faithful", "--metrics", "f1"]
    )
    assert result.exit_code == 0, result.output
    rows = [line.split(" | ") for line in result.output.splitlines() if " | f1 | " in line]
    assert len(rows) == 1 and rows[0][2] == "han" and 'mode="causal"' in rows[0][3]
    assert rows[0][5] == "-3.0" and rows[0][6].endswith("(3)")  # 46, 48, 50 against 50, 51, 52
    assert 'mean diff vs the same setting with mode="faithful"' in result.output
    causal = CliRunner().invoke(
        app, ["summarise", str(tmp_path), "--against", "mode=causal", "--metrics", "f1"]
    )
    rows = [line.split(" | ") for line in causal.output.splitlines() if " | f1 | " in line]
    assert len(rows) == 1 and "mode" not in rows[0][3] and rows[0][5] == "+3.0"  # the default against causal
