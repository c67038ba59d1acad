"""Shared generators for the `ngsc` tests: seeded sweeps over random environments."""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ngsc.controllers import StepContext
from ngsc.geometry import Environment, sample_environment, signed_distance

N_CASES = 1000


@dataclass(frozen=True)
class Case:
    """One sampled situation: environment, gripper pose, user command, step context."""

    env: Environment
    pose: np.ndarray
    a_h: np.ndarray
    context: StepContext


@functools.cache
def environment_pool(seed: int, size: int = 100) -> tuple[Environment, ...]:
    """``size`` random valid environments, sampled once per seed and shared by the sweeps."""
    rng = np.random.default_rng(seed)
    return tuple(sample_environment(rng) for _ in range(size))


def random_environment(rng: np.random.Generator, seed: int = 0) -> Environment:
    """One environment of the pool, chosen by ``rng``."""
    pool = environment_pool(seed)
    return pool[int(rng.integers(len(pool)))]


def random_cases(
    seed: int, n: int = N_CASES, min_obstacle_distance_m: float = 0.0
) -> Iterator[Case]:
    """``n`` random cases: random environment, phase, pose outside the obstacle, command."""
    rng = np.random.default_rng(seed)
    made = 0
    while made < n:
        env = random_environment(rng, seed)
        p = rng.uniform(0.0, 0.5, size=2)
        if signed_distance(p, env.obstacle) <= min_obstacle_distance_m:
            continue
        pick = rng.random() < 0.5
        goals = env.object_positions() if pick else env.place.center[None, :]
        speed = rng.uniform(0.01, 0.2)
        heading = rng.uniform(-math.pi, math.pi)
        a_h = np.array(
            [speed * math.cos(heading), speed * math.sin(heading), rng.uniform(-1.0, 1.0)]
        )
        pose = np.array([p[0], p[1], rng.uniform(-math.pi, math.pi)])
        yield Case(env, pose, a_h, StepContext(goals, env.obstacle, env.start.position))
        made += 1


class ConstantField:
    """The same robot action everywhere: a locally uniform field."""

    def actions(self, states: np.ndarray) -> np.ndarray:
        out = np.zeros((states.shape[0], 4))
        out[:, :2] = [0.6, 0.8]
        out[:, 2] = 1.0
        return out
