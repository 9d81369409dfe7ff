"""Grid files: parsing, clear errors and expansion (restrict, fallback, sweep)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mhch.experiments.grid import (
    GridError,
    expand,
    load_grid,
    load_profile,
    missing_reason,
    parse_grid,
)

GRID = """
[grid]
name = "t"
datasets = ["makeup2", "clothing"]
models = ["rssn", "cem-rssn-full", "dami"]
folds = [0, 1]
seeds = [3]

[restrict]
rssn = ["makeup2"]
cem-rssn-full = ["makeup2"]

[overrides]
epochs = 1
max_steps_per_epoch = 2

[params.rssn]
rnn_dim = 8

[sweep]
model = "cem-rssn-full"
values = [0.0, 0.01, 1.0]
datasets = ["makeup2"]
"""


def everything(_name: str) -> bool:
    return True


def test_expansion_follows_restrict_and_dedupes_the_default_eta_c() -> None:
    spec = parse_grid(GRID, "t.toml")
    exp = expand(spec, is_available=everything)
    cells = [(r.config.model, r.config.data, r.config.fold, r.in_sweep) for r in exp.runs]
    main = [c for c in cells if not c[3]]
    # makeup2: rssn, cem-rssn-full, dami; clothing: dami only (restrict) -> 4 x 2 folds
    assert len(main) == 8
    assert ("rssn", "clothing", 0, False) not in cells and ("dami", "clothing", 1, False) in cells
    # sweep: 3 values x 2 folds, but eta_c = 0.01 is CEM's default = the main grid's run
    sweep = [r for r in exp.runs if r.in_sweep]
    assert sorted({r.config.model_params["eta_c"] for r in sweep}) == [0.0, 1.0]
    assert len(sweep) == 4
    assert len({r.name for r in exp.runs}) == len(exp.runs) == 12
    first = exp.runs[0].config
    assert (first.epochs, first.max_steps_per_epoch, first.seed, first.n_folds) == (1, 2, 3, 5)
    assert first.model_params == {"rnn_dim": 8}


def test_main_grid_runs_fold_and_seed_outermost() -> None:
    text = GRID.replace("seeds = [3]", "seeds = [3, 4]")
    runs = expand(parse_grid(text, "t.toml"), is_available=everything).runs
    main = [r.config for r in runs if not r.in_sweep]
    blocks = [(c.fold, c.seed) for c in main]
    # every model of (fold 0, seed 3) before any run of seed 4, and seed 4 before fold 1
    assert blocks == sorted(blocks)
    assert [c.model for c in main[:4]] == ["rssn", "cem-rssn-full", "dami", "dami"]


def test_sweep_seeds_limit_the_sweep_and_follow_narrowing() -> None:
    # [sweep] is the last table of GRID
    text = GRID.replace("seeds = [3]", "seeds = [3, 4]").rstrip() + "\nseeds = [4]\n"
    spec = parse_grid(text, "t.toml")
    sweep = [r.config for r in expand(spec, is_available=everything).runs if r.in_sweep]
    assert {c.seed for c in sweep} == {4} and len(sweep) == 4  # eta_c 0 and 1 x 2 folds
    narrowed = expand(spec.narrowed(seeds=[3]), is_available=everything)
    assert not [r for r in narrowed.runs if r.in_sweep]
    assert any("sweep skipped: none of its seeds [4]" in n for n in narrowed.notes)
    with pytest.raises(GridError, match=r"sweep.seeds \[7\] are not among grid.seeds"):
        parse_grid(text.replace("seeds = [4]\n", "seeds = [7]\n"), "t.toml")


def test_a_sweep_value_equal_to_the_main_grids_names_the_same_run() -> None:
    """values is a list of numbers: 8 of an integer parameter must stay the integer 8 (as 8.0 it
    hashed to another setting and trained the same run twice)."""
    text = GRID.split("[sweep]")[0] + '[sweep]\nmodel = "rssn"\nparam = "rnn_dim"\nvalues = [8, 4]\n'
    runs = expand(parse_grid(text, "t.toml"), is_available=everything).runs
    rssn = [r for r in runs if r.config.model == "rssn"]
    assert {type(r.config.model_params["rnn_dim"]) for r in rssn} == {int}
    assert len({r.name for r in rssn}) == 4  # rnn_dim 8 (main grid and sweep: one run) and 4, x 2 folds
    floats = expand(parse_grid(GRID, "t.toml"), is_available=everything).runs  # eta_c stays a float
    assert {type(r.config.model_params.get("eta_c", 0.01)) for r in floats if r.in_sweep} == {float}


def test_model_overrides_apply_to_one_model_and_win_over_overrides() -> None:
    text = GRID + "\n[model_overrides.dami]\nbatch_size = 4\nmax_steps_per_epoch = 9\n"
    runs = expand(parse_grid(text, "t.toml"), is_available=everything).runs
    by_model = {r.config.model: r.config for r in runs if not r.in_sweep}
    assert (by_model["dami"].batch_size, by_model["dami"].max_steps_per_epoch) == (4, 9)
    assert (by_model["rssn"].batch_size, by_model["rssn"].max_steps_per_epoch) == (None, 2)
    # a different training setting is a different run directory
    assert len({r.name for r in runs}) == len(runs)
    with pytest.raises(GridError, match=r"model_overrides.dami: \['seed'\] cannot be set"):
        parse_grid(GRID + "\n[model_overrides.dami]\nseed = 1\n", "t.toml")
    with pytest.raises(GridError, match=r"\[model_overrides.dam\]: unknown model 'dam'"):
        expand(parse_grid(GRID + "\n[model_overrides.dam]\nepochs = 1\n", "t.toml"), is_available=everything)


def test_word_vectors_can_be_set_for_every_run_or_one_model() -> None:
    text = GRID + '\n[model_overrides.dami]\nword_vectors = "word2vec-only"\n'
    text = text.replace("[overrides]\n", '[overrides]\nword_vectors = "word2vec"\n')
    runs = expand(parse_grid(text, "t.toml"), is_available=everything).runs
    by_model = {r.config.model: r.config.word_vectors for r in runs}
    assert by_model == {"rssn": "word2vec", "cem-rssn-full": "word2vec", "dami": "word2vec-only"}


def test_missing_dataset_is_replaced_by_the_fallback_everywhere() -> None:
    text = GRID.replace("seeds = [3]", 'seeds = [3]\nfallback_dataset = "synth"')
    exp = expand(parse_grid(text, "t.toml"), is_available=lambda name: name != "makeup2")
    assert exp.datasets == ["synth", "clothing"]
    assert any("makeup2" in n and "synth" in n for n in exp.notes)
    # restrict and sweep lists follow the substitution: the RSSN family and the sweep go to synth
    on = {(r.config.model, r.config.data) for r in exp.runs}
    assert ("rssn", "synth") in on and ("rssn", "clothing") not in on
    assert {r.config.data for r in exp.runs if r.in_sweep} == {"synth"}


def test_missing_dataset_without_fallback_is_skipped_or_an_error() -> None:
    with pytest.raises(GridError, match=r"t\.toml: dataset 'clothing' not found"):
        expand(parse_grid(GRID, "t.toml"), is_available=lambda name: name != "clothing")
    text = GRID.replace("seeds = [3]", "seeds = [3]\nskip_missing = true")
    exp = expand(parse_grid(text, "t.toml"), is_available=lambda name: name != "clothing")
    assert exp.datasets == ["makeup2"] and any("skipped" in n for n in exp.notes)


def test_a_dataset_with_its_original_split_runs_one_fold() -> None:
    exp = expand(
        parse_grid(GRID, "t.toml"), is_available=everything, original_split=lambda d: d == "clothing"
    )
    assert {r.config.fold for r in exp.runs if r.config.data == "clothing"} == {0}
    assert {r.config.fold for r in exp.runs if r.config.data == "makeup2"} == {0, 1}
    assert any("'clothing' has its original" in n for n in exp.notes)


def test_narrowing_opens_unnamed_datasets_and_drops_a_sweep_without_its_model() -> None:
    spec = parse_grid(GRID, "t.toml").narrowed(datasets=["synth"], models=["rssn"], seeds=[0, 1])
    exp = expand(spec, is_available=everything)
    # synth is named in no restrict list, so rssn runs on it; the sweep model is gone
    assert {(r.config.model, r.config.data) for r in exp.runs} == {("rssn", "synth")}
    assert len(exp.runs) == 4
    assert any("sweep skipped" in n for n in exp.notes)


def test_a_model_typo_on_the_command_line_is_blamed_on_the_option() -> None:
    with pytest.raises(GridError, match=r"^--models rssn,rsn: unknown model 'rsn'"):
        parse_grid(GRID, "t.toml").narrowed(models=["rssn", "rsn"])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[grid\nmodels = 1", "t.toml: not valid TOML"),
        ('[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\nfold = [0]', "grid.fold: Extra inputs"),
        ('[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\nfolds = [7]', r"folds \[7\] outside 0..4"),
        ('[grid]\ndatasets = ["synth"]\nmodels = ["rssn", "rssn"]', "lists a value twice"),
        ('[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\n[overrides]\nseed = 3', r"overrides: \['seed'\]"),
        ('[grid]\ndatasets = []\nmodels = ["rssn"]', "grid.datasets"),
    ],
)
def test_bad_grid_files_name_the_file_and_the_problem(text: str, message: str) -> None:
    with pytest.raises(GridError, match=message):
        parse_grid(text, "t.toml")


def test_unknown_models_and_bad_params_fail_before_running() -> None:
    with pytest.raises(GridError, match=r"grid.models: unknown model 'rsn' \(did you mean 'rssn'\?\)"):
        parse_grid('[grid]\ndatasets = ["synth"]\nmodels = ["rsn"]', "t.toml")
    # a typo in grid.models is named as such, not as a sweep naming a model the grid lacks
    with pytest.raises(GridError, match="grid.models: unknown model 'cem-rsn-full'"):
        parse_grid(GRID.replace('"cem-rssn-full", "dami"]', '"cem-rsn-full", "dami"]'), "t.toml")
    bad_param = parse_grid(
        '[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\n[params.rssn]\nrnn = 3', "t.toml"
    )
    with pytest.raises(GridError, match="params.rssn: rnn: Extra inputs"):
        expand(bad_param, is_available=everything)


def test_load_grid_reports_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(GridError, match="cannot read grid file"):
        load_grid(tmp_path / "nope.toml")
    path = tmp_path / "mine.toml"
    path.write_text('[grid]\ndatasets = ["synth"]\nmodels = ["rssn"]\n', encoding="utf-8")
    assert load_grid(path).name == "mine"


def test_shipped_profiles_expand() -> None:
    quick = expand(load_profile("quick"), is_available=everything)
    # makeup2: 4 RSSN-family models; clothing: DAMI + CEM-DAMI(C); x 3 seeds; sweep 1 x 3
    # (the sweep's eta_c = 0.01 point is the main grid's run)
    assert len(quick.runs) == (4 + 2) * 3 + 1 * 3
    assert all(r.config.epochs == 3 and r.config.max_steps_per_epoch for r in quick.runs)
    paper = load_profile("paper")
    full = expand(paper, is_available=everything)
    assert all(r.config.epochs is None for r in full.runs)  # the documented defaults
    # Table 1 family (2 models + the like-for-like backbone x 2 datasets) + Table 3 family (5 + the
    # like-for-like backbone x 2) = 18 cells x 15 + sweep 7 x 15
    assert len(full.runs) == 18 * 15 + 7 * 15
    assert {"rssn-cem-backbone", "dami-cem-backbone"} <= {r.config.model for r in full.runs}
    with pytest.raises(GridError, match="unknown profile"):
        load_profile("fast")


def test_availability_checks_files_under_the_data_dir(data_dir: Path, tmp_path: Path) -> None:
    assert missing_reason("makeup2", str(data_dir)) is None
    assert missing_reason("synth", str(tmp_path)) is None
    reason = missing_reason("makeup2", str(tmp_path))
    assert reason is not None and "makeup2/eval.pkl" in reason
    assert missing_reason(str(tmp_path / "none.jsonl")) is not None
    with pytest.raises(GridError, match="unknown dataset"):
        missing_reason("makeup9", str(data_dir))


def test_extra_train_is_a_grid_switch_for_one_model() -> None:
    text = (
        GRID + '\n[model_overrides.rssn]\nextra_train = "ssa-makeup-train"\nextra_train_labels = "silver"\n'
    )
    runs = [r for r in expand(parse_grid(text, "t.toml"), is_available=everything).runs if not r.in_sweep]
    by_model = {r.config.model: r for r in runs}
    assert (by_model["rssn"].config.extra_train, by_model["rssn"].config.extra_train_labels) == (
        "ssa-makeup-train",
        "silver",
    )
    assert by_model["dami"].config.extra_train is None
    plain = {r.config.model: r for r in expand(parse_grid(GRID, "t.toml"), is_available=everything).runs}
    assert by_model["rssn"].name != plain["rssn"].name  # its own run directory
    assert by_model["dami"].name == plain["dami"].name


def _one_run_grid(data: str, model: str, overrides: str) -> str:
    return f'[grid]\nname = "x"\ndatasets = ["{data}"]\nmodels = ["{model}"]\n\n[overrides]\n{overrides}\n'


@pytest.mark.parametrize(
    ("data", "model", "overrides", "message"),
    [
        ("clothing", "rssn", 'extra_train = "ssa-makeup-train"',
         r"in the word ids of 'makeup2', not of 'clothing'"),
        ("makeup2", "rssn", 'word_vectors = "word2vec"\nword2vec_extra_text = "makeup2"',
         r"word2vec_extra_text 'makeup2' is not a dataset that extends another"),
        ("makeup2", "dami", 'extra_train = "ssa-makeup-train"', r"model 'dami' has no user network"),
        ("makeup2", "dami", 'extra_train = "ssa-makeup-train"', r"or give them silver handoff labels"),
    ],
)  # fmt: skip
def test_extra_data_that_cannot_apply_fails_when_the_grid_is_planned(
    data: str, model: str, overrides: str, message: str
) -> None:
    """Checked for every run before any runs: a typo or a wrong dataset does not wait hours for the
    run that names it."""
    with pytest.raises(GridError, match=rf"x.toml: run {model} on {data}: .*{message}"):
        expand(parse_grid(_one_run_grid(data, model, overrides), "x.toml"), is_available=everything)


def test_extra_data_in_a_grid_of_two_datasets_says_to_split_it() -> None:
    text = _one_run_grid("makeup2", "rssn", 'extra_train = "ssa-makeup-train"').replace(
        'datasets = ["makeup2"]', 'datasets = ["makeup2", "clothing"]'
    )
    with pytest.raises(GridError, match="not of 'clothing'.*give each dataset a grid file of its own"):
        expand(parse_grid(text, "x.toml"), is_available=everything)


def test_silver_extra_dialogues_plan_for_a_model_without_a_user_network() -> None:
    overrides = 'extra_train = "ssa-makeup-train"\nextra_train_labels = "silver"'
    runs = expand(
        parse_grid(_one_run_grid("makeup2", "dami", overrides), "x.toml"), is_available=everything
    ).runs
    assert [(r.config.model, r.config.extra_train_labels) for r in runs] == [("dami", "silver")]


@pytest.mark.parametrize(
    ("change", "message"),
    [  # typos that used to drop the sweep or a model's runs without a word
        (
            ('model = "cem-rssn-full"', 'model = "cem-rssn-u"'),
            r"sweep.model 'cem-rssn-u' is not among grid.models",
        ),
        (('datasets = ["makeup2"]\n"""', 'datasets = ["makeup3"]\n"""'), r"sweep.datasets \['makeup3'\]"),
        (
            ('rssn = ["makeup2"]', 'rssn = ["makeup3"]'),
            r"restrict.rssn: \['makeup3'\] are not among grid.datasets",
        ),
    ],
)
def test_typos_in_the_sweep_and_restrict_tables_are_errors(change: tuple[str, str], message: str) -> None:
    assert change[0] in GRID + '"""'
    text = (GRID + '"""').replace(*change).removesuffix('"""')
    with pytest.raises(GridError, match=message):
        parse_grid(text, "t.toml")


