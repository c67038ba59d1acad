"""The participant's camera: one type for the protocol's ``[display]`` table and the scene.

What participants see is part of the study, so the camera is in the
protocol and its hash. The paper gave its participants "a perspective
view of the robot's workspace ... to simulate a teleoperation scenario
with limited camera view": by default a low oblique view over the robot,
so depth along the view direction is hard to judge, unlike a top-down map.

Angles in degrees as PyBullet takes them (``yaw_deg`` -90 looks along +x,
from behind the robot; ``pitch_deg`` below 0 looks down);
``target_world_m`` in the world frame (the robot's base at the origin, x
ahead, z up; `study.sim.ik.TableFrame`). In the protocol file the keys
carry a ``camera_`` prefix (``camera_distance_m`` ...), the names the
protocol's hash has always been computed over.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from study.strict import StrictModel

#: the vertical field of view of off-screen renders, PyBullet's window's own
CAMERA_FOV_DEG = 60.0


class Camera(StrictModel):
    """The participant's fixed perspective view (module docstring); a missing table takes these."""

    distance_m: Annotated[float, Field(gt=0, le=5, alias="camera_distance_m")] = 0.9
    yaw_deg: Annotated[float, Field(ge=-360, le=360, alias="camera_yaw_deg")] = -90.0
    pitch_deg: Annotated[float, Field(ge=-89.9, le=-1, alias="camera_pitch_deg")] = -68.0
    target_world_m: Annotated[
        list[float], Field(min_length=3, max_length=3, alias="camera_target_world_m")
    ] = Field(default_factory=lambda: [0.6, 0.0, 0.0])
