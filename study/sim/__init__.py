"""The simulator: the PyBullet scene, the Panda's IK, the camera, the task as a Gymnasium env.

- `ik`: the table frame in PyBullet's world and the Panda's analytic IK;
- `camera`: `Camera`, the participant's view (the protocol's ``[display]``), and
  the window's view and projection matrices;
- `scene`: `Scene`, one PyBullet client with the robot and the cylinders, and
  the on-screen text's layout;
- `console`: PyBullet's console output to a log file, the window's title (X11);
- `visibility`: how much of the task the camera shows as the arm moves over it;
- `display`: is there a display for the window, and the station's screen size;
- `env`: `PickPlaceEnv`, the task behind `gymnasium.make("ngsc-study/PickPlace-v0")`.

The task's rules themselves are `ngsc.task` (the rollouts of `ngsc` use
them too, and `ngsc` imports nothing of `study`).

May import: `ngsc`, `study.errors`, `study.strict`.
"""
