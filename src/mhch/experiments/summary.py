"""Mean ± sd of test metrics over the complete runs under OUT/runs/ (or a folder of `mhch train`
run directories), one Markdown row per dataset, word vectors, model and setting, with AUC (which
`mhch report`'s tables leave out), the degenerate count and the selected epochs; then paired (by
fold and seed) and Welch t-tests of every setting against a reference. `mhch summarise` prints them:

    mhch summarise docs/results/cem-dami-remedies --reference dami-cem-backbone

``--reference-setting DATA VECTORS`` tests every setting instead against the same model and
parameters at that data and vectors label (each issue-15 step against the rows without extra data),
with the paper's number for the model where it has one and the share of the reference's gap to it
that the step closes (the mean difference over the gap, for F1 and GT-I):

    mhch summarise docs/results/ssa-makeup2 --reference-setting makeup2 "word2vec 50 ep"

(quote a label with spaces; the vectors column of the plain table shows each label).
``--reference-with FIELD=VALUE`` makes the reference the setting there that has this config value,
whatever the row's: each step against a control that differs in one more field as well,

    mhch summarise docs/results/ssa-makeup2 --reference-setting makeup2 \
        "word2vec 50 ep+ssa-makeup-train text" --reference-with batch_size=5

``--paper 1`` (or 3) prints instead the paper's Table 1 (or 3) layout for one dataset: our mean ± sd
beside the paper's number for every model, whether the run was causal or faithful, each model's rank
by F1 on both sides, and Spearman's and Kendall's rank correlations over the models both have:

    mhch summarise docs/results/table1-clothing --paper 1 --data clothing

Reads config.json, meta.json and metrics.json only (no model, no data). Unlike the report, which
groups runs by their setting hash, rows here are labelled by what differs (params, lr, extra data,
vectors), so a reader sees the setting in the row.
"""

from __future__ import annotations

import json
import re
import statistics
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

from scipy import stats

from mhch.catalog import get_spec
from mhch.experiments.paper_numbers import TABLE1, TABLE3, model_label
from mhch.experiments.records import is_cem
from mhch.experiments.stats import format_p
from mhch.training.identity import digest, setting_fields
from mhch.training.word_vectors import model_embedding_dim

METRICS = ("f1", "macro_f1", "gt_1", "gt_2", "gt_3", "ic", "auc")
HEADER = ("F1", "Mac.F1", "GT-I", "GT-II", "GT-III", "IC", "AUC")

Key = tuple[str, str, str, str]  # dataset, word vectors, model, params


def setting_label(config: dict) -> str:
    """The model parameters, and lr / weight_decay where a run changed its model's documented
    ones (a rerun at another learning rate is its own row, never averaged with the documented one)."""
    params = dict(sorted((config.get("model_params") or {}).items()))
    try:
        defaults = get_spec(config["model"]).training
    except KeyError:
        defaults = None
    for field in ("lr", "weight_decay"):
        value = config.get(field)
        if defaults is not None and value is not None and value != getattr(defaults, field):
            params[field] = value
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in params.items()) or "-"


def data_label(config: dict) -> str:
    """The dataset, and the extra training dialogues (and their labels) a run added to it."""
    extra = config.get("extra_train")
    if not extra:
        return config["data"]
    labels = config.get("extra_train_labels")
    return f"{config['data']}+{extra}" + (f" ({labels})" if labels else "")


def vectors_label(config: dict, meta: dict) -> str:
    """The config's word_vectors option, or where the table started where that says more (meta.json:
    random, word2vec), word2vec's epochs where they are not gensim's default, and the extra text
    word2vec read."""
    option = config.get("word_vectors", "dataset")
    source = (meta.get("word_vectors") or {}).get("source")
    # a model without a table keeps the option, so it is compared with the models beside it
    vectors = source if source in ("random", "word2vec") else option
    if config.get("word2vec_epochs") is not None and source in ("word2vec", "none"):  # none: logreg
        vectors += f" {config['word2vec_epochs']} ep"
    text = config.get("word2vec_extra_text")
    return f"{vectors}+{text} text" if text else vectors


def _cell(values: list[float]) -> str:
    if len(values) == 1:
        return f"{100 * values[0]:.1f}"
    return f"{100 * statistics.mean(values):.1f} ± {100 * statistics.stdev(values):.1f}"


def _causality(meta: dict) -> str:
    mode = meta.get("model_mode")
    if mode in ("causal", "faithful"):
        return mode
    causal = meta.get("model_causal")
    return "?" if causal is None else ("causal" if causal else "faithful")


class SummaryError(ValueError):
    """A folder or run record the summary cannot read, named with what is wrong."""


def _same_metrics(a: dict, b: dict) -> bool:
    """Equal metrics, an undefined one (NaN) equal to itself: the same run in two folders."""
    return a.keys() == b.keys() and all(
        a[k] == b[k]
        or (isinstance(a[k], float) and isinstance(b[k], float) and a[k] != a[k] and b[k] != b[k])
        for k in a
    )


