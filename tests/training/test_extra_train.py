"""RunConfig.extra_train: unlabelled (or silver-labelled) dialogues join the training part only,
for models with a user network; the handoff output gets no gradient from them."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from ssa_corpus import write_random_corpus
from training_helpers import record_trained_ids

import mhch.training.extra_train as extra_train
from mhch.catalog import build_model
from mhch.data.batching import collate
from mhch.data.registry import load_dataset
from mhch.data.schema import Handoff, Role, Sentiment
from mhch.data.splits import content_key
from mhch.training.config import RunConfig
from mhch.training.data import prepare_data
from mhch.training.identity import run_id
from mhch.training.trainer import train_run

# slots=8: the corpus has at most 6 utterances a dialogue, and 50 slots cost seconds a step
TINY_RSSN = {
    "embedding_dim": 8,
    "rnn_dim": 4,
    "dense_dim": 8,
    "attention_size": 4,
    "heads": 2,
    "ff_dim": 8,
    "slots": 8,
}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_random_corpus(tmp_path_factory.mktemp("ssa") / "data")


def _config(corpus: Path, **overrides: object) -> RunConfig:
    base: dict = {
        "model": "rssn",
        "model_params": TINY_RSSN,
        "data": "makeup2",
        "data_dir": str(corpus),
        "extra_train": "ssa-makeup-train",
        "epochs": 1,
        "batch_size": 8,
    }
    base.update(overrides)
    return RunConfig(**base)


def test_off_by_default_so_existing_run_ids_do_not_change() -> None:
    plain = RunConfig(model="rssn", data="makeup2")
    assert plain.extra_train is None and plain.extra_train_labels is None
    assert run_id(plain) == "rssn-makeup2-fold0-seed0"
    with_extra = run_id(RunConfig(model="rssn", data="makeup2", extra_train="ssa-makeup-train"))
    silver = RunConfig(
        model="rssn", data="makeup2", extra_train="ssa-makeup-train", extra_train_labels="silver"
    )
    assert len({run_id(plain), with_extra, run_id(silver)}) == 3
    with pytest.raises(ValueError, match="extra_train_labels='silver' needs extra_train"):
        RunConfig(model="rssn", data="makeup2", extra_train_labels="silver")


@pytest.mark.parametrize("fold", range(5))
def test_extra_dialogues_join_the_training_part_only(corpus: Path, fold: int) -> None:
    data = prepare_data(_config(corpus, fold=fold))
    extra = load_dataset("ssa-makeup-train", corpus).parts["train"]
    assert data.extra is not None and len(data.extra.dialogues) == len(extra) == 30
    assert data.training_dialogues == [*data.split.train, *data.extra.dialogues]
    held_out = {content_key(d) for d in (*data.split.validation, *data.split.test)}
    held_out_ids = {d.id for d in (*data.split.validation, *data.split.test)}
    assert not any(content_key(d) in held_out or d.id in held_out_ids for d in data.extra.dialogues)
    assert all(u.label is None for d in data.extra.dialogues for u in d.utterances)
    # the fold's own parts are those of a run without extra data
    plain = prepare_data(_config(corpus, fold=fold, extra_train=None))
    for part in ("train", "validation", "test"):
        assert [d.id for d in getattr(data.split, part)] == [d.id for d in getattr(plain.split, part)]
    # the vocabulary grows by the fresh ids: 20 new words after Makeup2's 10055 rows
    assert (plain.data_info.vocab_size, data.data_info.vocab_size) == (10055, 10075)
    assert max(t for d in data.extra.dialogues for u in d.utterances for t in u.token_ids or []) == 10074


def test_a_leaked_dialogue_is_refused(corpus: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = _config(corpus)
    test_dialogue = prepare_data(config).split.test[0]
    real_load = extra_train.load_dataset

    def leaking_load(name: str, data_dir: str | None = None):  # type: ignore[no-untyped-def]
        dataset = real_load(name, data_dir=data_dir)
        leaked = replace(test_dialogue, id="train_999")
        return replace(dataset, parts={"train": [*dataset.parts["train"], leaked]})

    monkeypatch.setattr(extra_train, "load_dataset", leaking_load)
    with pytest.raises(ValueError, match="1 dialogue\\(s\\) equal a validation or test dialogue.*train_999"):
        prepare_data(config)


def test_silver_labels_follow_the_sentiment_rule(corpus: Path) -> None:
    data = prepare_data(_config(corpus, extra_train_labels="silver"))
    assert data.extra is not None
    utterances = [u for d in data.extra.dialogues for u in d.utterances]
    expected = [
        Handoff.TRANSFERABLE
        if u.role is Role.CUSTOMER and u.sentiment is Sentiment.NEGATIVE
        else Handoff.NORMAL
        for u in utterances
    ]
    assert [u.label for u in utterances] == expected and Handoff.TRANSFERABLE in expected
    assert data.extra.to_meta()["handoff_labels"] == "silver"


@pytest.mark.parametrize("model", ["dami", "logreg", "cem-dami-c", "dami-cem-backbone"])
def test_models_without_a_user_network_are_refused(corpus: Path, model: str) -> None:
    with pytest.raises(ValueError, match=f"model '{model}' has no user network.*cem-rssn-full"):
        prepare_data(_config(corpus, model=model, model_params={}))


@pytest.mark.parametrize("model", ["dami", "logreg"])
def test_silver_labels_train_models_without_a_user_network(corpus: Path, model: str) -> None:
    """With silver handoff labels the extra dialogues have labels, so every model trains on them."""
    data = prepare_data(_config(corpus, model=model, model_params={}, extra_train_labels="silver"))
    assert data.extra is not None and data.extra.in_epochs
    assert any(u.label is Handoff.TRANSFERABLE for d in data.extra.dialogues for u in d.utterances)


def test_a_dataset_it_does_not_extend_is_named_before_the_model(corpus: Path, tiny_jsonl: Path) -> None:
    with pytest.raises(ValueError, match="in the word ids of 'makeup2', not of 'tiny'"):
        prepare_data(_config(corpus, data=str(tiny_jsonl), model="dami", model_params={}))


def test_extra_data_must_extend_the_run_dataset(corpus: Path, tiny_jsonl: Path) -> None:
    with pytest.raises(ValueError, match="in the word ids of 'makeup2', not of 'tiny'"):
        prepare_data(_config(corpus, data=str(tiny_jsonl)))
    with pytest.raises(ValueError, match="'ssa-makeup' is not a dataset that extends another"):
        prepare_data(_config(corpus, extra_train="ssa-makeup"))


def _handoff_gradient(model: torch.nn.Module, batch) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[no-untyped-def]
    """d loss / d handoff output, and d loss / d satisfaction_probs. Under the code preset the
    loss reads the raw adjusted product, not the decision share in handoff_probs
    (docs/design/cem.md D22), so that is the handoff output to probe."""
    model.train()
    output = model(batch)
    loss = model.loss(output, batch).total
    handoff = output.extras.get("adjusted_product", output.handoff_probs)
    grads = torch.autograd.grad(
        loss, [handoff, output.satisfaction_probs], allow_unused=True, materialize_grads=True
    )
    return grads[0], grads[1]


@pytest.mark.parametrize(
    ("model", "params", "epoch"),
    [
        ("rssn", {**TINY_RSSN, "sentiment_loss_weight": 0.5}, 1),
        ("rssn-cem-backbone", TINY_RSSN, 1),
        ("cem-rssn-full", {"backbone": TINY_RSSN}, 1),  # the cost-simulator pretraining phase
        ("cem-rssn-full", {"backbone": TINY_RSSN}, 21),  # the main phase: NLL + cost
        ("cem-rssn-full", {"backbone": TINY_RSSN, "preset": "code"}, 1),  # sqrt-weighted NLL, code cost
        ("cem-rssn-c", {"backbone": TINY_RSSN}, 21),
    ],
)
def test_unlabelled_dialogues_pass_no_gradient_through_the_handoff_output(
    corpus: Path, model: str, params: dict, epoch: int
) -> None:
    data = prepare_data(_config(corpus, model=model, model_params=params))
    assert data.extra is not None
    torch.manual_seed(0)
    net, _ = build_model(model, params, data.data_info)
    net.on_epoch_start(epoch)
    labelled, unlabelled = data.split.train[:3], data.extra.dialogues[:3]
    handoff, satisfaction = _handoff_gradient(net, collate([*unlabelled, *labelled], net.truncation))
    assert torch.count_nonzero(handoff[:3]) == 0, "an unlabelled dialogue reached the handoff output"
    assert torch.count_nonzero(handoff[3:]) > 0
    assert torch.count_nonzero(satisfaction[:3]) > 0  # the user network still learns from them
    only_unlabelled, satisfaction = _handoff_gradient(net, collate(unlabelled, net.truncation))
    assert torch.count_nonzero(only_unlabelled) == 0 and torch.count_nonzero(satisfaction) > 0


def test_a_semi_supervised_run_trains_on_the_extra_dialogues_and_says_so(
    corpus: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    trained = record_trained_ids(monkeypatch)
    run_dir = tmp_path / "run"
    config = _config(corpus, max_steps_per_epoch=2)
    train_run(config, run_dir, progress=False)
    meta = json.loads((run_dir / "meta.json").read_text())
    data = prepare_data(config)
    assert meta["extra_train"] == {
        "data": "ssa-makeup-train",
        "fingerprint": load_dataset("ssa-makeup-train", corpus).fingerprint,
        "dialogues": 30,
        "utterances": sum(len(d) for d in data.extra.dialogues),  # type: ignore[union-attr]
        "vocab_size": 10075,
        "handoff_labels": "none",
        "content_digest": load_dataset("ssa-makeup-train", corpus).details["content_digest"],
    }
    assert meta["split_sizes"]["train"] == len(data.split.train)  # the fold's own train part
    assert meta["data_info"]["vocab_size"] == 10075
    # the epoch is drawn from the fold's train part and the extra dialogues, nothing else
    assert trained == [[d.id for d in data.training_dialogues]]
    assert json.loads((run_dir / "config.json").read_text())["extra_train"] == "ssa-makeup-train"

    plain_dir = tmp_path / "plain"
    train_run(_config(corpus, extra_train=None, max_steps_per_epoch=1), plain_dir, progress=False)
    assert json.loads((plain_dir / "meta.json").read_text())["extra_train"] is None


def test_what_the_slot_count_cuts_from_the_extra_dialogues_is_counted(corpus: Path, tmp_path: Path) -> None:
    from mhch.data.batching import beyond_limit
    from mhch.training.trainer import beyond_slots_line

    run_dir = tmp_path / "run"
    config = _config(corpus, max_steps_per_epoch=1, model_params=TINY_RSSN | {"slots": 3})
    train_run(config, run_dir, progress=False)
    meta = json.loads((run_dir / "meta.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    extra = prepare_data(config).extra
    assert extra is not None
    expected = beyond_limit(extra.dialogues, 3).as_dict()
    assert expected["dialogues"] > 0  # the corpus has dialogues of up to 6 utterances
    assert meta["beyond_slots"]["extra_train"] == expected
    assert "extra_train" not in metrics["beyond_slots"]  # metrics count the tested parts only
    line = beyond_slots_line(meta["beyond_slots"], "rssn")
    assert line is not None and f"extra_train {expected['dialogues']} of {len(extra.dialogues)}" in line


def test_a_run_refuses_to_resume_when_the_extra_data_changed(corpus: Path, tmp_path: Path) -> None:
    from mhch.training.trainer import RunConfigMismatch

    run_dir = tmp_path / "run"
    config = _config(corpus, max_steps_per_epoch=1)
    train_run(config, run_dir, progress=False)
    (run_dir / "metrics.json").unlink()
    meta = json.loads((run_dir / "meta.json").read_text())
    meta["extra_train"]["fingerprint"] = "0" * 64
    (run_dir / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RunConfigMismatch, match="extra training data changed"):
        train_run(config, run_dir, progress=False)
    # the same inputs derived into other dialogues (a derivation changed without a version bump)
    meta["extra_train"]["fingerprint"] = load_dataset("ssa-makeup-train", corpus).fingerprint
    meta["extra_train"]["content_digest"] = "1" * 64
    (run_dir / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RunConfigMismatch, match="content digest 111111111111"):
        train_run(config, run_dir, progress=False)
    del meta["extra_train"]["content_digest"]  # a run from before the digest was recorded resumes
    (run_dir / "meta.json").write_text(json.dumps(meta))
    train_run(config, run_dir, progress=False)


def test_a_finished_run_refuses_extra_data_that_changed_since(corpus: Path, tmp_path: Path) -> None:
    """Training a finished run again handed back its metrics whatever the extra data now holds."""
    from mhch.training.trainer import RunConfigMismatch

    run_dir = tmp_path / "run"
    config = _config(corpus, max_steps_per_epoch=1)
    first = train_run(config, run_dir, progress=False)
    assert train_run(config, run_dir, progress=False) == first  # unchanged: its metrics, as they are
    meta = json.loads((run_dir / "meta.json").read_text())
    meta["extra_train"]["fingerprint"] = "0" * 64  # as if ssa-makeup-train had changed since
    (run_dir / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(
        RunConfigMismatch, match=r"extra training data \(ssa-makeup-train\) changed since this run finished"
    ):
        train_run(config, run_dir, progress=False)


def test_a_grid_refuses_a_run_whose_extra_data_changed_since(corpus: Path, tmp_path: Path) -> None:
    """The grid's preflight compared only the base data's fingerprint: a run made with other extra
    dialogues failed hours in (or, complete, was reported beside new ones)."""
    from typer.testing import CliRunner

    from mhch.cli.main import app

    params = "\n".join(f"{k} = {v}" for k, v in TINY_RSSN.items())
    grid = tmp_path / "grid.toml"
    grid.write_text(
        '[grid]\nname = "x"\ndatasets = ["makeup2"]\nmodels = ["rssn"]\nfolds = [0]\nseeds = [0]\n\n'
        "[overrides]\nepochs = 1\nbatch_size = 8\nmax_steps_per_epoch = 1\n"
        'extra_train = "ssa-makeup-train"\n\n'
        f"[params.rssn]\n{params}\n",
        encoding="utf-8",
    )
    args = ["reproduce", "--grid", str(grid), "--out", str(tmp_path / "o"), "--jobs", "1"]
    args += ["--data-dir", str(corpus)]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    (run_dir,) = (tmp_path / "o" / "runs").iterdir()
    meta = json.loads((run_dir / "meta.json").read_text())
    meta["extra_train"]["fingerprint"] = "0" * 64  # as if ssa-makeup-train had changed since
    (run_dir / "meta.json").write_text(json.dumps(meta))
    result = CliRunner().invoke(app, [*args, "--dry-run", "--no-calibrate"])
    assert result.exit_code == 2, result.output
    assert f"{run_dir.name}: its complete run trained on other extra training data than ssa-makeup-train" in (
        result.output
    )


def test_the_train_command_says_what_the_extra_dialogues_add(corpus: Path, tmp_path: Path) -> None:
    """`mhch train --extra-train` names the dialogues it added and their labels, and warns where a
    default sentiment weight of 0 leaves them only the satisfaction head to train."""
    from typer.testing import CliRunner

    from mhch.cli.main import app

    params = [arg for k, v in TINY_RSSN.items() for arg in ("--param", f"{k}={v}")]
    base = ["train", "--model", "rssn", "--data", "makeup2", "--data-dir", str(corpus), "--epochs", "1",
            "--batch-size", "8", "--no-progress", "--extra-train", "ssa-makeup-train", *params]  # fmt: skip
    plain = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "a")])
    assert plain.exit_code == 0, plain.output
    n = len(load_dataset("ssa-makeup-train", data_dir=str(corpus)).all_dialogues())
    assert f"extra training dialogues: {n} of ssa-makeup-train, handoff labels none" in plain.output
    assert "sentiment_loss_weight is 0" in plain.output
    weighted = CliRunner().invoke(
        app, [*base, "--param", "sentiment_loss_weight=0.3", "--out", str(tmp_path / "b")]
    )
    assert weighted.exit_code == 0 and "sentiment_loss_weight is 0" not in weighted.output, weighted.output
    silver = CliRunner().invoke(app, [*base, "--extra-train-labels", "silver", "--out", str(tmp_path / "c")])
    assert silver.exit_code == 0, silver.output
    assert "handoff labels silver" in silver.output and "sentiment_loss_weight is 0" not in silver.output


def test_training_on_the_extension_itself_points_to_extra_train(corpus: Path) -> None:
    with pytest.raises(ValueError, match="no eval or test part.*extends 'makeup2'.*extra_train"):
        prepare_data(_config(corpus, data="ssa-makeup-train", extra_train=None))


def test_a_model_with_training_statistics_counts_the_silver_dialogues_it_trains_on(
    corpus: Path, tmp_path: Path
) -> None:
    """logreg's balanced class weight comes from what its epochs train on: with silver-labelled
    extra dialogues, the fold's training part and those dialogues together."""
    from mhch.models.logreg import _balanced_weight

    config = _config(corpus, model="logreg", model_params={}, extra_train_labels="silver")
    data = prepare_data(config)
    assert data.extra is not None and data.extra.in_epochs
    train_run(config, tmp_path / "run", progress=False)
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert meta["handoff_class_weight"] == pytest.approx(_balanced_weight(data.training_dialogues))
    assert _balanced_weight(data.training_dialogues) != pytest.approx(_balanced_weight(data.split.train))
