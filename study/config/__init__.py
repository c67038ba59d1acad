"""The protocol: its schema, and the one place a protocol file is read and validated.

`study.config.protocol.load_protocol` turns a TOML file into a
`ProtocolFile`, which every layer below the CLI receives.

May import: `ngsc`, `study.errors`, `study.strict`, `study.devices.mapping`
(the joystick's table), `study.sim.camera` (the ``[display]`` table),
`study.participants.traits` (the simulated population).
"""
