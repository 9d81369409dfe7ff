"""Run identity: run directory names and the report's setting ids, from one definition."""

from __future__ import annotations

from pathlib import Path

from mhch.experiments.grid import expand, load_grid
from mhch.training.config import RunConfig
from mhch.training.identity import DEFAULT_SETTING, config_hash, run_id, setting_id

REPO = Path(__file__).resolve().parents[2]


def test_run_names_are_deterministic_and_hash_only_what_changes_results() -> None:
    plain = RunConfig(model="rssn", data="makeup2", fold=2, seed=1)
    assert run_id(plain) == "rssn-makeup2-fold2-seed1"
    # where the data lives, or on which device, is not part of a run's identity
    assert run_id(plain.model_copy(update={"data_dir": "/x", "device": "cuda"})) == run_id(plain)
    a = RunConfig(model="cem-rssn-full", data="makeup2", model_params={"eta_c": 0.1})
    b = RunConfig(model="cem-rssn-full", data="makeup2", model_params={"eta_c": 1.0})
    assert run_id(a) != run_id(b)
    assert run_id(a).startswith("cem-rssn-full-makeup2-fold0-seed0-") and len(run_id(a).split("-")[-1]) == 8
    assert run_id(RunConfig(model="rssn", data="/tmp/my data.jsonl")) == "rssn-my_data-fold0-seed0"


def test_existing_run_directory_names_are_kept() -> None:
    # The names of docs/results/makeup2-fold0-report.md's run directories.
    config = RunConfig(model="rssn", data="makeup2", seed=2, epochs=40, batch_size=32)
    assert run_id(config) == "rssn-makeup2-fold0-seed2-504c820c"
    cem = RunConfig(model="cem-rssn-full", data="makeup2", epochs=40, model_params={"pre_epochs": 10})
    assert run_id(cem) == "cem-rssn-full-makeup2-fold0-seed0-8eab76b7"
    sweep = cem.model_copy(update={"model_params": {"pre_epochs": 10, "eta_c": 1.0}})
    assert run_id(sweep) == "cem-rssn-full-makeup2-fold0-seed0-a8b542ef"


def test_a_grid_runs_setting_id_is_its_directory_hash() -> None:
    """From the saved (resolved) config alone, the report finds the hash the directory name
    ends with; a sweep run shares its main-grid sibling's setting."""
    spec = load_grid(REPO / "docs" / "results" / "grid-makeup2-fold0.toml")
    runs = expand(spec, is_available=lambda _name: True).runs
    assert len(runs) == 15
    for run in runs:
        saved = run.config.resolved().model_dump(mode="json")  # what config.json holds
        sibling = run.config.model_copy(
            update={"model_params": {k: v for k, v in run.config.model_params.items() if k != "eta_c"}}
        )
        assert setting_id(saved) == config_hash(sibling)
        assert setting_id(saved) == setting_id(run.config)
        if not run.in_sweep:
            assert run.name.endswith(f"-{setting_id(saved)}")
    # fold and seed never separate settings; the device and data directory neither
    saved = runs[0].config.resolved().model_dump(mode="json")
    assert setting_id(saved | {"fold": 3, "seed": 9, "device": "cuda", "data_dir": "/x"}) == setting_id(saved)
    assert setting_id(saved | {"threshold": 0.3}) != setting_id(saved)


def test_setting_ids_of_defaults_and_unknown_models() -> None:
    plain = RunConfig(model="rssn", data="makeup2")
    assert setting_id(plain.resolved().model_dump(mode="json")) == DEFAULT_SETTING
    # a model this installation does not know (read from an old run directory) still gets one
    other = {"model": "foo", "data": "synth", "epochs": 3, "some_new_field": 1}
    assert setting_id(other) != setting_id(other | {"epochs": 4}) != DEFAULT_SETTING


def test_word_vectors_at_its_default_changes_no_run_name_or_setting() -> None:
    """Runs saved before the option existed keep their names and settings; any other value is
    another run."""
    plain = RunConfig(model="dami", data="makeup2")
    assert run_id(plain) == "dami-makeup2-fold0-seed0"
    assert run_id(plain.model_copy(update={"word_vectors": "dataset"})) == run_id(plain)
    w2v = plain.model_copy(update={"word_vectors": "word2vec"})
    assert run_id(w2v) != run_id(plain) and setting_id(w2v) != DEFAULT_SETTING
    saved = plain.resolved().model_dump(mode="json")
    assert setting_id(saved) == DEFAULT_SETTING
    del saved["word_vectors"]  # a config.json written before the field existed
    assert setting_id(saved) == DEFAULT_SETTING


def test_word2vec_epochs_at_gensims_default_name_the_default_run() -> None:
    w2v = RunConfig(model="rssn", data="makeup2", word_vectors="word2vec")
    assert run_id(w2v.model_copy(update={"word2vec_epochs": None})) == run_id(w2v)
    # an explicit 5 trains the same vectors: the same run and setting
    explicit = RunConfig(model="rssn", data="makeup2", word_vectors="word2vec", word2vec_epochs=5)
    assert explicit.word2vec_epochs is None and run_id(explicit) == run_id(w2v)
    longer = RunConfig(model="rssn", data="makeup2", word_vectors="word2vec", word2vec_epochs=50)
    assert run_id(longer) != run_id(w2v)
    assert setting_id(longer.resolved().model_dump(mode="json")) != setting_id(
        w2v.resolved().model_dump(mode="json")
    )
    saved = w2v.resolved().model_dump(mode="json")
    expected = setting_id(saved)
    for added in ("word2vec_epochs", "word2vec_extra_text"):  # written before the fields existed
        del saved[added]
    assert setting_id(saved) == expected