def _read(path: Path, what: str, needs: tuple[str, ...], numbers: tuple[str, ...] = ()) -> dict:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise SummaryError(f"{path}: unreadable {what} ({err})") from None
    if not isinstance(value, dict):
        raise SummaryError(f"{path}: the {what} is not a JSON object")
    missing = [k for k in (*needs, *numbers) if k not in value]
    if missing:
        raise SummaryError(f"{path}: the {what} lacks {', '.join(missing)}")
    for k in numbers:  # an undefined metric (an AUC on one class) is written null
        if value[k] is None:
            value[k] = float("nan")
    odd = [k for k in numbers if isinstance(value[k], bool) or not isinstance(value[k], int | float)]
    if odd:
        raise SummaryError(f"{path}: the {what} holds no number for {', '.join(odd)}")
    return value


# Fields a row's labels already show (params, data, vectors): a setting that differs only in the
# others (batch size, epochs, threshold, ...) gets them added to its params label.
_LABELLED_FIELDS = frozenset(
    {"model_params", "lr", "weight_decay", "extra_train", "extra_train_labels", "word_vectors"}
    | {"word2vec_epochs", "word2vec_extra_text"}
)


def _run_dirs(out: str) -> list[Path]:
    """OUT/runs/<run> as `mhch reproduce` writes it, a folder of `mhch train` run directories, or
    one run directory."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise SummaryError(f"{out}: not a directory (give a run directory or a folder of them)")
    if not path.is_dir():
        raise SummaryError(f"{out}: no such directory")
    if (path / "config.json").exists():
        return [path]
    root = path / "runs" if (path / "runs").is_dir() else path
    return sorted(p for p in root.iterdir() if p.is_dir())


def load(
    outs: list[str],
    folds: set[int] | None = None,
    *,
    metrics_needed: tuple[str, ...] = (),
    incomplete: list[Path] | None = None,
    fields: dict[Key, dict] | None = None,
    configs: dict[Key, dict] | None = None,
    folds_present: set[int] | None = None,
) -> dict[Key, dict[tuple[int, int], dict]]:
    """The complete runs under each OUT/runs/ (or OUT/ itself where it has no runs/, or OUT where it
    is one run), of ``folds`` only if given, grouped by setting: every config field that changes a
    result (:func:`mhch.training.identity.setting_fields`), so runs of two settings never pool.
    Run directories without metrics.json are appended to ``incomplete``; ``fields``, where given,
    receives each group's setting fields, and ``configs`` one of its runs' config.json (resolved, so
    a field at its default has its value there). ``folds_present`` receives the folds of every
    complete run, those left out by ``folds`` too (to say which there are)."""
    # label key -> full setting (canonical JSON) -> (its fields, (fold, seed) -> (run dir, metrics))
    raw: dict[Key, dict[str, tuple[dict, dict[tuple[int, int], tuple[Path, dict]]]]] = defaultdict(dict)
    # (label key, full setting) -> a run's config: two models' settings can spell the same fields
    config_of: dict[tuple[Key, str], dict] = {}
    for out in outs:
        for run in _run_dirs(out):
            if not (run / "metrics.json").exists():
                if incomplete is not None:
                    incomplete.append(run)
                continue
            config = _read(run / "config.json", "run config", ("model", "data", "fold", "seed"))
            if folds_present is not None:
                folds_present.add(config["fold"])
            if folds is not None and config["fold"] not in folds:
                continue
            needs = (*METRICS, *metrics_needed, "selected_epoch")
            metrics = _read(run / "metrics.json", "test metrics", (), numbers=needs)
            meta_path = run / "meta.json"
            meta = _read(meta_path, "run metadata", ()) if meta_path.exists() else {}
            metrics = metrics | {"_causality": _causality(meta)}
            key = (data_label(config), vectors_label(config, meta), config["model"], setting_label(config))
            setting = setting_fields(config, ignore=())
            full = json.dumps(setting, sort_keys=True, default=str)
            _fields, runs = raw[key].setdefault(full, (setting, {}))
            config_of.setdefault((key, full), config)
            at = (config["fold"], config["seed"])
            if at in runs and not _same_metrics(runs[at][1], metrics):
                raise SummaryError(
                    f"{runs[at][0]} and {run}: two runs of one setting at fold {at[0]}, seed {at[1]} with "
                    "different metrics; summarise them apart"
                )
            runs[at] = (run, metrics)
    groups: dict[Key, dict[tuple[int, int], dict]] = {}
    for key, settings in raw.items():
        for full, (setting, runs) in settings.items():
            distinct = _distinct_key(key, setting, [f for f, _ in settings.values()], config_of[key, full])
            groups[distinct] = {at: metrics for at, (_run, metrics) in runs.items()}
            if fields is not None:
                fields[distinct] = setting
            if configs is not None:
                configs[distinct] = config_of[key, full]
    return groups


def _distinct_key(key: Key, fields: dict, siblings: list[dict], config: dict | None = None) -> Key:
    """``key``, its params label extended by the fields in which its setting differs from the other
    settings that share its labels (none when it is alone); a field at its default shows the value
    the run's ``config`` resolved it to (a default batch is 128, not null)."""
    if len(siblings) == 1:
        return key
    names = {k for f in siblings for k in f} - _LABELLED_FIELDS
    differing = sorted(k for k in names if len({json.dumps(f.get(k), default=str) for f in siblings}) > 1)
    resolved = config or {}
    extra = ", ".join(f"{k}={json.dumps(fields.get(k, resolved.get(k)), default=str)}" for k in differing)
    if not extra:  # they differ only in how a labelled field is spelt: the setting's hash tells them apart
        extra = f"setting={digest(fields)}"
    data, vectors, model, params = key
    return data, vectors, model, extra if params == "-" else f"{params}, {extra}"


