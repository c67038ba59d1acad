"""The study platform: the I/O shell around `ngsc` that runs, stores and simulates the study.

Subpackages, each importing only those above it in this list (and `ngsc`;
`tests/test_layout.py` checks it):

- `study.errors`, `study.strict`: the error classes, the validated-table base;
- `study.devices`: the input-device interface; joystick, keyboard, scripted input;
- `study.sim`: the PyBullet scene, the Panda's IK, the participant's camera,
  and the task as a Gymnasium environment (`ngsc-study/PickPlace-v0`);
- `study.participants`: the simulated person at the joystick;
- `study.record`: the database's schema (one declaration of the sample and
  event columns), the database, the recorder of an attempt, the export;
- `study.config`: the protocol file, read and validated once into a `ProtocolFile`;
- `study.design`: the counterbalanced schedule;
- `study.runtime`: the trial runner interface, the trial loop, the PyBullet
  runner, sessions and the dry-run;
- `study.calibration`: ``study calibrate``, the simulated participants'
  population fitted to a pilot or a published Table I;
- `study.web`: ``study serve``, the participants' questionnaire pages and the
  experimenter's live dashboard;
- `study.cli`: the ``study`` command, one Typer app per group.

The task's rules are `ngsc.task`, shared with the rollouts of `ngsc`.
"""

__version__ = "0.1.0"
