"""Goal prediction: beliefs b_g over the goal candidates (Algorithm 1, line 4).

Two predictors, chosen by `BeliefParams.method`:

- ``"distance"`` (default, the paper's Fig. 4b): ``b_g ∝ d_g^-k`` with
  ``d_g`` the distance from the gripper to goal g. Inverse distance rather
  than a softmax of -d: far from every goal the beliefs are nearly uniform
  (the user gets authority back, as in Fig. 4b's top right corner), and they
  sharpen only as the gripper closes in on one goal.
- ``"maxent"``: the Bayesian MaxEnt prediction of Dragan & Srinivasa 2013,
  ``P(g | xi_{S->U}) ∝ exp(-C(xi_{S->U}) - V_g(U)) / exp(-V_g(S)) P(g)``
  with the cost of a path its length times the rationality ``beta`` and the
  optimal cost-to-go ``V_g(x) = beta |x - g|``. The cost of the path so far
  is the same for every goal and cancels in the normalisation, so the belief
  needs only the start S and the current position U:
  ``b_g ∝ P(g) exp(-beta (|U - g| - |S - g|))``. A goal the user has moved
  toward gains; one moved away from loses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from ngsc.errors import InvalidBeliefsError, InvalidParameterError
from ngsc.types import FloatArray

BeliefMethod = Literal["distance", "maxent"]


@dataclass(frozen=True)
class BeliefParams:
    """Parameters of the goal predictor."""

    method: BeliefMethod = "distance"
    #: exponent k of the inverse-distance beliefs
    distance_power: float = 2.0
    #: distances below this (m) count as this, so a goal reached is not a division by 0
    min_distance_m: float = 0.005
    #: rationality beta of the MaxEnt predictor (1/m)
    rationality_per_m: float = 15.0

    def __post_init__(self) -> None:
        if self.method not in ("distance", "maxent"):
            raise InvalidParameterError(
                f"belief method must be 'distance' or 'maxent', got {self.method!r}"
            )
        for name in ("distance_power", "min_distance_m", "rationality_per_m"):
            if not getattr(self, name) > 0:
                raise InvalidParameterError(f"{name} must be > 0, got {getattr(self, name)}")


def _softmax(logits: list[float]) -> FloatArray:
    # A handful of goals per control step: plain floats cost less than numpy calls.
    top = max(logits)
    z = [math.exp(v - top) for v in logits]
    total = sum(z)
    return np.array([v / total for v in z])


def _distances(position: FloatArray, goals: FloatArray) -> list[float]:
    px, py = position.tolist()
    return [math.hypot(gx - px, gy - py) for gx, gy in goals.tolist()]


def distance_beliefs(position: FloatArray, goals: FloatArray, params: BeliefParams) -> FloatArray:
    """Inverse-distance beliefs ``b_g ∝ d_g^-k`` over ``goals`` (G, 2)."""
    k = params.distance_power
    floor = params.min_distance_m
    return _softmax([-k * math.log(max(d, floor)) for d in _distances(position, goals)])


def maxent_beliefs(
    position: FloatArray,
    start: FloatArray,
    goals: FloatArray,
    params: BeliefParams,
    prior: FloatArray | None = None,
) -> FloatArray:
    """Dragan & Srinivasa's MaxEnt beliefs with Euclidean cost-to-go (module docstring)."""
    beta = params.rationality_per_m
    now, then = _distances(position, goals), _distances(start, goals)
    logits = [-beta * (a - b) for a, b in zip(now, then, strict=True)]
    if prior is not None:
        with np.errstate(divide="ignore"):
            log_prior = np.log(check_beliefs(prior, goals.shape[0])).tolist()
        logits = [v + lp for v, lp in zip(logits, log_prior, strict=True)]
    return _softmax(logits)


def predict_beliefs(
    position: FloatArray, start: FloatArray, goals: FloatArray, params: BeliefParams
) -> FloatArray:
    """Beliefs over ``goals`` by the method ``params`` selects."""
    if params.method == "maxent":
        return maxent_beliefs(position, start, goals, params)
    return distance_beliefs(position, goals, params)


def check_beliefs(beliefs: ArrayLike, n_goals: int, atol: float = 1e-6) -> FloatArray:
    """``beliefs`` as a float array of ``n_goals`` non-negative values summing to 1.

    Raises `InvalidBeliefsError` naming the problem otherwise.
    """
    b = np.asarray(beliefs, dtype=float)
    if b.shape != (n_goals,):
        raise InvalidBeliefsError(f"beliefs must have shape ({n_goals},), got {b.shape}")
    if not np.all(np.isfinite(b)):
        raise InvalidBeliefsError(f"beliefs must be finite, got {b.tolist()}")
    if np.any(b < 0):
        raise InvalidBeliefsError(f"beliefs must be >= 0, got {b.tolist()}")
    total = float(b.sum())
    if abs(total - 1.0) > atol:
        raise InvalidBeliefsError(f"beliefs must sum to 1, got {b.tolist()} (sum {total:.6g})")
    return b


def confidence(beliefs: FloatArray) -> float:
    """Confidence of the prediction in [0, 1]: 0 for uniform beliefs, 1 for a certain one.

    ``(max b - 1/G) / (1 - 1/G)``; with a single goal it is 1.
    """
    g = beliefs.shape[0]
    if g == 1:
        return 1.0
    return float((beliefs.max() - 1.0 / g) / (1.0 - 1.0 / g))
