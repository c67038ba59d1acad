"""A simulated participant as a scripted input device: the same mapping a person goes through."""

from __future__ import annotations

from study.devices.base import DeviceAction, Observation
from study.devices.mapping import JoystickMapping, map_axes
from study.participants.behaviour import SimulatedParticipant
from study.participants.view import ObservationViews, SimulatedInput


class ParticipantScript:
    """One trial of a simulated participant as a `study.devices.scripted.ScriptedDevice` script.

    Each call turns the trial loop's `Observation` into a
    `study.participants.view.ParticipantView` (through one
    `study.participants.view.ObservationViews` for the trial, which checks
    the pole, the place and the joystick's limits once), lets the
    participant act, and maps its raw axes through the joystick's own
    `study.devices.mapping.map_axes`; the trigger becomes the grasp edge. The
    first call of a script resets the participant, so make one script per
    trial (``PyBulletRunner.script_factory``), each with a `SimulatedParticipant`
    seeded by the trial (its noise then depends on the trial alone, not on the
    trials or attempts before it; `study.runtime.dryrun.trial_noise_seed`)::

        rng = np.random.default_rng([seed, participant_number, spec.schedule_index, 1])
        person = SimulatedParticipant(traits, rng, spec.control_rate_hz)
        device = ScriptedDevice(ParticipantScript(person, spec.joystick))
    """

    def __init__(self, participant: SimulatedParticipant, joystick: JoystickMapping) -> None:
        self.participant = participant
        self.joystick = joystick
        self._views = ObservationViews(joystick)
        self._started = False
        #: the participant's last input, for logging its traits' effect
        self.last_input: SimulatedInput | None = None

    def __call__(self, observation: Observation) -> DeviceAction:
        """The device reading for this step: the mapped command and the trigger edge."""
        view = self._views(observation)
        if not self._started:
            self.participant.reset(view)
            self._started = True
        step = self.participant.act(view)
        self.last_input = step
        command = map_axes(step.raw_axes(self.joystick), self.joystick)
        return DeviceAction(command, grasp=step.trigger)
