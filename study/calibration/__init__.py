"""``study calibrate``: simulated participants fitted to a lab's pilot or to a published Table I.

- `statistics`: the per-trial summary statistics, from a study database or a
  simulated trial, computed by one function;
- `simulate`: simulated trials without a database, in worker processes;
- `fit`: the design, the emulator, each participant's fit, the population,
  and the fit to a Table I row (the method is in its docstring);
- `calibrate`: the whole calibration, its check against the pilot, the report
  and the population file `study dry-run --population` reads.

May import: `ngsc`, every package of `study` but `study.cli` and `study.web`,
and `analysis`.
"""
