"""The dry run's cost model: a masked-LM model's pretraining phase and a run's own word2vec are counted."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from mhch.experiments.estimate import calibrate, run_seconds
from mhch.training.config import RunConfig
from mhch.training.data import prepare_data
from mhch.training.pretraining import mlm_corpus

TINY_BERT = {"hidden_dim": 8, "layers": 1, "heads": 2, "ff_dim": 16, "mlm_epochs": 2, "mlm_batch_size": 16}


def test_the_masked_lm_phase_is_timed_and_added_once_per_run(tiny_jsonl: Path) -> None:
    config = RunConfig(model="bert", data=str(tiny_jsonl), epochs=1, model_params=TINY_BERT)
    cost, sizes = calibrate(config)
    data = prepare_data(config.resolved())
    corpus = mlm_corpus(data.pretraining_dialogues, 50)
    assert cost.pretraining_steps == 2 * math.ceil(len(corpus) / 16)
    assert cost.pretraining_seconds > 0
    _, _, seconds = run_seconds(config, cost, sizes)
    _, _, without = run_seconds(config, type(cost)(cost.step_seconds, cost.eval_dialogue_seconds), sizes)
    assert seconds - without == pytest.approx(cost.pretraining_seconds)


def test_a_model_without_pretraining_costs_none(tiny_jsonl: Path) -> None:
    config = RunConfig(model="logreg", data=str(tiny_jsonl), epochs=1)
    cost, _ = calibrate(config)
    assert (cost.pretraining_seconds, cost.pretraining_steps) == (0.0, 0)


def test_like_for_like_baselines_cost_as_their_backbone() -> None:
    from mhch.experiments.estimate import family

    assert family("rssn-cem-backbone") == "rssn" and family("dami-cem-backbone") == "dami"
    assert family("cem-rssn-full") == "rssn" and family("han") == "han"


def _finished_run(
    out: Path, name: str, config: RunConfig, epochs: list[dict], cpu: str | None = None
) -> None:
    run = out / "runs" / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(config.model_dump_json())
    if cpu is not None:
        (run / "meta.json").write_text(json.dumps({"environment": {"cpu": cpu}}))
    (run / "epochs.jsonl").write_text("".join(json.dumps(line) + "\n" for line in epochs))
    (run / "metrics.json").write_text("{}")


def test_complete_runs_in_the_output_directory_set_the_cost_of_their_setting(
    tiny_jsonl: Path, tmp_path: Path
) -> None:
    from mhch.experiments.estimate import estimate_grid, measured_costs
    from mhch.experiments.grid import GridRun

    han = RunConfig(model="han", data=str(tiny_jsonl), epochs=3, batch_size=4)
    bert = RunConfig(model="bert", data=str(tiny_jsonl), epochs=3, batch_size=4, model_params=TINY_BERT)
    for seed, per_step in ((0, 0.2), (1, 0.4), (2, 0.3)):  # median 0.3 s per step
        lines = [{"epoch": e, "steps": 5, "seconds": 5 * per_step} for e in (1, 2)]
        _finished_run(tmp_path, f"han-{seed}", han.model_copy(update={"seed": seed}), lines)
    mlm = [{"mlm_epoch": 1, "seconds": 30.0}, {"mlm_epoch": 2, "seconds": 30.0}]
    _finished_run(tmp_path, "bert-0", bert, [*mlm, {"epoch": 1, "steps": 2, "seconds": 2.0}])
    (tmp_path / "runs" / "broken").mkdir()
    (tmp_path / "runs" / "broken" / "metrics.json").write_text("{}")  # no config: skipped
    measured = measured_costs(tmp_path / "runs")

    causal_han = han.model_copy(update={"seed": 5, "model_params": {"mode": "causal"}})
    todo = [
        GridRun(name="a", config=han.model_copy(update={"seed": 3})),
        GridRun(name="b", config=causal_han),
        GridRun(name="c", config=bert.model_copy(update={"seed": 1})),
    ]
    estimate = estimate_grid(todo, 2, calibrated=False, measured=measured)
    by_name = {e.run.name: e for e in estimate.runs}
    a, b, c = by_name["a"], by_name["b"], by_name["c"]
    assert a.seconds == pytest.approx(a.epochs * a.steps_per_epoch * 0.3 + 4.0)
    assert b.seconds == pytest.approx(a.seconds)  # another mode: the same model's runs
    assert c.seconds == pytest.approx(c.epochs * c.steps_per_epoch * 1.0 + 60.0 + 4.0)
    # every setting measured: no "for the others" pointing at settings that do not exist
    assert estimate.source.startswith("measured by complete runs") and "others" not in estimate.source
    assert any("the same model, params, data, batch and extra data" in n for n in estimate.notes)
    assert any("the same model, data, batch and extra data" in n for n in estimate.notes)
    # a setting no run has measured falls back as before
    logreg = GridRun(name="d", config=RunConfig(model="logreg", data=str(tiny_jsonl), epochs=1))
    assert estimate_grid([logreg], 1, calibrated=False, measured=measured).source.startswith("table")
    mixed = estimate_grid([todo[0], logreg], 1, calibrated=False, measured=measured).source
    assert mixed.startswith("measured by complete runs in the output directory for 1 setting(s)")
    assert mixed.endswith("for the others")


def test_runs_on_this_cpu_price_the_grid_where_there_are_some(tiny_jsonl: Path, tmp_path: Path) -> None:
    from mhch.experiments.estimate import estimate_grid, measured_costs
    from mhch.experiments.grid import GridRun

    han = RunConfig(model="han", data=str(tiny_jsonl), epochs=3, batch_size=4)
    # two runs copied from a faster machine, one that predates the record, one made here
    for seed, per_step, cpu in (
        (0, 0.1, "Fast CPU"),
        (1, 0.1, "Fast CPU"),
        (2, 0.2, None),
        (3, 0.5, "This CPU"),
    ):
        lines = [{"epoch": 1, "steps": 5, "seconds": 5 * per_step}]
        _finished_run(tmp_path, f"han-{seed}", han.model_copy(update={"seed": seed}), lines, cpu)
    todo = [GridRun(name="a", config=han.model_copy(update={"seed": 9}))]
    cases = (
        ("This CPU", 1, 0.5, "on this CPU", "on this CPU (0.50 s per step)"),
        # on a third machine every run counts (median of 0.1, 0.1, 0.2, 0.5), and the note says where they ran
        (
            "Slow CPU",
            4,
            0.15,
            "on another CPU (Fast CPU, This CPU; some did not record theirs)",
            "may be faster",
        ),
    )
    for cpu, runs, step, machine, note in cases:
        measured = measured_costs(tmp_path / "runs", cpu=cpu)
        found = measured.lookup(todo[0].config.resolved())
        assert (
            found is not None and found[0].runs == runs and found[0].cost.step_seconds == pytest.approx(step)
        )
        assert found[0].machine == machine
        estimate = estimate_grid(todo, 1, calibrated=False, measured=measured)
        assert any(note in n for n in estimate.notes), estimate.notes


def test_a_close_setting_on_this_cpu_beats_this_setting_on_another(tiny_jsonl: Path, tmp_path: Path) -> None:
    from mhch.experiments.estimate import measured_costs

    han = RunConfig(model="han", data=str(tiny_jsonl), epochs=3, batch_size=4)
    causal = han.model_copy(update={"model_params": {"mode": "causal"}})
    for name, config, per_step, cpu in (
        ("a", han, 0.1, "Fast CPU"),
        ("b", han, 0.1, "Fast CPU"),
        ("c", causal, 0.5, "This CPU"),
    ):
        _finished_run(tmp_path, name, config, [{"epoch": 1, "steps": 5, "seconds": 5 * per_step}], cpu)
    found = measured_costs(tmp_path / "runs", cpu="This CPU").lookup(han.resolved())
    assert found is not None
    cost, exact = found
    assert (cost.cost.step_seconds, cost.runs, cost.machine, exact) == (
        pytest.approx(0.5),
        1,
        "on this CPU",
        False,
    )
    # elsewhere the exact setting's runs win, and every one of them recorded its CPU
    found = measured_costs(tmp_path / "runs", cpu="Slow CPU").lookup(han.resolved())
    assert found is not None and found[1] is True
    assert found[0].machine == "on another CPU (Fast CPU)" and found[0].cost.step_seconds == pytest.approx(
        0.1
    )


def test_the_cpu_is_named_with_its_family_model_and_stepping() -> None:
    from mhch.training.rundir import describe_cpu

    block = (
        "vendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\nstepping\t: 1\n"
    )
    older = block.replace(": 26", ": 25").replace(": 2\n", ": 1\n")
    assert describe_cpu(block + "\n" + older) == "AMD EPYC (AuthenticAMD family 26 model 2 stepping 1)"
    assert describe_cpu(older) != describe_cpu(block)  # same model name, another generation
    assert describe_cpu("") != ""  # no /proc/cpuinfo: the platform's name


def test_a_run_training_its_own_word2vec_pays_for_its_passes(tiny_jsonl: Path) -> None:
    from mhch.experiments.estimate import WORD2VEC_TOKENS_PER_SECOND, UnitCost, split_sizes
    from mhch.training.word_vectors import plan_word_vectors

    base = RunConfig(model="rssn", data=str(tiny_jsonl), epochs=1, batch_size=4)
    sizes = {
        name: split_sizes(base.model_copy(update=update))
        for name, update in {
            "random": {},
            "w2v": {"word_vectors": "word2vec"},
            "w2v12": {"word_vectors": "word2vec", "word2vec_epochs": 12},
            "logreg": {"model": "logreg", "word_vectors": "word2vec"},
        }.items()
    }
    config = base.model_copy(update={"word_vectors": "word2vec"}).resolved()
    data = prepare_data(config)
    tokens = plan_word_vectors(config, data).corpus_tokens(data)
    assert tokens == sum(len(u.token_ids or []) for d in data.split.train for u in d.utterances) > 0
    assert sizes["random"].word2vec_token_passes == sizes["logreg"].word2vec_token_passes == 0
    assert (sizes["w2v"].word2vec_token_passes, sizes["w2v12"].word2vec_token_passes) == (
        5 * tokens,
        12 * tokens,
    )
    cost = UnitCost(0.0, 0.0)
    _, _, plain = run_seconds(base, cost, sizes["random"])
    _, _, longer = run_seconds(base, cost, sizes["w2v12"])
    assert longer - plain == pytest.approx(12 * tokens / WORD2VEC_TOKENS_PER_SECOND)


def test_the_estimate_prepares_each_split_once_whatever_the_models(
    tiny_jsonl: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Split sizes were prepared once per model and fold: minutes per model on a large raw-text file."""
    import mhch.training.data as data_module
    from mhch.experiments.estimate import estimate_grid
    from mhch.experiments.grid import expand, parse_grid

    calls: list[int] = []
    real = data_module.prepare_data
    monkeypatch.setattr(data_module, "prepare_data", lambda config: calls.append(config.fold) or real(config))
    grid = f"""[grid]\ndatasets = ["{tiny_jsonl}"]\nmodels = ["logreg", "rssn", "dami"]\nfolds = [0, 1]
[overrides]\nword_vectors = "word2vec"\n"""
    runs = expand(parse_grid(grid, "t.toml")).runs
    estimate = estimate_grid(runs, 2, calibrated=False)
    assert len(estimate.runs) == 6 and sorted(calls) == [0, 1]
    noted = [n for n in estimate.notes if "trains its own word2vec" in n]
    assert len(noted) == 2 and all("on fold 0" in n for n in noted)  # rssn and dami, once each
