"""`mhch train` / `mhch evaluate`: a killed run resumes to the identical result; errors are one line."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from mhch.cli.main import app
from mhch.training.config import RunConfig
from mhch.training.trainer import train_run

EPOCHS = 30  # enough epochs that the kill lands well before the end


def _one_epoch_logreg(data: Path, out: Path) -> list[str]:
    return [
        "train",
        "--model",
        "logreg",
        "--data",
        str(data),
        "--epochs",
        "1",
        "--out",
        str(out),
        "--no-progress",
    ]


def _train_args(data: Path, out: Path, *extra: str) -> list[str]:
    return [
        "train", "--model", "logreg", "--data", str(data), "--epochs", str(EPOCHS), "--batch-size", "8",
        "--lr", "0.5", "--seed", "3", "--out", str(out), "--no-progress", *extra,
    ]  # fmt: skip


def _cli(args: list[str], cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    code = "from mhch.cli.main import main; main()"
    return subprocess.Popen(
        [sys.executable, "-c", code, *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_train_without_a_terminal_prints_one_line_per_epoch(tiny_jsonl: Path, tmp_path: Path) -> None:
    args = ["train", "--model", "logreg", "--data", str(tiny_jsonl), "--epochs", "3", "--batch-size", "8",
            "--lr", "0.5", "--out", str(tmp_path / "run")]  # fmt: skip
    proc = _cli(args, tmp_path)  # stdout is a pipe, as under `> log`, nohup or CI
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    epochs = [line for line in out.splitlines() if line.startswith("epoch ")]
    pattern = r"epoch (\d)/3  loss \d+\.\d{4}  val \S+ \d\.\d{4} \(best \d\.\d{4}\)  \d+\.\d s"
    assert [re.fullmatch(pattern, line).group(1) for line in epochs] == ["1", "2", "3"], out  # type: ignore[union-attr]
    quiet = _cli([*args[:-1], str(tmp_path / "quiet"), "--no-progress"], tmp_path)
    out, _ = quiet.communicate(timeout=120)
    assert quiet.returncode == 0 and not [line for line in out.splitlines() if line.startswith("epoch ")]


def _lines(path: Path) -> int:
    try:
        return len(path.read_text().splitlines())
    except FileNotFoundError:
        return 0


def test_killed_run_resumes_to_the_uninterrupted_result(tiny_jsonl: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "killed"
    proc = _cli(_train_args(tiny_jsonl, run_dir), tmp_path)
    deadline = time.monotonic() + 120
    while _lines(run_dir / "epochs.jsonl") < 1:
        assert proc.poll() is None, proc.communicate()[0]
        assert time.monotonic() < deadline, "no epoch finished in time"
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (run_dir / "metrics.json").exists(), "the run finished before it could be killed"
    done = _lines(run_dir / "epochs.jsonl")
    assert 1 <= done < EPOCHS and (run_dir / "checkpoint.pt").exists()

    # Rerun the same command (in-process: a second interpreter start would only cost time).
    runner = CliRunner()
    again = runner.invoke(app, _train_args(tiny_jsonl, run_dir))
    assert again.exit_code == 0, again.output
    assert "test metrics" in again.output

    # Uninterrupted reference with the same settings (in-process: same code, same seed).
    config = RunConfig(model="logreg", data=str(tiny_jsonl), epochs=EPOCHS, batch_size=8, lr=0.5, seed=3)
    train_run(config, tmp_path / "reference", progress=False)

    resumed_metrics = json.loads((run_dir / "metrics.json").read_text())
    reference_metrics = json.loads((tmp_path / "reference" / "metrics.json").read_text())
    assert resumed_metrics == reference_metrics
    resumed, reference = (
        load_file(str(run_dir / "best.safetensors")),
        load_file(str(tmp_path / "reference" / "best.safetensors")),
    )
    assert resumed.keys() == reference.keys()
    assert all(torch.equal(resumed[k], reference[k]) for k in reference)
    assert [
        json.loads(line)["epoch"] for line in (run_dir / "epochs.jsonl").read_text().splitlines()
    ] == list(range(1, EPOCHS + 1))

    # The same directory with another config is refused in one line, exit code 2.
    refused = runner.invoke(app, _train_args(tiny_jsonl, run_dir, "--param", "use_role=false"))
    assert refused.exit_code == 2
    assert "different config" in refused.output and "model_params" in refused.output
    assert "Traceback" not in refused.output

    # `mhch evaluate` reproduces the stored test metrics and writes predictions.
    pred_file = tmp_path / "pred.jsonl"
    result = runner.invoke(app, ["evaluate", str(run_dir), "--json", "--predictions", str(pred_file)])
    assert result.exit_code == 0, result.output
    evaluated = json.loads(result.stdout)
    assert evaluated.pop("threshold") == 0.5  # the threshold the metrics are at
    assert evaluated == {k: v for k, v in resumed_metrics.items() if k in evaluated}
    rows = [json.loads(line) for line in pred_file.read_text().splitlines()]
    assert len(rows) == evaluated["n_utterances"]
    assert all(isinstance(r["transfer"], bool) and r["scored"] for r in rows)

    table = runner.invoke(app, ["evaluate", str(run_dir), "--split", "validation"])
    assert table.exit_code == 0 and "validation metrics" in table.output and "macro_f1" in table.output


def test_cli_errors_are_one_clear_line(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # the cases without --out would name a run directory under runs/
    runner = CliRunner()
    cases = [
        (["train", "--model", "dammi", "--data", "synth"], "unknown model"),
        (["evaluate", str(tmp_path / "nope")], "no such run directory"),
        (
            ["train", "--model", "nope", "--data", str(tiny_jsonl), "--out", str(tmp_path / "x")],
            "unknown model",
        ),
        (["train", "--model", "logreg", "--data", str(tmp_path / "missing.jsonl")], "not found"),
        (["train", "--model", "logreg", "--data", str(tiny_jsonl), "--param", "bogus=1"], "bogus"),
        (["train", "--model", "logreg", "--data", str(tiny_jsonl), "--param", "novalue"], "key=value"),
        (["train", "--model", "logreg", "--data", str(tiny_jsonl), "--epochs", "0"], "epochs must be >= 1"),
    ]
    for args, needle in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert needle in result.output and "Traceback" not in result.output, result.output
        assert "run directory:" not in result.output  # no directory is named that bad input never makes
    assert not (tmp_path / "x").exists() and not (tmp_path / "runs").exists()


LONG_EPOCHS = 5000  # far longer than a second process takes to start: it is killed, never finishes


def _long_args(data: Path, out: Path, seed: int) -> list[str]:
    return [
        "train", "--model", "logreg", "--data", str(data), "--epochs", str(LONG_EPOCHS), "--batch-size", "8",
        "--lr", "0.5", "--seed", str(seed), "--out", str(out), "--no-progress",
    ]  # fmt: skip


def _wait_for_epoch(proc: subprocess.Popen, run_dir: Path) -> None:
    deadline = time.monotonic() + 120
    while _lines(run_dir / "epochs.jsonl") < 1:
        assert proc.poll() is None, proc.communicate()[0]
        assert time.monotonic() < deadline, "no epoch finished in time"
        time.sleep(0.01)


def _epochs(run_dir: Path) -> list[int]:
    return [json.loads(line)["epoch"] for line in (run_dir / "epochs.jsonl").read_text().splitlines()]


def _kill(*procs: subprocess.Popen) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        if proc.stdout is not None and not proc.stdout.closed:
            proc.communicate()


def test_one_writer_per_run_directory(tiny_jsonl: Path, tmp_path: Path) -> None:
    """Seeds 0 and 1 started together into one --out: one trains, the other is refused at once
    (they used to leave config/meta of one seed beside metrics and weights of the other). The
    same command started again while the first runs is refused too (it used to write every
    epoch a second time into epochs.jsonl)."""
    run_dir = tmp_path / "run"
    procs = {seed: _cli(_long_args(tiny_jsonl, run_dir, seed), tmp_path) for seed in (0, 1)}
    try:
        deadline = time.monotonic() + 60
        while all(p.poll() is None for p in procs.values()):
            assert time.monotonic() < deadline, "both trainings ran into the same directory"
            time.sleep(0.02)
        (loser,) = [seed for seed, p in procs.items() if p.poll() is not None]
        winner = 1 - loser
        output = procs[loser].communicate()[0]
        assert procs[loser].returncode == 2, output
        assert "being written by another mhch run" in output and "Traceback" not in output
        _wait_for_epoch(procs[winner], run_dir)
        # The winner's very command again (in this process: the lock is the OS's, not Python's).
        twice = CliRunner().invoke(app, _long_args(tiny_jsonl, run_dir, winner))
        assert twice.exit_code == 2 and "being written by another mhch run" in twice.output
        assert procs[winner].poll() is None  # and the first one trains on, undisturbed
    finally:
        _kill(*procs.values())
    epochs = _epochs(run_dir)
    assert epochs == list(range(1, len(epochs) + 1))  # every epoch once
    config = json.loads((run_dir / "config.json").read_text())
    meta = json.loads((run_dir / "meta.json").read_text())
    assert config["seed"] == meta["seed"] == winner
    # The loser's command, run again later, is told the directory holds another run.
    again = CliRunner().invoke(app, _long_args(tiny_jsonl, run_dir, loser))
    assert again.exit_code == 2 and "different config" in again.output and "seed" in again.output


def test_a_model_that_never_transfers_is_warned_about(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """lr 0 keeps logreg at p = 0.5, never > 0.5: train, evaluate and serve say so and point to
    `mhch threshold`; a model that does transfer gets no warning."""
    import uvicorn

    runner = CliRunner()
    run_dir = tmp_path / "flat"
    args = ["train", "--model", "logreg", "--data", str(tiny_jsonl), "--epochs", "1", "--lr", "0",
            "--out", str(run_dir), "--no-progress"]  # fmt: skip
    trained = runner.invoke(app, args)
    assert trained.exit_code == 0, trained.output
    expected = "marks no utterance transferable on the validation split at threshold 0.5 (never_transfers)"
    assert expected in trained.output and f"mhch threshold {run_dir} --target f1" in trained.output
    # the test split's flag too, with the word a reader greps for
    assert (
        "degenerate predictions: the model marks no utterance transferable on the test split"
        in trained.output
    )
    assert json.loads((run_dir / "metrics.json").read_text())["validation_degenerate"] == "never_transfers"

    evaluated = runner.invoke(app, ["evaluate", str(run_dir), "--json"])
    assert evaluated.exit_code == 0 and "on the test split" in evaluated.output
    assert json.loads(evaluated.stdout)["degenerate"] == "never_transfers"

    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: None)
    served = runner.invoke(app, ["serve", str(run_dir)])
    assert served.exit_code == 0 and expected in served.output
    # Another threshold than the recorded one: nothing is known about it, nothing is said.
    other = runner.invoke(app, ["serve", str(run_dir), "--threshold", "0.3"])
    assert other.exit_code == 0 and "warning" not in other.output

    good = tmp_path / "good"
    good_args = ["train", "--model", "logreg", "--data", str(tiny_jsonl), "--epochs", "3",
                 "--batch-size", "8", "--lr", "0.5", "--out", str(good), "--no-progress"]  # fmt: skip
    ok = runner.invoke(app, good_args)
    assert ok.exit_code == 0 and "degenerate predictions" not in ok.output
    meta = json.loads((good / "meta.json").read_text())
    few = meta["split_labels"]["validation"]["transferable"] < 10  # a tiny file's validation part
    assert ("rest on very few transfers" in ok.output) == few and "cannot learn to hand off" not in ok.output
    assert "warning" not in runner.invoke(app, ["evaluate", str(good)]).output


def test_labels_that_cannot_train_or_choose_a_threshold_are_said(tiny_jsonl: Path, tmp_path: Path) -> None:
    """A file whose labels are all 'normal' trained without a word, and `mhch threshold --target f1`
    recorded a threshold of F1 0 on it."""
    records = [json.loads(line) for line in tiny_jsonl.read_text().splitlines()]
    for record in records:
        for u in record["utterances"]:
            if u.get("label") is not None:
                u["label"] = "normal"
    data = tmp_path / "normal.jsonl"
    data.write_text("".join(json.dumps(r) + "\n" for r in records))
    run_dir = tmp_path / "run"
    runner = CliRunner()
    args = _one_epoch_logreg(data, run_dir)
    trained = runner.invoke(app, args)
    assert trained.exit_code == 0, trained.output
    labels = json.loads((run_dir / "meta.json").read_text())["split_labels"]
    assert labels["train"]["labelled"] > 0 and all(part["transferable"] == 0 for part in labels.values())
    assert "none of the training part's" in trained.output and "cannot learn to hand off" in trained.output
    assert "was already complete" not in trained.output
    again = runner.invoke(app, args)  # the same command again: says it trained nothing
    assert again.exit_code == 0 and f"{run_dir} was already complete" in again.output
    assert "mhch threshold" not in trained.output  # it would refuse: nothing to choose a threshold on
    assert "no transferable utterance to choose a threshold on" in trained.output
    chosen = runner.invoke(app, ["threshold", str(run_dir), "--target", "f1"])
    assert chosen.exit_code == 2 and "no transferable utterance, so f1 cannot tell" in chosen.output
    bounded = runner.invoke(app, ["threshold", str(run_dir), "--target", "max_ic=0.4"])
    assert bounded.exit_code == 2 and "no transferable utterance, so max_ic cannot tell" in bounded.output
    assert not (run_dir / "threshold.json").exists()
    # AUC is undefined on a test part with one class: strict JSON (null, never NaN) in the files
    # and in --json output, NaN again once mhch reads the run back.
    for text in (
        (run_dir / "metrics.json").read_text(),
        *(run_dir / "epochs.jsonl").read_text().splitlines(),
        runner.invoke(app, ["evaluate", str(run_dir), "--json"]).stdout,
    ):
        assert '"auc": null' in text and "NaN" not in text
        json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in strict JSON"))
    assert json.loads((run_dir / "metrics.json").read_text())["degenerate"] == "never_transfers"
    config = RunConfig.model_validate(json.loads((run_dir / "config.json").read_text()))
    again_metrics = train_run(config, run_dir, progress=False)
    assert math.isnan(again_metrics["auc"]) and again_metrics["degenerate"] == "never_transfers"


def test_a_malformed_option_pair_names_its_own_option(tiny_jsonl: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    base = ["train", "--model", "logreg", "--data", str(tiny_jsonl), "--out", str(tmp_path / "r")]
    for option in ("--text", "--param"):
        result = runner.invoke(app, [*base, option, "language"])
        assert result.exit_code == 2 and f"{option} expects key=value, got 'language'" in result.output


def test_the_default_run_directory_names_a_changed_setting(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without --out, training again with another --lr used the same runs/MODEL-DATA-foldK-seedS and
    was refused for its config; now the changed setting gets its own directory, named as a grid
    names it."""
    from mhch.training.identity import run_id

    monkeypatch.chdir(tmp_path)
    base = ["train", "--model", "logreg", "--data", str(tiny_jsonl), "--epochs", "1", "--no-progress"]
    for extra in ([], ["--lr", "0.5"]):
        result = CliRunner().invoke(app, [*base, *extra])
        assert result.exit_code == 0, result.output
    plain = run_id(RunConfig(model="logreg", data=str(tiny_jsonl), epochs=1))
    changed = run_id(RunConfig(model="logreg", data=str(tiny_jsonl), epochs=1, lr=0.5))
    assert plain != changed and plain.startswith("logreg-tiny-fold0-seed0")
    assert {p.name for p in (tmp_path / "runs").iterdir()} == {plain, changed}
    assert all((tmp_path / "runs" / name / "metrics.json").is_file() for name in (plain, changed))


