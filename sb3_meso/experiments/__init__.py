"""
Experiment tooling: grids of algorithms x environments x seeds with the paper's measures, and their reports.

- :mod:`sb3_meso.experiments.store`: the results folder (layout, staging, atomic commit, integrity, lock);
- :mod:`sb3_meso.experiments.runner`: one run of a grid (the zoo's ``ExperimentManager`` plus the paper's metrics);
- :mod:`sb3_meso.experiments.grid`: a grid's arguments parsed and checked, its runs and their cost;
- :mod:`sb3_meso.experiments.backends`: running a grid, on local processes or a dask cluster, with its progress;
- :mod:`sb3_meso.experiments.compare`: ``sb3-meso compare``, the command line that trains a grid;
- :mod:`sb3_meso.experiments.report`: ``sb3-meso report``, tables and figures from a results folder;
- :mod:`sb3_meso.experiments.aggregate`: the report's statistics across tasks (rliable's aggregates, Holm).
"""
