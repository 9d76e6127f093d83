"""Experiment sweeps: a base config x a matrix of datasets, estimators, parameters and seeds.

:mod:`.spec` (sweep YAML, expansion into runs with stable ids), :mod:`.executor` (local slots or
Dask; a killable process per run), :mod:`.runner` (run folders, index, resume).
"""
