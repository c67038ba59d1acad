"""Analysis of a study database: Section VIII of the paper (Table I, Fig. 7, Fig. 8).

Reads the database only (any SQLAlchemy URL), never the simulator.

- `analysis.load`: the schema, read into long DataFrames.
- `analysis.metrics`: per-trial duration, travel distance, proximity, cosine distance,
  and safety (whether, how deep and how long the gripper entered the obstacle).
- `analysis.steps`: the per-step measures behind them, numpy only (no pandas).
- `analysis.stats`: repeated-measures ANOVA, Mauchly, Greenhouse-Geisser, effect
  sizes, Holm pairwise tests, Friedman, MixedLM for missing cells.
- `analysis.tables`, `analysis.figures`: Table I, the Safety table, boxplots, trajectories.
- `analysis.report`: `analyze(db_url, out_dir, ...)`, which writes everything.
- `analysis.cli`: `analyze_command`, the ``study analyze`` command.
- `analysis.sweep`: `sweep_report(sweep_dir)`, the report of a ``study sweep`` folder (Table I
  per cell, effect sizes and p across the grid, the paper's orderings).
- `analysis.power`: power curves against the number of participants (``study power``), from a
  sweep's replicate cohorts or from a model fitted to a database.
- `analysis.synthetic`: made-up databases with the schema, for tests and benchmarks.

May import: `study.record.schema` (the database's tables, which imports only
SQLAlchemy), nothing else of `study`, and nothing of `ngsc`.
"""
