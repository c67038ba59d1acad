"""PF, potential-field assistance: the user's direction bent toward the goal and away from the pole.

At gripper position p with user command a = (a_xy, omega), beliefs b over the
phase's goals and the pole of radius r at c::

    d      = a_xy / |a_xy|                                 the user's direction
    attract = attraction * conf(b) * (g* - p) / |g* - p|   g*: the most likely goal
    repulse = repulsion * max(0, 1 - s / influence_m)^2 * n
    u_xy   = |a_xy| * (d + attract + repulse) / |d + attract + repulse|

with s the signed distance to the pole's surface, n its outward normal and
conf the prediction's confidence (`ngsc.beliefs.confidence`: 0 for uniform
beliefs, 1 for a certain one). The user keeps the speed (the executed planar
speed is the user's) and the yaw rate; with no planar command the robot does
not move. Attraction fades as the prediction grows uncertain, repulsion acts
only within ``influence_m`` of the pole.

u_xy is not a linear map of a_xy, so ``F_inv`` is reported as the identity
(as LB reports it); the weights of the two terms are logged as extras.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ngsc.beliefs import confidence
from ngsc.controllers import Controller, ControlOutput, StepContext
from ngsc.registry import ControllerPlugin
from ngsc.types import FloatArray

__all__ = ["PLUGIN", "PotentialField", "PotentialFieldParams"]


class PotentialFieldParams(BaseModel):
    """``[controllers.potential_field]``: the two terms' weights and the pole's reach."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    #: weight of the unit attraction toward the most likely goal, at full confidence
    attraction: float = Field(0.5, ge=0.0, le=5.0)
    #: weight of the unit repulsion from the pole, at its surface
    repulsion: float = Field(1.5, ge=0.0, le=10.0)
    #: distance (m) from the pole's surface beyond which there is no repulsion
    influence_m: float = Field(0.08, gt=0.0, le=0.3)


class PotentialField(Controller):
    """PF (module docstring)."""

    name = "PF"

    def _step(
        self, pose: FloatArray, a_h: FloatArray, context: StepContext, beliefs: FloatArray
    ) -> ControlOutput:
        p: PotentialFieldParams = self.params.plugin(self.name)
        ax, ay = float(a_h[0]), float(a_h[1])
        speed = math.hypot(ax, ay)
        if speed <= 1e-12:
            u = np.array([0.0, 0.0, float(a_h[2])])
            extras = {"attraction_weight": 0.0, "repulsion_weight": 0.0}
            return ControlOutput(u, a_h, np.eye(2), 0.0, beliefs, extras=extras)
        x, y = float(pose[0]), float(pose[1])
        vx, vy = ax / speed, ay / speed

        goal = context.goals[int(np.argmax(beliefs))]
        gx, gy = float(goal[0]) - x, float(goal[1]) - y
        dist_goal = math.hypot(gx, gy)
        w_att = p.attraction * confidence(beliefs) if dist_goal > 1e-9 else 0.0
        if w_att > 0.0:
            vx += w_att * gx / dist_goal
            vy += w_att * gy / dist_goal

        ob = context.obstacle
        nx, ny = x - ob.x_m, y - ob.y_m
        centre = math.hypot(nx, ny)
        surface = centre - ob.radius_m
        reach = max(0.0, 1.0 - surface / p.influence_m)
        w_rep = p.repulsion * reach * reach
        if w_rep > 0.0:
            if centre > 1e-12:
                nx, ny = nx / centre, ny / centre
            else:
                nx, ny = 1.0, 0.0
            vx += w_rep * nx
            vy += w_rep * ny

        norm = math.hypot(vx, vy)
        if norm <= 1e-12:  # the terms cancel the user's direction: stand still
            ux, uy = 0.0, 0.0
        else:
            ux, uy = speed * vx / norm, speed * vy / norm
        u = np.array([ux, uy, float(a_h[2])])
        extras = {"attraction_weight": w_att, "repulsion_weight": w_rep}
        return ControlOutput(u, a_h, np.eye(2), 0.0, beliefs, extras=extras)


PLUGIN = ControllerPlugin(
    PotentialField,
    params=PotentialFieldParams,
    table="potential_field",
    description="potential-field assistance: attraction to the predicted goal, repulsion"
    " from the pole, at the user's speed",
)
