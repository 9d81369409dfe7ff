"""train_run: run directory contents, selection, determinism, resume, refusal, hooks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from training_helpers import interrupt_evaluation, make_dialogues

import mhch.training.trainer as trainer
from mhch.data.readers.jsonl import write_jsonl
from mhch.evaluation.evaluate import evaluate
from mhch.models import registry
from mhch.models.logreg import LogisticRegression, LogRegConfig
from mhch.models.registry import ModelSpec, TrainingDefaults
from mhch.training.config import RunConfig
from mhch.training.dami_shuffle import dami_misaligned_epoch
from mhch.training.data import split_part_for_run
from mhch.training.rundir import RunDirError, is_complete, load_run
from mhch.training.trainer import RunConfigMismatch, train_run


def _config(data: Path | str, **overrides: object) -> RunConfig:
    base: dict = {"model": "logreg", "data": str(data), "epochs": 3, "batch_size": 8, "lr": 0.5}
    base.update(overrides)
    return RunConfig(**base)


def _records(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "epochs.jsonl").read_text().splitlines()]


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run_dir / "best.safetensors"))


def test_run_directory_selection_and_reload(tiny_jsonl: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    config = _config(tiny_jsonl, epochs=4)
    metrics = train_run(config, run_dir, progress=False)

    names = {p.name for p in run_dir.iterdir()}
    assert {
        "config.json",
        "meta.json",
        "epochs.jsonl",
        "checkpoint.pt",
        "best.safetensors",
        "metrics.json",
    } <= names
    assert not any(n.endswith(".tmp") for n in names)
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["weight_decay"] == 1e-5 and saved["lr"] == 0.5  # resolved: default filled, override kept
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["protocol"] == "public-subset" and meta["fold"] == 0 and meta["seed"] == 0
    assert meta["data_info"]["vocab_size"] == 22 and meta["selection_metric"] == "f1"
    assert meta["torch_version"] == torch.__version__ and meta["code_version"]
    env = meta["environment"]  # what the same seed's result depends on besides code and data
    assert env["torch_threads"] == torch.get_num_threads() and env["cpu"] and env["python"].startswith("3.")

    records = _records(run_dir)
    assert [r["epoch"] for r in records] == [1, 2, 3, 4]
    # Strict '>' from a start of 0; fall back to the last epoch if nothing beat it.
    best, selected = 0.0, None
    for r in records:
        assert r["selection_value"] == r["validation"]["f1"]
        if r["selection_value"] > best:
            best, selected = r["selection_value"], r["epoch"]
    assert selected is not None  # the signal token is learnable within 4 epochs
    assert metrics["selected_epoch"] == selected
    assert metrics["validation_best"] == pytest.approx(best)
    assert [r["is_best"] for r in records] == [
        r["selection_value"] > max([0.0] + [q["selection_value"] for q in records if q["epoch"] < r["epoch"]])
        for r in records
    ]
    assert is_complete(run_dir)

    # The stored weights are the selected epoch's: they reproduce its validation metrics,
    # and the test metrics written at the end.
    loaded = load_run(run_dir)
    assert not loaded.model.training and loaded.threshold == 0.5 and loaded.vocab is None
    validation = split_part_for_run(loaded.config, None, "validation")
    val_metrics = evaluate(loaded.model, validation, loaded.truncation, loaded.threshold)
    assert val_metrics == pytest.approx(records[selected - 1]["validation"])
    test = split_part_for_run(loaded.config, None, "test")
    test_metrics = evaluate(loaded.model, test, loaded.truncation, loaded.threshold)
    assert test_metrics == pytest.approx({k: v for k, v in metrics.items() if k in test_metrics})

    # A complete run returns at once, untouched.
    before = (run_dir / "metrics.json").stat().st_mtime_ns, (run_dir / "epochs.jsonl").read_text()
    assert train_run(config, run_dir, progress=False) == metrics
    assert ((run_dir / "metrics.json").stat().st_mtime_ns, (run_dir / "epochs.jsonl").read_text()) == before

    # A different config in the same directory is refused, naming the field.
    with pytest.raises(RunConfigMismatch, match="lr: saved 0.5, requested 0.1"):
        train_run(_config(tiny_jsonl, epochs=4, lr=0.1), run_dir, progress=False)

    # A recorded decision threshold overrides the config's.
    (run_dir / "threshold.json").write_text('{"threshold": 0.3}')
    assert load_run(run_dir).threshold == 0.3
    (run_dir / "threshold.json").write_text('{"threshold": 3}')
    with pytest.raises(RunDirError, match="threshold"):
        load_run(run_dir)


def test_same_seed_same_weights_other_seed_differs(tiny_jsonl: Path, tmp_path: Path) -> None:
    runs = {}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        train_run(
            _config(tiny_jsonl, epochs=2, seed=seed, max_steps_per_epoch=3), tmp_path / name, progress=False
        )
        runs[name] = _weights(tmp_path / name)
    assert runs["a"].keys() == runs["b"].keys()
    assert all(torch.equal(runs["a"][k], runs["b"][k]) for k in runs["a"])
    assert any(not torch.equal(runs["a"][k], runs["c"][k]) for k in runs["a"])


def test_fallback_to_last_epoch_when_nothing_beats_zero(tiny_jsonl: Path, tmp_path: Path) -> None:
    # lr 0 keeps every weight at 0: p = 0.5 is never > 0.5, so F1 stays 0 in every epoch.
    metrics = train_run(_config(tiny_jsonl, lr=0.0), tmp_path / "run", progress=False)
    records = _records(tmp_path / "run")
    assert [r["selection_value"] for r in records] == [0.0, 0.0, 0.0]
    assert [r["is_best"] for r in records] == [False, False, True]
    assert metrics["selected_epoch"] == 3 and metrics["f1"] == 0.0
    # ... and metrics.json says why: the model marks nothing transferable.
    assert metrics["degenerate"] == metrics["validation_degenerate"] == "never_transfers"
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["degenerate"] == "never_transfers"
    always = train_run(
        _config(tiny_jsonl, lr=0.0, threshold=0.0, epochs=1), tmp_path / "always", progress=False
    )
    assert always["degenerate"] == always["validation_degenerate"] == "always_transfers"


def test_a_model_that_separates_the_classes_is_not_degenerate(tiny_jsonl: Path, tmp_path: Path) -> None:
    metrics = train_run(_config(tiny_jsonl), tmp_path / "run", progress=False)
    assert metrics["f1"] > 0 and metrics["degenerate"] is None and metrics["validation_degenerate"] is None


def test_handoff_class_weight_reaches_the_loss_and_is_off_by_default(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[float | None] = []
    real_loss = LogisticRegression.loss

    def recording_loss(self, output, batch):  # type: ignore[no-untyped-def]
        seen.append(self.handoff_class_weight)
        return real_loss(self, output, batch)

    monkeypatch.setattr(LogisticRegression, "loss", recording_loss)
    # logreg weighs its classes balanced by default, so the plain loss needs class_weight=none.
    unweighted = {"class_weight": "none"}
    plain = train_run(
        _config(tiny_jsonl, epochs=1, model_params=unweighted), tmp_path / "plain", progress=False
    )
    assert set(seen) == {None}
    assert json.loads((tmp_path / "plain" / "meta.json").read_text())["handoff_class_weight"] is None
    seen.clear()
    weighted = train_run(
        _config(tiny_jsonl, epochs=1, handoff_class_weight=5.0, model_params=unweighted),
        tmp_path / "w",
        progress=False,
    )
    assert set(seen) == {5.0} and weighted != plain
    assert json.loads((tmp_path / "w" / "config.json").read_text())["handoff_class_weight"] == 5.0
    assert json.loads((tmp_path / "w" / "meta.json").read_text())["handoff_class_weight"] == 5.0
    with pytest.raises(ValueError, match="handoff_class_weight must be a finite number > 0"):
        _config(tiny_jsonl, handoff_class_weight=0.0)


def test_the_model_fits_its_statistics_on_the_training_part_only(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """fit_training_part sees exactly the training dialogues (logreg's idf and class ratio come
    from them); an explicit RunConfig weight still wins over the model's balanced one."""
    seen: list[list[str]] = []
    real_fit = LogisticRegression.fit_training_part

    def recording_fit(self, dialogues):  # type: ignore[no-untyped-def]
        seen.append([d.id for d in dialogues])
        real_fit(self, dialogues)

    monkeypatch.setattr(LogisticRegression, "fit_training_part", recording_fit)
    config = _config(tiny_jsonl, epochs=1)
    train_run(config, tmp_path / "run", progress=False)
    train, validation, test = (split_part_for_run(config, None, p) for p in ("train", "validation", "test"))
    assert seen == [[d.id for d in train]]
    assert not {d.id for d in train} & {d.id for d in validation + test}
    labels = [u.label for d in train for u in d.utterances]
    transferable = sum(1 for label in labels if label is not None and int(label) == 1)
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert meta["handoff_class_weight"] == pytest.approx((len(labels) - transferable) / transferable)
    assert meta["model_description"]["class_weight"] == "balanced"
    explicit = train_run(
        _config(tiny_jsonl, epochs=1, handoff_class_weight=2.0), tmp_path / "x", progress=False
    )
    explicit_meta = json.loads((tmp_path / "x" / "meta.json").read_text())
    assert explicit and explicit_meta["handoff_class_weight"] == 2.0
    # the description says the weight was given, not computed from the balance
    assert explicit_meta["model_description"]["class_weight"] == "given"
    assert explicit_meta["model_description"]["handoff_class_weight"] == 2.0


