"""Experiments: grids of runs (TOML), executors (local processes, Ray), and the report
(the paper's tables and figures, with t-tests) rebuilt from run directories.

Modules: :mod:`~mhch.experiments.grid` (what to run; run names come from
:mod:`mhch.training.identity`), :mod:`~mhch.experiments.executors` (how to run it),
:mod:`~mhch.experiments.runner` (skip, run, report), :mod:`~mhch.experiments.estimate` and
:mod:`~mhch.experiments.dryrun` (what a grid will cost), :mod:`~mhch.experiments.records`
(reading and grouping run directories), :mod:`~mhch.experiments.tables` (markdown tables),
:mod:`~mhch.experiments.report` (the report's sections), :mod:`~mhch.experiments.stats`,
:mod:`~mhch.experiments.figures` and :mod:`~mhch.experiments.paper_numbers` (the published
numbers, as data).
"""
