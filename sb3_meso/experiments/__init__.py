"""
Experiment tooling: grids of algorithms x environments x seeds with the paper's measures, and their reports.

Planning a grid:

- :mod:`sb3_meso.experiments.spec`: what one run is (``RunSpec``), and how the zoo reads it;
- :mod:`sb3_meso.experiments.arguments`: the command line's items parsed and checked;
- :mod:`sb3_meso.experiments.grid`: a grid's runs, checked against the zoo, and their cost;
- :mod:`sb3_meso.experiments.training_checks`: whether each run can train within its budget;
- :mod:`sb3_meso.experiments.evaluation`: each env's evaluation schedule.

Running it:

- :mod:`sb3_meso.experiments.store`: the results folder (layout, staging, atomic commit, integrity, lock);
- :mod:`sb3_meso.experiments.runner`: one run of a grid (the zoo's ``ExperimentManager`` plus the paper's metrics);
- :mod:`sb3_meso.experiments.backends`: running a grid, on local processes or a dask cluster, with its progress;
- :mod:`sb3_meso.experiments.compare`: ``sb3-meso compare``, the command line that trains a grid.

Reporting it:

- :mod:`sb3_meso.experiments.report`: ``sb3-meso report``, a package of one job a module (the runs a report reads,
  per-task statistics, the aggregates across tasks, the claims, the tables, the figures, the Markdown, the report's
  data, the command line);
- :mod:`sb3_meso.experiments.reference_scores`: each task's published reference score and random policy's return.
"""
