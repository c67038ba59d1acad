"""Running trials: the runner interface, the trial loop, the PyBullet runner, sessions, dry-runs.

- `runner`: `TrialSpec`, `Station` and the `TrialRunner` interface;
- `registry`: the runners by name (imported when asked for);
- `trial_loop`: the 30 Hz loop of one trial;
- `teleop`: the PyBullet runner behind ``study run``;
- `scripted`: a synthetic runner for tests and benchmarks;
- `session`: create a study, run a participant, report progress;
- `dryrun`: the whole study with simulated participants.

May import: `ngsc`, every package of `study` but `study.cli`, and
`analysis` (the dry-run's report).
"""
