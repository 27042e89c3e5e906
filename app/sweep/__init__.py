"""``flockmap sweep``: datasets x systems x configs (x seeds) as independent tasks on an engine.

- :mod:`~flockmap.sweep.spec`: the sweep file, validated whole before any work;
- :mod:`~flockmap.sweep.tasks`: the tasks, their content keys, and the function a worker runs;
- :mod:`~flockmap.sweep.runner`: submit what is not finished yet, collect, store, report;
- :mod:`~flockmap.sweep.report`: results.csv/json, summary.md, sweep.png.

The engines themselves (a local process pool, Dask distributed) are in
:mod:`flockmap.experiments.executors`, shared with ``flockmap tune``.
"""
