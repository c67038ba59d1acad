"""Simulated participants: the person at the joystick, modelled for dry-runs and CI.

- `traits`: `ParticipantTraits` and `PopulationSpec`, the population they come from;
- `view`: `ParticipantView` (what it sees) and `SimulatedInput` (what it does);
- `behaviour`: `SimulatedParticipant`, the model itself, and why it is so;
- `script`: `ParticipantScript`, the participant as a scripted input device.

May import: `ngsc.geometry` and `ngsc.types` (a participant knows nothing
of the robot's side), `study.devices`, `study.errors`, and of `study.sim`
only `study.sim.camera` and `study.sim.ik` (the participant's camera and
where it puts the table: how close the pole looks on the screen). Nothing
else.
"""