def test_documented_settings_keep_the_plain_name_and_an_older_run_is_found_again(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The README's `mhch evaluate runs/dami-clothing-fold0-seed0` needs the plain name for the
    documented settings; a run an earlier version put under the plain name with another setting
    is still resumed (here: reported) by the same command."""
    import shutil

    from mhch.cli.train_commands import default_out_dir

    assert default_out_dir(RunConfig(model="dami", data="clothing")) == Path("runs/dami-clothing-fold0-seed0")
    monkeypatch.chdir(tmp_path)
    args = ["train", "--model", "logreg", "--data", str(tiny_jsonl), "--epochs", "1", "--no-progress"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    (named,) = (tmp_path / "runs").iterdir()
    legacy = tmp_path / "runs" / "logreg-tiny-fold0-seed0"
    shutil.move(named, legacy)  # where the earlier version wrote it
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.output
    assert (
        "run directory: runs/logreg-tiny-fold0-seed0\n" in again.output and "already complete" in again.output
    )
    assert [p.name for p in (tmp_path / "runs").iterdir()] == [legacy.name]


def test_a_dialogue_file_saved_again_with_crlf_and_a_bom_is_still_the_runs_data(
    tiny_jsonl: Path, tmp_path: Path
) -> None:
    """The fingerprint is of the file's bytes; the same dialogues re-saved (Windows line endings, a
    BOM) match the run's content digest, so evaluate goes on; a changed label does not."""
    data = tmp_path / "logs.jsonl"
    data.write_bytes(tiny_jsonl.read_bytes())
    run_dir = tmp_path / "run"
    runner = CliRunner()
    trained = runner.invoke(app, _one_epoch_logreg(data, run_dir))
    assert trained.exit_code == 0, trained.output
    meta = json.loads((run_dir / "meta.json").read_text())
    assert len(meta["data_content_digest"]) == 64
    text = tiny_jsonl.read_text(encoding="utf-8")
    data.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode("utf-8"))
    again = runner.invoke(app, ["evaluate", str(run_dir), "--json"])
    assert again.exit_code == 0, again.output
    retrain = _one_epoch_logreg(data, run_dir)
    finished = runner.invoke(app, retrain)  # the finished run: its metrics, not a refusal
    assert finished.exit_code == 0 and "was already complete" in finished.output, finished.output
    records = [json.loads(line) for line in text.splitlines()]
    labelled = next(u for r in records for u in r["utterances"] if u.get("label") == "normal")
    labelled["label"] = "transferable"
    data.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    changed = runner.invoke(app, ["evaluate", str(run_dir)])
    assert changed.exit_code == 2 and "the data changed since the run trained on it" in changed.output
    refused = runner.invoke(app, retrain)
    assert refused.exit_code == 2 and "changed since this run finished" in refused.output


def test_a_mixed_language_corpus_is_said_where_auto_gave_it_one_path(tmp_path: Path) -> None:
    """The raw fixture is half Chinese, half English: language=auto takes one path for all of it
    (its sentiment scorer and POS), so the run says so; an explicit language says nothing."""
    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "raw_dialogues.jsonl"
    base = [
        "train",
        "--model",
        "logreg",
        "--data",
        str(fixture),
        "--n-folds",
        "3",
        "--epochs",
        "1",
        "--no-progress",
    ]
    auto = CliRunner().invoke(app, [*base, "--text", "min_count=1", "--out", str(tmp_path / "a")])
    assert auto.exit_code == 0, auto.output
    meta = json.loads((tmp_path / "a" / "meta.json").read_text())
    share = meta["text_language"]["chinese_share"]
    assert 0.1 <= share <= 0.9 and meta["text_language"]["corpus"] in ("zh", "en")
    assert f"{100 * share:.0f}% of the training utterances hold Chinese characters" in auto.output
    zh = CliRunner().invoke(
        app, [*base, "--text", "min_count=1", "--text", "language=zh", "--out", str(tmp_path / "z")]
    )
    assert zh.exit_code == 0 and "hold Chinese characters" not in zh.output
