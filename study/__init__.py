"""Studies: one experiment as one file, run as many in-process runs (``wolfpack study``).

A study file (TOML, :mod:`study.design`) names run specs, the overrides to sweep (any spec
key, dotted), seeds, a budget and the checks; every cell (a spec with one choice of the
overrides) is trained once per seed in this process or a worker (:mod:`study.run`, the
trainer of ``wolfpack train --local``), its checks measured (the greedy first phase on the
training start, the second phase from held-out starts per approximator method and
evaluation policy), and each run's result kept as a file (:mod:`study.engine`: worker
processes or Dask, resumable).  :mod:`study.stats` aggregates the seeds (IQM, median, mean
with stratified bootstrap intervals, probability of improvement; Agarwal et al. 2021) and
:mod:`study.report` writes the tidy table and ``study.md`` with its plots.

Nothing here imports Zenoh: a study is the pure core driven in-process; the command line
(``deploy.commands.study``) is its only shell.
"""
