"""Checks of a learned policy: held-out environments and its agreement with the LWR model.

Held-out environments are drawn from seed sequences ``[HELD_OUT_KEY, 0, i]``.
Training draws environment ``i`` from ``[seed, i]`` (`ngsc.trajopt`), a
sequence of another length, so no held-out environment is a training one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ngsc.errors import InvalidParameterError
from ngsc.fisher import FisherParams, FisherPlan, compute_fisher
from ngsc.geometry import Environment, SamplerParams, sample_environment, signed_distance
from ngsc.policy import RobotPolicy

HELD_OUT_KEY = 0x4E47_5343  # "NGSC"
_SAMPLER = SamplerParams()
_FISHER = FisherParams()


def held_out_environments(n: int, params: SamplerParams = _SAMPLER) -> list[Environment]:
    """``n`` random environments no training run draws (module docstring)."""
    if n < 1:
        raise InvalidParameterError(f"n must be >= 1, got {n}")
    return [
        sample_environment(np.random.default_rng([HELD_OUT_KEY, 0, i]), params, f"held-out-{i}")
        for i in range(n)
    ]


@dataclass(frozen=True)
class LWRAgreement:
    """How the LWR model of Algorithm 2 compares with the policy it is fitted to."""

    #: mean cosine similarity of the LWR and policy velocities, states beyond ``near_m``
    mean_cosine_far: float
    n_far: int
    #: mean outward component (v / |v|) . n of the LWR and the policy velocity within ``near_m``
    lwr_outward_near: float
    policy_outward_near: float
    n_near: int
    near_m: float


def lwr_agreement(
    policy: RobotPolicy,
    n_states: int,
    rng: np.random.Generator,
    near_m: float = 0.05,
    fisher: FisherParams = _FISHER,
    near_fraction: float = 0.3,
) -> LWRAgreement:
    """LWR against policy at ``n_states`` random states of random environments.

    Each state is a random environment's obstacle and one of its goals (an
    object or the place), with the gripper uniform over the free workspace;
    ``near_fraction`` of them are drawn within ``near_m`` of the obstacle
    surface so that both regimes are measured. States closer than 1 cm to
    the obstacle surface or 2 cm to the goal (where the trials end) are
    skipped. The LWR velocity is
    `compute_fisher`'s ``lwr_velocity`` with offsets from ``rng``.
    """
    if n_states < 1:
        raise InvalidParameterError(f"n_states must be >= 1, got {n_states}")
    plan = FisherPlan.sample(fisher, rng)
    far_cos: list[float] = []
    near_lwr: list[float] = []
    near_pol: list[float] = []
    n_near_wanted = round(near_fraction * n_states)
    tries = 0
    while len(far_cos) + len(near_lwr) < n_states:
        if tries % 10 == 0:  # a new environment and goal every ten draws
            env = sample_environment(rng)
            goals = np.vstack([env.object_positions(), env.place.center[None]])
            goal = goals[int(rng.integers(0, goals.shape[0]))]
        tries += 1
        if len(near_lwr) < n_near_wanted:
            angle = rng.uniform(-math.pi, math.pi)
            r = env.obstacle.radius_m + rng.uniform(0.01, near_m)
            p = env.obstacle.center + r * np.array([math.cos(angle), math.sin(angle)])
        else:
            p = rng.uniform(0.0, 0.5, size=2)
        d = float(signed_distance(p, env.obstacle))
        if not (0.0 <= p[0] <= 0.5 and 0.0 <= p[1] <= 0.5) or d < 0.01:
            continue
        if math.dist(p, goal) < 0.02:
            continue
        near = d <= near_m
        if near and len(near_lwr) >= n_near_wanted:
            continue
        if not near and len(far_cos) >= n_states - n_near_wanted:
            continue
        res = compute_fisher(
            p, float(rng.uniform(-math.pi, math.pi)), env.obstacle, goal[None], policy, plan
        )
        lwr = res.lwr_velocity[0]
        pol = res.robot_actions[0, 0:2]
        lwr_u = lwr / max(float(np.hypot(*lwr)), 1e-12)
        pol_u = pol / max(float(np.hypot(*pol)), 1e-12)
        if near:
            n = (p - env.obstacle.center) / math.dist(p, env.obstacle.center)
            near_lwr.append(float(lwr_u @ n))
            near_pol.append(float(pol_u @ n))
        else:
            far_cos.append(float(lwr_u @ pol_u))
    return LWRAgreement(
        float(np.mean(far_cos)) if far_cos else math.nan,
        len(far_cos),
        float(np.mean(near_lwr)) if near_lwr else math.nan,
        float(np.mean(near_pol)) if near_pol else math.nan,
        len(near_lwr),
        near_m,
    )
