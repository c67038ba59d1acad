"""Input devices: one interface (`base`), three kinds (joystick, keyboard, scripted).

- `base`: `InputDevice`, the `Observation` a device gets each step and the
  `DeviceAction` it gives back;
- `mapping`: the joystick's mapping (the protocol's ``[joystick]`` table)
  and `map_axes`, which every kind of input goes through;
- `joystick`: `PygameJoystick` and the listing of connected joysticks;
- `keyboard`: `KeyboardDevice`, the PyBullet window's keys;
- `scripted`: `ScriptedDevice` and `GoalSeeker`, for tests.

May import: `ngsc`, `study.errors`, `study.strict`. Nothing else of `study`.
"""