def test_a_run_saved_before_a_new_config_field_still_resumes(tiny_jsonl: Path, tmp_path: Path) -> None:
    """A config.json written before handoff_class_weight, word_vectors and the word2vec options
    existed lacks the keys; that is their defaults (None, "dataset", None), not a different config."""
    from mhch.training.checkpoint import load_checkpoint, save_checkpoint

    config = _config(tiny_jsonl, epochs=2)
    run_dir = tmp_path / "old"
    reference = train_run(config, run_dir, progress=False)
    (run_dir / "metrics.json").unlink()  # stopped before its test pass
    saved = json.loads((run_dir / "config.json").read_text())
    for added in ("handoff_class_weight", "word_vectors", "word2vec_extra_text", "word2vec_epochs"):
        del saved[added]
    (run_dir / "config.json").write_text(json.dumps(saved))
    state = load_checkpoint(run_dir / "checkpoint.pt")
    for added in ("handoff_class_weight", "word_vectors", "word2vec_extra_text", "word2vec_epochs"):
        del state["config"][added]
    save_checkpoint(run_dir / "checkpoint.pt", state)
    assert train_run(config, run_dir, progress=False) == reference


def test_resume_after_interruption_matches_uninterrupted(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _config(tiny_jsonl, epochs=4)
    reference = train_run(config, tmp_path / "full", progress=False)

    restore_evaluation = interrupt_evaluation(monkeypatch, at_call=3)  # validation of epoch 3
    with pytest.raises(KeyboardInterrupt):
        train_run(config, tmp_path / "resumed", progress=False)
    assert not is_complete(tmp_path / "resumed")
    assert [r["epoch"] for r in _records(tmp_path / "resumed")] == [1, 2]
    # Simulate a kill after the checkpoint but before the epochs.jsonl line: resume rebuilds it.
    lines = (tmp_path / "resumed" / "epochs.jsonl").read_text().splitlines()
    (tmp_path / "resumed" / "epochs.jsonl").write_text(lines[0] + "\n")
    # ... or after the checkpoint but before best.safetensors: resume restores it from the checkpoint.
    stale = {k: torch.full_like(v, 7.0) for k, v in _weights(tmp_path / "resumed").items()}
    save_file(stale, str(tmp_path / "resumed" / "best.safetensors"))
    restore_evaluation()

    resumed = train_run(config, tmp_path / "resumed", progress=False)
    assert resumed == reference
    full, again = _weights(tmp_path / "full"), _weights(tmp_path / "resumed")
    assert all(torch.equal(full[k], again[k]) for k in full)
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in _records(tmp_path / "full")]
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in _records(tmp_path / "resumed")] == strip