def table(groups: dict[Key, dict[tuple[int, int], dict]]) -> list[str]:
    lines = [
        "| data | vectors | model | params | n | degenerate | selected epoch | " + " | ".join(HEADER) + " |",
        "|---" * (7 + len(HEADER)) + "|",
    ]
    for (data, vectors, model, params), runs in sorted(groups.items()):
        values = list(runs.values())
        degenerate = sum(1 for m in values if m.get("degenerate"))
        epochs = sorted(m["selected_epoch"] for m in values)
        cells = [_cell([m[k] for m in values]) for k in METRICS]
        lines.append(
            f"| {data} | {vectors} | {model} | {params} | {len(values)} | {degenerate}/{len(values)} | "
            f"{', '.join(map(str, epochs))} | " + " | ".join(cells) + " |"
        )
    return [*lines, "", TABLE_NOTE]


# The report's Table 1 and ``--paper 1`` show DAMI's Mac.F1 (a few tenths apart), so say which this is.
TABLE_NOTE = (
    "Test metrics in %, mean ± sd (ddof = 1) over the n runs; Mac.F1 = mean of the two classes' F1 "
    "(sklearn's macro), where the report's Table 1 and `--paper 1` give DAMI's F1 of macro P and macro R."
)


TESTED = ("f1", "gt_1", "ic", "auc")  # what the t-test tables show unless asked for others


def tested_metrics(names: list[str] | None) -> tuple[str, ...]:
    """The metrics the t-test tables show: ``names`` in the given order (every one of
    :data:`METRICS`, duplicates dropped), or :data:`TESTED`; an unknown name is refused by name."""
    if not names:
        return TESTED
    unknown = [n for n in names if n not in METRICS]
    if unknown:
        raise SummaryError(
            f"--metrics: {', '.join(unknown)} {'is' if len(unknown) == 1 else 'are'} not a metric "
            f"(choose among {', '.join(METRICS)})"
        )
    return tuple(dict.fromkeys(names))


def _p(value: float) -> str:
    """A p-value as the report writes it (3 places, or 2.90e-04 below 0.001 rather than 0.000), "n/a"
    where the test is undefined (fewer than 2 runs, zero variance)."""
    return "n/a" if value != value else format_p(value)


def _paired(
    runs: dict[tuple[int, int], dict], ref: dict[tuple[int, int], dict], metric: str
) -> tuple[float, float, int]:
    """(mean difference in points, two-sided paired t-test p, pairs) of runs against ref over the
    (fold, seed) pairs both have; p is NaN under 2 pairs."""
    shared = sorted(set(runs) & set(ref))
    a = [runs[k][metric] for k in shared]
    b = [ref[k][metric] for k in shared]
    diff = 100 * (statistics.mean(a) - statistics.mean(b)) if shared else float("nan")
    # Differences without variance (degenerate runs on both sides, say) give t = inf and p = 0:
    # undefined, not significant, as the report has it
    constant = len({x - y for x, y in zip(a, b, strict=True)}) <= 1
    with warnings.catch_warnings():  # nearly equal samples: scipy warns, the p printed says it
        warnings.simplefilter("ignore", RuntimeWarning)
        paired = stats.ttest_rel(a, b).pvalue if len(shared) > 1 and not constant else float("nan")
    return diff, float(paired), len(shared)


def _welch(a: list[float], b: list[float]) -> float:
    """Welch's two-sided p; undefined (NaN) where neither sample varies or one has a single run."""
    if len(a) < 2 or len(b) < 2 or (len(set(a)) == 1 and len(set(b)) == 1):
        return float("nan")
    with warnings.catch_warnings():  # nearly equal samples: scipy warns, the p printed says it
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def _test_rows(
    key: Key,
    runs: dict[tuple[int, int], dict],
    ref: dict[tuple[int, int], dict],
    gap: bool = False,
    metrics: tuple[str, ...] = TESTED,
) -> list[str]:
    """One row per metric: mean difference, paired (by fold and seed) and Welch p (every run of
    both at the folds both have) of runs against ref;
    with ``gap``, also the paper's number for the model and the share of ref's gap to it the
    difference closes (over the shared runs)."""
    data, vectors, model, params = key
    shared = sorted(set(runs) & set(ref))
    # Welch over every run of both, but only at the folds both have: a 1-fold row against a
    # 5-fold reference would otherwise test fold 0 against the mean of five folds.
    folds = {f for f, _ in runs} & {f for f, _ in ref}
    runs_at, ref_at = ([m for (f, _), m in group.items() if f in folds] for group in (runs, ref))
    lines = []
    for metric in metrics:
        diff, paired, _ = _paired(runs, ref, metric)
        b = [ref[k][metric] for k in shared]
        welch = _welch([m[metric] for m in runs_at], [m[metric] for m in ref_at])
        line = (
            f"| {data} | {vectors} | {model} | {params} | {metric} | {diff:+.1f} | "
            f"{_p(paired)} ({len(shared)}) | {_p(welch)} |"
        )
        if gap:
            paper = _paper_value(model, data.split("+")[0], metric)
            if paper is None or not shared:
                line += " – | – |"
            else:
                to_close = paper - 100 * statistics.mean(b)
                line += (
                    f" {paper:.1f} | {100 * diff / to_close:+.0f}% |"
                    if to_close > 0
                    else f" {paper:.1f} | – |"
                )
        lines.append(line)
    return lines


