"""The paper's figures and tables (section 5), regenerated: ``lenscal experiment noise|points|table1``
(what is measured, how trials are seeded and run, the output files: ``docs/experiments.md``).

Modules: :mod:`.trials` (one trial: options, seeds, metrics), :mod:`.runner` (processes, Dask,
checkpoints), :mod:`.sweeps` (Figs. 5-8), :mod:`.table1` (Table 1 on real data).
"""
from .runner import SweepResult, default_workers
from .sweeps import load_sweep, noise_experiment, points_experiment, summarise, sweep_markdown, write_sweep
from .table1 import Table1Result, find_datasets, table1_experiment, table1_markdown, write_table1
from .trials import (DEFAULT_METHODS, FORMAT_META, GRID_STEPS, NCE_MODES, VIEW_COUNTS, parse_int_list, parse_sigmas,
                     resolve_methods, run_task, trial_seed)

__all__ = ["DEFAULT_METHODS", "NCE_MODES", "SweepResult", "Table1Result", "noise_experiment", "points_experiment",
           "table1_experiment", "load_sweep", "find_datasets", "run_task", "trial_seed", "summarise", "write_sweep",
           "write_table1", "table1_markdown", "sweep_markdown", "parse_sigmas", "parse_int_list", "resolve_methods",
           "GRID_STEPS", "VIEW_COUNTS", "FORMAT_META", "default_workers"]