class _HookedLogReg(LogisticRegression):
    seen: list[int] = []

    def on_epoch_start(self, epoch: int) -> bool:
        _HookedLogReg.seen.append(epoch)
        return False


HOOKED_SPEC = ModelSpec(
    name="test-hooked-logreg",
    description="logreg recording on_epoch_start calls (tests only)",
    config_cls=LogRegConfig,
    build=lambda config, data: _HookedLogReg(data.vocab_size),
    training=TrainingDefaults(lr=0.05, weight_decay=0.0, epochs=3, batch_size=8, selection_metric="auc"),
)


def test_epoch_start_hook_and_model_defaults(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    registry.get_spec("logreg")  # load the built-in models first
    monkeypatch.setitem(registry._REGISTRY, HOOKED_SPEC.name, HOOKED_SPEC)  # only for this test
    _HookedLogReg.seen.clear()
    config = RunConfig(model="test-hooked-logreg", data=str(tiny_jsonl))
    metrics = train_run(config, tmp_path / "run", progress=False)
    assert _HookedLogReg.seen == [1, 2, 3]  # epochs from TrainingDefaults
    assert json.loads((tmp_path / "run" / "meta.json").read_text())["selection_metric"] == "auc"
    assert metrics["validation_best"] == max(r["validation"]["auc"] for r in _records(tmp_path / "run"))


class _ResettingLogReg(LogisticRegression):
    def on_epoch_start(self, epoch: int) -> bool:
        return epoch == 2  # a phase change before epoch 2 (docs/design/cem.md D19)


def test_true_from_epoch_start_clears_the_optimiser_state(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    registry.get_spec("logreg")
    seen: dict[str, list[list[int]]] = {}
    real_train_epoch = trainer._train_epoch

    def recording(model, optimizer, inputs, on_step):  # type: ignore[no-untyped-def]
        steps = [int(state["step"]) for state in optimizer.state.values()]
        seen.setdefault(type(model).__name__, []).append(sorted(set(steps)))
        return real_train_epoch(model, optimizer, inputs, on_step)

    monkeypatch.setattr(trainer, "_train_epoch", recording)
    for cls in (_ResettingLogReg, _HookedLogReg):
        spec = ModelSpec(
            name=f"test-{cls.__name__.lower()}",
            description="logreg with an on_epoch_start hook (tests only)",
            config_cls=LogRegConfig,
            build=lambda config, data, cls=cls: cls(data.vocab_size),
            training=HOOKED_SPEC.training,
        )
        monkeypatch.setitem(registry._REGISTRY, spec.name, spec)
        train_run(RunConfig(model=spec.name, data=str(tiny_jsonl)), tmp_path / spec.name, progress=False)
    kept, reset = seen["_HookedLogReg"], seen["_ResettingLogReg"]
    assert kept[0] == [] and kept[1] and kept[2][0] == 2 * kept[1][0]  # Adam's step count runs on
    assert reset[0] == [] and reset[1] == [] and reset[2] == kept[1]  # cleared before epoch 2 only


class _PretrainingLogReg(LogisticRegression):
    def selectable_epoch(self, epoch: int) -> bool:
        return epoch > 2  # epochs 1-2 stand for a pretraining phase (docs/design/cem.md D20)


def _register_pretraining(monkeypatch: pytest.MonkeyPatch, epochs: int) -> str:
    registry.get_spec("logreg")
    spec = ModelSpec(
        name="test-pretraining-logreg",
        description="logreg whose first two epochs are not selectable (tests only)",
        config_cls=LogRegConfig,
        build=lambda config, data: _PretrainingLogReg(data.vocab_size),
        training=HOOKED_SPEC.training.model_copy(update={"epochs": epochs}),
    )
    monkeypatch.setitem(registry._REGISTRY, spec.name, spec)
    return spec.name


def test_pretraining_epochs_are_never_selected(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    name = _register_pretraining(monkeypatch, epochs=3)
    metrics = train_run(RunConfig(model=name, data=str(tiny_jsonl)), tmp_path / "run", progress=False)
    records = _records(tmp_path / "run")
    assert [r["selectable"] for r in records] == [False, False, True]
    assert not any(r["is_best"] for r in records[:2])
    # AUC after epoch 1 is > 0, so the old rule would have selected it.
    assert records[0]["selection_value"] > 0
    assert metrics["selected_epoch"] == 3


def test_a_run_that_is_all_pretraining_is_refused(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    name = _register_pretraining(monkeypatch, epochs=2)
    with pytest.raises(ValueError, match="no epoch could be selected"):
        train_run(RunConfig(model=name, data=str(tiny_jsonl)), tmp_path / "run", progress=False)


def test_dami_shuffle_bug_feeds_the_misaligned_epoch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = tmp_path / "feat.jsonl"
    write_jsonl(make_dialogues(30, seed=2, dami_features=True), data)
    seen: list[list] = []
    real_iterate = trainer.iterate_batches

    def recording_iterate(dialogues, batch_size, truncation, order=None):  # type: ignore[no-untyped-def]
        seen.append([dialogues[i] for i in order] if order is not None else list(dialogues))
        return real_iterate(dialogues, batch_size, truncation, order=order)

    monkeypatch.setattr(trainer, "iterate_batches", recording_iterate)
    for bug in (False, True):
        seen.clear()
        config = _config(data, epochs=1, seed=7, dami_shuffle_bug=bug)
        train_run(config, tmp_path / f"run-{bug}", progress=False)
        train = trainer.prepare_data(config.resolved()).split.train
        order = trainer.epoch_order(len(train), 7, 1)
        expected = dami_misaligned_epoch(train, order) if bug else [train[i] for i in order]
        assert seen[0] == expected
    # The bug changes features of some dialogues only, never ids or labels.
    assert expected != [train[i] for i in order]
    assert [d.id for d in expected] == [train[i].id for i in order]


def test_training_split_without_labels_is_refused(tmp_path: Path) -> None:
    dialogues = make_dialogues(20, seed=4)
    for d in dialogues:
        for u in d.utterances:
            u.label = None
    write_jsonl(dialogues, tmp_path / "unlabelled.jsonl")
    with pytest.raises(ValueError, match="no handoff labels"):
        train_run(_config(tmp_path / "unlabelled.jsonl"), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_real_clothing_run(data_dir: Path, tmp_path: Path) -> None:
    if not (data_dir / "clothing" / "eval.pkl").exists():
        pytest.skip("clothing pickles not in the data dir")
    config = _config("clothing", data_dir=str(data_dir), epochs=1, max_steps_per_epoch=2, batch_size=16)
    metrics = train_run(config, tmp_path / "run", progress=False)
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    info = meta["data_info"]
    # clothing ships a 2297 x 200 embedding matrix, TF, POS and the (degenerate) sentiment score.
    assert info["embeddings_shape"] == [2297, 200] and info["vocab_size"] >= 2297
    assert info["has_term_frequency"] and info["has_pos"] and info["has_sentiment_score"]
    assert not info["has_satisfaction"]
    assert meta["protocol"] == "public-subset"
    sizes = meta["split_sizes"]
    assert sizes["train"] + sizes["validation"] + sizes["test"] == 700  # eval + test pooled
    test = split_part_for_run(
        RunConfig.model_validate(json.loads((tmp_path / "run" / "config.json").read_text())), None, "test"
    )
    assert metrics["n_dialogues"] == sizes["test"] == len(test)
    # logreg has no truncation, so every utterance of the test part is scored.
    assert metrics["n_utterances"] == sum(len(d) for d in test)
    assert 0.0 <= metrics["f1"] <= 1.0 and "satisfaction_accuracy" not in metrics


@pytest.mark.parametrize("mode", ["causal", "faithful"])
def test_utterances_past_the_slot_count_are_counted_and_said(
    mode: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """docs/design/general.md D1: training keeps the first N utterances and says what it leaves
    out, per part, in the progress output, meta.json and metrics.json."""
    from mhch.data.batching import beyond_limit

    data = tmp_path / "long.jsonl"
    write_jsonl(make_dialogues(30, seed=5, dami_features=True), data)
    params = {"embedding_dim": 4, "rnn_dim": 4, "dense_dim": 4, "slots": 3, "mode": mode}
    config = RunConfig(model="dami", data=str(data), epochs=1, max_steps_per_epoch=1, model_params=params)
    metrics = train_run(config, tmp_path / "run", progress=True)
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    split = trainer.prepare_data(config.resolved()).split
    for part in ("train", "validation", "test"):
        expected = beyond_limit(getattr(split, part), 3)
        assert meta["beyond_slots"][part] == expected.as_dict()
        if part != "train":
            assert metrics["beyond_slots"][part] == expected.as_dict()
    train_counts = meta["beyond_slots"]["train"]
    assert train_counts["dialogues"] > 0 and train_counts["labelled"] > 0
    assert meta["beyond_slots"]["scored_past_limit"] == ("window" if mode == "causal" else "no")
    assert "train" not in metrics["beyond_slots"]
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("note: dami has 3 utterance slots"))
    assert f"train {train_counts['dialogues']} of {train_counts['total_dialogues']} dialogues" in line
    assert ("sliding window" in line) == (mode == "causal") and ("not causal" in line) == (mode == "faithful")


def test_a_selection_metric_the_data_cannot_give_is_refused_before_training(
    tiny_jsonl: Path, tmp_path: Path
) -> None:
    """RSSN selects on satisfaction Macro-F1; on data without satisfaction labels the run used
    to train a whole epoch and then fail at selection."""
    config = RunConfig(model="rssn", data=str(tiny_jsonl), epochs=1, model_params={"rnn_dim": 4})
    refused = r"rssn selects its epoch on .*satisfaction labels, and the data carry none"
    with pytest.raises(ValueError, match=refused):
        train_run(config, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "epochs.jsonl").exists()


def test_a_finished_run_refuses_data_that_changed_since(tmp_path: Path) -> None:
    """Training a finished run again on an edited file must not hand back the old metrics, and
    evaluating it on its "test" part of the edited file (a different split) is refused too."""
    from mhch import api

    data = tmp_path / "logs.jsonl"
    write_jsonl(make_dialogues(40, seed=0), data)
    run_dir = tmp_path / "run"
    first = train_run(_config(data, epochs=1), run_dir, progress=False)
    assert train_run(_config(data, epochs=1), run_dir, progress=False) == first  # unchanged: returned as is
    assert api.evaluate(run_dir)["f1"] == pytest.approx(first["f1"])
    write_jsonl(make_dialogues(42, seed=0), data)  # two more dialogues
    with pytest.raises(
        RunConfigMismatch, match=r"the data \(.*\) changed since this run finished.*another --out"
    ):
        train_run(_config(data, epochs=1), run_dir, progress=False)
    for part in ("test", "validation"):
        with pytest.raises(ValueError, match=rf"data changed since the run trained on it.*its {part} part"):
            api.evaluate(run_dir, split=part)
    with pytest.raises(
        ValueError, match="data changed since the run trained on it"
    ):  # the same file, spelt otherwise
        api.evaluate(run_dir, data=str(data.parent / "." / data.name))
    # another file, named explicitly, is the same split protocol on other data: allowed
    other = tmp_path / "other.jsonl"
    write_jsonl(make_dialogues(42, seed=0), other)
    assert "f1" in api.evaluate(run_dir, data=str(other))
