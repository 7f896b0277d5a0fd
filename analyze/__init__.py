"""Analysis of SCPS logs: metrics, the paper's statistics, tables and figures.

Small modules, each over plain arrays / DataFrames (see ``analyze/README.md``):

* :mod:`record.logs.logread` — find logs, read them fast and strictly (torn tails vs corruption);
* :mod:`analyze.load` — logs -> step / episode / run DataFrames, re-costing under other profiles;
* :mod:`analyze.dataset` — the compact Parquet results dataset that stands in for the logs
  (:mod:`analyze.dataset_layout`: its file names, no heavy imports);
* :mod:`analyze.metrics` — per-(configuration, experiment) metrics;
* :mod:`analyze.stats` — SEM, bootstrap and Poisson intervals, paired tests;
* :mod:`analyze.analysis` — configurations, stand-ins, summaries and comparisons;
* :mod:`analyze.tables`, :mod:`analyze.figures`, :mod:`analyze.report` — outputs;
* :mod:`analyze.paper` — the published values (``analyze/data/paper_results.csv``);
* :mod:`analyze.cli` — ``scps analyze``.

Importing the package imports nothing heavy; each module imports what it needs.
"""