def test_a_restrict_table_for_an_unknown_model_and_every_sweep_value_are_checked() -> None:
    typo = parse_grid(GRID.replace('rssn = ["makeup2"]', 'rsn = ["makeup2"]'), "t.toml")
    with pytest.raises(GridError, match=r"\[restrict.rsn\]: unknown model 'rsn'"):
        expand(typo, is_available=everything)
    # only the first value used to be validated: a bad later one failed its run, after the others trained
    late = parse_grid(GRID.replace("values = [0.0, 0.01, 1.0]", "values = [0.5, -0.1]"), "t.toml")
    with pytest.raises(GridError, match=r"sweep.values\[1\] = -0.1 \(eta_c of cem-rssn-full\): eta_c"):
        expand(late, is_available=everything)


def test_a_model_that_restrict_leaves_without_runs_is_noted() -> None:
    spec = parse_grid(GRID, "t.toml").narrowed(datasets=["clothing"])  # rssn family: makeup2 only
    exp = expand(spec, is_available=everything)
    assert {r.config.model for r in exp.runs} == {"dami"}
    assert "no runs for rssn, cem-rssn-full: [restrict] keeps them off every dataset" in " ".join(exp.notes)


def test_datasets_named_on_the_command_line_are_never_swapped_for_the_fallback() -> None:
    spec = parse_grid(GRID.replace("seeds = [3]", 'seeds = [3]\nfallback_dataset = "synth"'), "t.toml")
    assert {r.config.data for r in expand(spec, is_available=lambda n: n == "synth").runs} == {"synth"}
    with pytest.raises(GridError, match="dataset 'clothes' not found; or drop it with --data"):
        expand(spec.narrowed(datasets=["clothes"]), is_available=lambda n: n == "synth")


def test_command_line_values_and_the_fallback_are_named_in_their_errors(tmp_path: Path) -> None:
    spec = parse_grid(GRID, "t.toml")
    with pytest.raises(GridError, match=r"t.toml with --folds 7: .*grid.folds \[7\] outside 0..4"):
        spec.narrowed(folds=[7])
    typo = parse_grid(
        '[grid]\ndatasets = ["clothes"]\nmodels = ["logreg"]\nfallback_dataset = "synht"', "f.toml"
    )
    with pytest.raises(GridError, match=r"f.toml: grid.fallback_dataset: unknown dataset 'synht'"):
        expand(typo, data_dir=str(tmp_path))  # clothes is missing under the empty data dir


def test_a_table_for_a_model_the_grid_does_not_run_is_refused() -> None:
    """[params.cem-rssn-u] written for cem-rssn-full was ignored without a word."""
    for table in ("params", "model_overrides"):
        key = "rnn_dim = 8" if table == "params" else "epochs = 3"
        with pytest.raises(GridError, match=rf"\[{table}.cem-rssn-u\] names a model that grid.models"):
            parse_grid(GRID + f"\n[{table}.cem-rssn-u]\n{key}\n", "t.toml")