def _paper_value(model: str, data: str, metric: str) -> float | None:
    """The paper's number for a t-test row, where its table has one in the same form as ours (Table
    1's Mac.F1 is DAMI's F1 of macro P and R, not the mean of the classes' F1 that rows test)."""
    for table in (TABLE3, TABLE1):
        value = table.value(model, data, metric)
        if value is not None:
            return None if metric == "macro_f1" and table.macro_f1_key != "macro_f1" else value
    return None


def _test_header(against: str, gap: bool = False) -> list[str]:
    extra = " paper | gap to paper closed |" if gap else ""
    return [
        f"| data | vectors | model | params | metric | mean diff vs {against} | paired p (pairs) | Welch p |"
        + extra,
        "|---|---|---|---|---|---|---|---|" + ("---|---|" if gap else ""),
    ]


def reference_for(
    key: Key,
    reference: str,
    groups: dict[Key, dict[tuple[int, int], dict]],
    fields: dict[Key, dict] | None = None,
    configs: dict[Key, dict] | None = None,
) -> tuple[Key | None, str | None]:
    """The setting of the reference model that ``key`` is tested against, on its data and vectors:
    the only one there, or, where it has several (a batch-5 control beside the batch-32 grid), the
    one whose config agrees with ``key``'s in every field those settings differ in (model
    parameters apart, which belong to each model). Where none or several agree (or ``fields`` and
    ``configs`` from :func:`load` are not given), no setting is picked: (None, a note saying why).
    The only one is picked even where its training fields differ, with a note that says how."""
    data, vectors, model, params = key
    candidates = sorted(k for k in groups if k[:3] == (data, vectors, reference))
    if not candidates and configs is not None:
        # a reference without an embedding table (logreg) starts from no vectors, whatever its
        # vectors label says, so it stands beside a row of any vectors label on the same data
        candidates = sorted(
            k
            for k in groups
            if k[0] == data and k[2] == reference and k in configs and _tableless(configs[k])
        )
    if not candidates:
        return None, None
    if len(candidates) == 1:
        note = _unlike_note(key, candidates[0], fields, configs)
        if note is None and candidates[0][1] != vectors:
            note = (
                f"note: {model} ({params}) on {data} / {vectors} is tested against {reference} on "
                f"{data} / {candidates[0][1]}, which has no embedding table to start from vectors"
            )
        return candidates[0], note
    listed = "; ".join(c[3] for c in candidates)
    if fields is None or configs is None:
        return None, (
            f"note: nothing on {data} / {vectors} was tested: {reference} has {len(candidates)} settings "
            f"there ({listed}); summarise their folders apart"
        )
    names = sorted({f for c in candidates for f in fields.get(c, {})} - {"model_params"})

    def value(k: Key, name: str) -> str:
        return json.dumps(configs.get(k, {}).get(name), sort_keys=True, default=str)

    differing = [n for n in names if len({value(c, n) for c in candidates}) > 1]
    agree = [c for c in candidates if differing and all(value(c, n) == value(key, n) for n in differing)]
    if len(agree) == 1:
        return agree[0], None
    if not differing:
        return None, (
            f"note: {model} ({params}) on {data} / {vectors} was not tested: {reference} has "
            f"{len(candidates)} settings there ({listed}) that differ only in model parameters, which no "
            "other model shares; summarise their folders apart"
        )
    return None, (
        f"note: {model} ({params}) on {data} / {vectors} was not tested: {reference} has {len(candidates)} "
        f"settings there ({listed}) and {'several' if agree else 'none'} of them agree with it in "
        f"{', '.join(differing)}; summarise their folders apart"
    )


def _tableless(config: dict) -> bool:
    """Whether the run of ``config`` has no word-embedding table (so no word vectors to differ in).
    Unknown (False) for a model this version no longer registers or whose params no longer
    validate, which model_embedding_dim would also answer with None."""
    try:
        spec = get_spec(config["model"])
        spec.config_cls.model_validate(config.get("model_params") or {})
    except (KeyError, ValueError):
        return False
    return model_embedding_dim(config["model"], config.get("model_params") or {}) is None


# Training fields that a row and its reference should share to be like for like (data and vectors
# are in the key; model parameters belong to each model).
_LIKE_FOR_LIKE_FIELDS = ("epochs", "batch_size", "lr", "weight_decay", "max_steps_per_epoch", "threshold")


