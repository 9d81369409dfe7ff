"""Experiments: grids of runs (TOML), executors (local processes, Ray), and the report
(the paper's tables and figures, with t-tests) rebuilt from run directories.

Modules: :mod:`~mhch.experiments.grid` (what to run), :mod:`~mhch.experiments.executors`
(how to run it), :mod:`~mhch.experiments.runner` (skip, run, report),
:mod:`~mhch.experiments.estimate` (dry-run cost), :mod:`~mhch.experiments.report`,
:mod:`~mhch.experiments.stats`, :mod:`~mhch.experiments.figures` and
:mod:`~mhch.experiments.paper_numbers` (the published numbers, as data).
"""
