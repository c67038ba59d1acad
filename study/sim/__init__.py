"""The simulator: the PyBullet scene, the Panda's IK, the camera, the task as a Gymnasium env.

- `ik`: the table frame in PyBullet's world and the Panda's analytic IK;
- `camera`: `Camera`, the participant's view (the protocol's ``[display]``);
- `scene`: `Scene`, one PyBullet client with the robot and the cylinders;
- `env`: `PickPlaceEnv`, the task behind `gymnasium.make("ngsc-study/PickPlace-v0")`.

The task's rules themselves are `ngsc.task` (the rollouts of `ngsc` use
them too, and `ngsc` imports nothing of `study`).

May import: `ngsc`, `study.errors`, `study.strict`.
"""