def _unlike_note(
    key: Key, ref_key: Key, fields: dict[Key, dict] | None, configs: dict[Key, dict] | None
) -> str | None:
    """A note where ``key`` is tested against the only reference setting there although one of the
    two settings sets a training field to a value the other does not share (a batch-5 row whose
    batch-5 reference has not run yet). Each model's own documented values are no such field."""
    if fields is None or configs is None or key not in configs or ref_key not in configs:
        return None
    a, b = configs[key], configs[ref_key]
    explicit = {*fields.get(key, {}), *fields.get(ref_key, {})}  # set by either side's setting
    differ = [
        f"{f} {a.get(f)} vs {b.get(f)}"
        for f in _LIKE_FOR_LIKE_FIELDS
        if f in explicit and a.get(f) != b.get(f)
    ]
    if not differ:
        return None
    data, vectors, model, params = key
    return (
        f"note: {model} ({params}) on {data} / {vectors} is tested against the only {ref_key[2]} setting "
        f"there, which differs in {', '.join(differ)}"
    )


def tests(
    groups: dict[Key, dict[tuple[int, int], dict]],
    reference: str,
    fields: dict[Key, dict] | None = None,
    configs: dict[Key, dict] | None = None,
    metrics: tuple[str, ...] = TESTED,
) -> list[str]:
    """Every setting against the reference model on the same data and vectors (its setting there
    by :func:`reference_for`), one row per metric of ``metrics``. A row that has no such setting
    gets a note line after the table."""
    lines = _test_header(reference)
    notes: dict[str, None] = {}
    for key, runs in sorted(groups.items()):
        if key[2] == reference:
            continue
        ref_key, note = reference_for(key, reference, groups, fields, configs)
        if note:
            notes[note] = None
        if ref_key is not None:
            ref = groups[ref_key]
            if len(runs) >= 2 and len(ref) >= 2:
                lines += _test_rows(key, runs, ref, metrics=metrics)
            else:
                notes[_too_few(key, runs, ref, reference)] = None
    return lines + (["", *notes] if notes else [])


def _too_few(key: Key, runs: dict, ref: dict, against: str) -> str:
    data, vectors, model, params = key
    return (
        f"note: {model} ({params}) on {data} / {vectors} was not tested against {against}: "
        f"{len(runs)} run(s) against {len(ref)}, and a t-test needs 2 a side"
    )


CLAIMS_ALPHA = 0.05
GT_T = ("gt_1", "gt_2", "gt_3")


def claims(
    groups: dict[Key, dict[tuple[int, int], dict]],
    reference: str,
    fields: dict[Key, dict] | None = None,
    configs: dict[Key, dict] | None = None,
) -> list[str]:
    """The CEM paper's three claims for every CEM setting against the reference model on the same
    data and vectors (its setting there by :func:`reference_for`; a note line for a row without
    one), by paired t-tests (fold, seed; two-sided, :data:`CLAIMS_ALPHA`): GT-T rises
    (GT-I, GT-II and GT-III each higher at p < alpha), IC falls (lower at p < alpha), F1 is kept
    (not lower at p < alpha: a test of difference, so "kept" means only that no loss was shown)."""
    lines = [
        f"The paper's three claims, each CEM setting against {reference} (paired t-tests by fold and seed, "
        f"two-sided, alpha = {CLAIMS_ALPHA}; differences in points):",
        "",
        "| data | vectors | model | params | pairs | GT-T rises (GT-I / II / III) | IC falls | F1 kept "
        "| all three |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    notes: dict[str, None] = {}
    for key, runs in sorted(groups.items()):
        data, vectors, model, params = key
        if not is_cem(model):
            continue
        ref_key, note = reference_for(key, reference, groups, fields, configs)
        if note:
            notes[note] = None
        if ref_key is None:
            continue
        ref = groups[ref_key]
        gt = [_paired(runs, ref, m) for m in GT_T]
        ic_diff, ic_p, pairs = _paired(runs, ref, "ic")
        f1_diff, f1_p, _ = _paired(runs, ref, "f1")
        if pairs < 2:
            continue
        rises = all(d > 0 and p < CLAIMS_ALPHA for d, p, _ in gt)
        falls = ic_diff < 0 and ic_p < CLAIMS_ALPHA
        kept = not (f1_diff < 0 and f1_p < CLAIMS_ALPHA)
        gt_cell = (
            " / ".join(f"{d:+.1f}" for d, _, _ in gt) + " (p " + " / ".join(_p(p) for _, p, _ in gt) + ")"
        )
        lines.append(
            f"| {data} | {vectors} | {model} | {params} | {pairs} | {'yes' if rises else 'no'}: {gt_cell} | "
            f"{'yes' if falls else 'no'}: {ic_diff:+.1f} (p {_p(ic_p)}) | "
            f"{'yes' if kept else 'no'}: {f1_diff:+.1f} (p {_p(f1_p)}) | "
            f"{'yes' if rises and falls and kept else 'no'} |"
        )
    if len(lines) == 4:
        return [f"note: no CEM setting here has a {reference} setting to be tested against", *notes]
    return lines + (["", *notes] if notes else [])


# The fields behind the data and vectors labels: what a --reference-setting row may differ in.
_DATA_AND_VECTOR_FIELDS = frozenset(
    {"data", "extra_train", "extra_train_labels", "word_vectors", "word2vec_epochs", "word2vec_extra_text"}
)


def _reference_of(
    key: Key, candidates: list[Key], fields: dict[Key, dict] | None, free: frozenset[str] = frozenset()
) -> Key | None:
    """The candidate (same model, at the reference data and vectors) of ``key``'s setting: the
    one whose fields equal its own but for data, vectors and ``free``, else the one with its params
    label."""
    if fields is not None and key in fields:
        ignored = _DATA_AND_VECTOR_FIELDS | free

        def rest(k: Key) -> dict:
            return {f: v for f, v in fields.get(k, {}).items() if f not in ignored}

        same = [c for c in candidates if c in fields and rest(c) == rest(key)]
        if len(same) == 1:
            return same[0]
    by_label = [c for c in candidates if c[3] == key[3]]
    return by_label[0] if len(by_label) == 1 else None


def setting_tests(
    groups: dict[Key, dict[tuple[int, int], dict]],
    data: str,
    vectors: str,
    fields: dict[Key, dict] | None = None,
    metrics: tuple[str, ...] = TESTED,
    reference_with: tuple[str, Any] | None = None,
    configs: dict[Key, dict] | None = None,
) -> list[str]:
    """Every setting against the same model and parameters on the reference data and vectors
    (issue 15's steps: extra text, extra dialogues, silver labels, each against no extra data), with
    the share of the gap to the paper's number each step closes, where the paper has one. With
    ``fields`` (from :func:`load`) the reference is the setting that differs only in data and
    vectors, even where a sibling setting (another batch size) lengthened a row's params label.

    ``reference_with`` (a config field and its value, with ``configs``) takes as the reference the
    setting that also has that value, whatever the row's own: a control that differs in one more
    field (the batch-5 control of the SSA-dialogue step, ``("batch_size", 5)``)."""
    free: frozenset[str] = frozenset()
    against = f"the same model on {data} / {vectors}"
    if reference_with is not None:
        field, value = reference_with
        free = frozenset({field})
        against += f" with {field}={json.dumps(value)}"
    lines = _test_header(against, gap=True)
    notes: dict[str, None] = {}
    untested: list[str] = []  # rows without a reference: named, so none drops out unseen
    for key, runs in sorted(groups.items()):
        d, v, model, params = key
        if (d, v) == (data, vectors) and reference_with is None:
            continue
        candidates = [k for k in groups if k[:3] == (data, vectors, model)]
        if reference_with is not None:
            candidates = [k for k in candidates if (configs or {}).get(k, {}).get(field) == value]
        ref_key = _reference_of(key, candidates, fields, free)
        if ref_key is None:
            untested.append(f"{model} ({params}) on {d} / {v}")
            continue
        if ref_key == key:  # the reference row itself
            continue
        ref = groups[ref_key]
        if len(runs) >= 2 and len(ref) >= 2:
            lines += _test_rows(key, runs, ref, gap=True, metrics=metrics)
        else:
            notes[_too_few(key, runs, ref, against)] = None
    if len(lines) == 2 and not notes:
        note = f"note: no setting here has a reference on {against} (every other field equal)"
        return [note + " to be tested against"]
    if untested:
        notes[
            f"note: not tested, no setting on {against} (every other field equal): " + "; ".join(untested)
        ] = None
    return lines + (["", *notes] if notes else [])


def parse_against(spec: str, option: str = "--against") -> tuple[str, Any]:
    """ "batch_size=32" -> ("batch_size", 32): a config field and the value (JSON, else a string)
    whose setting every other one is tested against."""
    name, sep, raw = spec.partition("=")
    name = name.strip()
    if not sep or not name:
        raise SummaryError(f"{option} {spec!r}: give FIELD=VALUE, e.g. batch_size=32")
    try:
        return name, json.loads(raw)
    except ValueError:
        return name, raw.strip()


_ABSENT = object()  # a field a run has neither in its config nor among its model's parameters


def _field_value(config: dict, field: str, in_config: bool) -> Any:
    """``field`` of a run: a config field where any run has one of that name, else a model
    parameter at its resolved value (a run at the default, ``mode`` unset, has "faithful")."""
    if in_config:
        return config.get(field, _ABSENT)
    params = dict(config.get("model_params") or {})
    if field in params:
        return params[field]
    try:
        defaults = get_spec(config["model"]).config_cls.model_validate(params).model_dump(mode="json")
    except (KeyError, ValueError):  # a model this version no longer registers, or params it refuses
        return _ABSENT
    return defaults.get(field, _ABSENT)


def field_tests(
    groups: dict[Key, dict[tuple[int, int], dict]],
    field: str,
    value: Any,
    fields: dict[Key, dict],
    configs: dict[Key, dict],
    metrics: tuple[str, ...] = TESTED,
) -> list[str]:
    """Every setting whose ``field`` is not ``value`` against its twin that has it: the same
    model, data and vectors, and every other setting field equal (a batch-5 control against its
    batch-32 grid; with a model parameter, ``mode=faithful``, each causal run against the same
    model at its faithful default). A setting without a twin is left out; one whose twin or
    itself has too few runs gets a note."""
    in_config = any(field in config for config in configs.values())
    values = {k: _field_value(config, field, in_config) for k, config in configs.items()}
    if all(v is _ABSENT for v in values.values()):
        raise SummaryError(
            f"--against: no run here has a config field or model parameter {field!r} (config fields: "
            "batch_size, lr, epochs, word_vectors, ...; model parameters: mode, ...)"
        )
    against = f"the same setting with {field}={json.dumps(value)}"
    lines = _test_header(against)
    notes: dict[str, None] = {}

    def rest(k: Key) -> dict:
        setting = {f: v for f, v in fields.get(k, {}).items() if f != field}
        if not in_config and "model_params" in setting:
            params = {f: v for f, v in setting.pop("model_params").items() if f != field}
            if params:  # a setting at every default names no model_params at all
                setting["model_params"] = params
        return setting

    for key, runs in sorted(groups.items()):
        if values.get(key, _ABSENT) == value:
            continue
        twins = [
            k for k in groups if k[:3] == key[:3] and values.get(k, _ABSENT) == value and rest(k) == rest(key)
        ]
        if len(twins) != 1:
            continue
        ref = groups[twins[0]]
        if len(runs) >= 2 and len(ref) >= 2:
            lines += _test_rows(key, runs, ref, metrics=metrics)
        else:
            notes[_too_few(key, runs, ref, against)] = None
    if len(lines) == 2 and not notes:
        return [f"note: no setting here has a twin with {field}={json.dumps(value)} to be tested against"]
    return lines + (["", *notes] if notes else [])


def paper_datasets(number: int) -> tuple[str, ...]:
    """The datasets of the paper's Table 1 or 3, as mhch names them."""
    return {1: TABLE1, 3: TABLE3}[number].datasets


def _field_count(params: str) -> int:
    """How many non-default fields a :func:`setting_label` names (JSON values hold no ``, name=``)."""
    return 0 if params == "-" else len(re.findall(r"(?:^|, )\w+=", params))


def paper_table(groups: dict[Key, dict[tuple[int, int], dict]], number: int, data: str) -> list[str]:
    """Our rows beside the paper's for one dataset of Table 1 or 3, with the F1 ranks on both sides."""
    table = {1: TABLE1, 3: TABLE3}[number]
    if data not in table.datasets:  # another corpus's numbers must never stand beside ours
        raise SummaryError(f"Table {number} has {' and '.join(table.datasets)}, not {data}")
    macro = table.macro_f1_key  # the Mac.F1 form behind the table's numbers
    paper_data = data
    metrics = ("f1", macro, "gt_1", "gt_2", "gt_3")
    paper_keys = ("f1", "macro_f1", "gt_1", "gt_2", "gt_3")
    rows = []
    for (d, vectors, model, params), runs in groups.items():
        if d.split("+", 1)[0] != data:  # with any extra training dialogues (Table 3's bert-lstm)
            continue
        values = list(runs.values())
        ours = [statistics.mean(m[k] for m in values) * 100 for k in metrics]
        paper = [table.value(model, paper_data, k) for k in paper_keys]
        causality = ", ".join(sorted({m["_causality"] for m in values}))
        degenerate = sum(1 for m in values if m.get("degenerate"))
        cells = [_cell([m[k] for m in values]) for k in metrics]
        rows.append((model, params, causality, len(values), degenerate, ours, paper, cells, d, vectors))
    # ranks by F1 (1 = best), ours over every row, the paper's over the rows it has
    ours_order = sorted(rows, key=lambda r: -r[5][0])
    # F1 tied as printed (one decimal) shares the better rank (1, 1, 3), on both sides
    our_rank = {id(r): 1 + sum(round(o[5][0], 1) > round(r[5][0], 1) for o in rows) for r in rows}
    with_paper = [r for r in rows if r[6][0] is not None]
    # the paper ranks models, not our settings of them: a model run in two modes shares its rank
    paper_by_model: dict[str, float] = {r[0]: f for r in with_paper if (f := r[6][0]) is not None}
    paper_rank = {m: 1 + sum(f > paper_by_model[m] for f in paper_by_model.values()) for m in paper_by_model}
    header = ["model", "params", "data", "vectors", "mode", "n", "degenerate", "rank (ours / paper)"]
    for label in ("F1", "Mac.F1", "GT-I", "GT-II", "GT-III"):
        header += [label, f"paper {label}"]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for r in ours_order:
        model, params, causality, n, degenerate, _ours, paper, cells, d, vectors = r
        rank = f"{our_rank[id(r)]} / {paper_rank.get(model, '–')}"
        row = [model_label(model), params, d, vectors, causality, str(n), f"{degenerate}/{n}", rank]
        for cell, value in zip(cells, paper, strict=True):
            row += [cell, "–" if value is None else f"{value:.1f}"]
        lines.append("| " + " | ".join(row) + " |")
    # one row per model for the correlation (a model run in two settings would count twice)
    # The documented setting stands for its model: fewest non-default fields first (a baseline's
    # default mode before mode="causal", the documented lr before a rerun's), then the plain data (a
    # model run with extra data keeps its plain row), then the default vectors option, then the
    # labels, so neither a hash nor the order of the folders decides.
    per_model: dict[str, tuple] = {}
    for r in sorted(
        with_paper, key=lambda r: (_field_count(r[1]), r[8] != data, r[9] != "dataset", r[1], r[9])
    ):
        per_model.setdefault(r[0], r)
    if len(per_model) >= 3:
        ours_f1 = [r[5][0] for r in per_model.values()]
        paper_f1 = [r[6][0] for r in per_model.values()]
        rho = stats.spearmanr(ours_f1, paper_f1)
        tau = stats.kendalltau(ours_f1, paper_f1)
        lines += [
            "",
            f"F1 ranks over the {len(per_model)} models with a paper number (one setting each): "
            f"Spearman rho = {rho.statistic:.2f} (p = {format_p(rho.pvalue)}), "
            f"Kendall tau = {tau.statistic:.2f} (p = {format_p(tau.pvalue)}).",
        ]
    return lines


def summary_lines(
    outs: list[str],
    *,
    folds: set[int] | None = None,
    reference: str | None = None,
    reference_setting: tuple[str, str] | None = None,
    paper: int | None = None,
    data: str | None = None,
    incomplete: list[Path] | None = None,
    with_claims: bool = False,
    metrics: list[str] | None = None,
    against: str | None = None,
    reference_with: str | None = None,
) -> list[str]:
    """What `mhch summarise` prints: the setting table and the tests asked for (of ``metrics``, by
    default :data:`TESTED`), or (``paper``) the paper's Table 1 or 3 layout for ``data`` (by default
    the one of its datasets the runs are on). A reference, a reference setting, a metric or a
    dataset the runs do not have is refused by name."""
    tested = tested_metrics(metrics)
    table_of = {1: TABLE1, 3: TABLE3}
    needs = () if paper is None else (table_of[paper].macro_f1_key,)
    fields: dict[Key, dict] = {}
    configs: dict[Key, dict] = {}
    present_folds: set[int] = set()
    groups = load(
        outs, folds, metrics_needed=needs, incomplete=incomplete, fields=fields, configs=configs,
        folds_present=present_folds,
    )  # fmt: skip
    if not groups:
        where = ", ".join(outs)
        if folds is not None and present_folds:
            raise SummaryError(
                f"{where}: no complete run at fold {', '.join(map(str, sorted(folds)))}; the complete runs "
                f"here are at fold {', '.join(map(str, sorted(present_folds)))}"
            )
        raise SummaryError(f"{where}: no complete run (a run directory with metrics.json)")
    present = sorted({d.split("+", 1)[0] for d, _v, _m, _p in groups})
    if paper is not None:
        if data is None:  # the one dataset of the table that these runs have
            candidates = [d for d in present if d in paper_datasets(paper)]
            if len(candidates) != 1:
                raise SummaryError(
                    f"--paper {paper}: choose --data among {', '.join(paper_datasets(paper))} (runs here "
                    f"are on {', '.join(present)})"
                )
            data = candidates[0]
        elif data not in present:
            raise SummaryError(f"--data {data}: no run here is on it (runs here are on {', '.join(present)})")
        return paper_table(groups, paper, data)
    lines = table(groups)
    if reference:
        models = sorted({m for _d, _v, m, _p in groups})
        if reference not in models:
            raise SummaryError(f"--reference {reference}: no run of it here (models: {', '.join(models)})")
        lines += ["", *tests(groups, reference, fields, configs, metrics=tested)]
        if with_claims:
            lines += ["", *claims(groups, reference, fields, configs)]
    if reference_setting:
        labels = sorted({(d, v) for d, v, _m, _p in groups})
        if tuple(reference_setting) not in labels:
            listed = "; ".join(f"{d} {v!r}" for d, v in labels)
            raise SummaryError(
                f"--reference-setting: no run at {reference_setting[0]} / {reference_setting[1]!r} (data and "
                f"vectors here: {listed})"
            )
        with_value = None if reference_with is None else parse_against(reference_with, "--reference-with")
        if with_value is not None:
            field, value = with_value
            at = [k for k in groups if k[:2] == tuple(reference_setting)]
            if not any(configs.get(k, {}).get(field) == value for k in at):
                seen = sorted({json.dumps(configs.get(k, {}).get(field)) for k in at})
                raise SummaryError(
                    f"--reference-with {reference_with}: no run at {reference_setting[0]} / "
                    f"{reference_setting[1]!r} has {field}={json.dumps(value)} (its {field} here: "
                    f"{', '.join(seen)})"
                )
        lines += [
            "",
            *setting_tests(
                groups,
                *reference_setting,
                fields=fields,
                metrics=tested,
                reference_with=with_value,
                configs=configs,
            ),
        ]
    if against:
        field, value = parse_against(against)
        lines += ["", *field_tests(groups, field, value, fields, configs, metrics=tested)]
    return lines
