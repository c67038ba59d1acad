"""Natural Gradient Shared Control (Oh, Wu, Toussaint, Mainprice, RO-MAN 2020).

Pure algorithm code: arrays in, arrays out, parameters in frozen dataclasses,
randomness from an explicit `numpy.random.Generator`. No files, GUI or database,
and nothing of `study` or `analysis`.

The task's rules (`ngsc.task`) live here too, so that the autonomous rollouts
(`ngsc.rollout`), the study's trials and its simulated participants share them.
"""

from ngsc.beliefs import BeliefParams, check_beliefs, confidence, predict_beliefs
from ngsc.controllers import (
    AvoidanceParams,
    BlendingParams,
    ControllerParams,
    ControlOutput,
    NaturalGradientParams,
    StepContext,
    arbitration,
)
from ngsc.errors import (
    DependencyNotInstalled,
    Error,
    InvalidBeliefsError,
    InvalidEnvironmentError,
    InvalidParameterError,
    InvalidStateError,
    UnknownControllerError,
    WeightsError,
)
from ngsc.fisher import FisherParams, compute_fisher
from ngsc.geometry import (
    STUDY_ENVIRONMENTS,
    TABLE_WORKSPACE,
    Cylinder,
    Environment,
    EnvironmentRules,
    Pose,
    SamplerParams,
    Workspace,
    sample_environment,
    signed_distance,
    signed_distance_gradient,
    wrap_angle,
)
from ngsc.policy import AnalyticExpert, ExpertParams, RobotPolicy, make_states
from ngsc.registry import ControllerPlugin, make_controller, method_names, method_registry
from ngsc.task import TaskRules
from ngsc.types import FloatArray

__version__ = "0.1.0"

__all__ = [
    "STUDY_ENVIRONMENTS",
    "TABLE_WORKSPACE",
    "AnalyticExpert",
    "AvoidanceParams",
    "BeliefParams",
    "BlendingParams",
    "ControlOutput",
    "ControllerParams",
    "ControllerPlugin",
    "Cylinder",
    "DependencyNotInstalled",
    "Environment",
    "EnvironmentRules",
    "Error",
    "ExpertParams",
    "FisherParams",
    "FloatArray",
    "InvalidBeliefsError",
    "InvalidEnvironmentError",
    "InvalidParameterError",
    "InvalidStateError",
    "NaturalGradientParams",
    "Pose",
    "RobotPolicy",
    "SamplerParams",
    "StepContext",
    "TaskRules",
    "UnknownControllerError",
    "WeightsError",
    "Workspace",
    "arbitration",
    "check_beliefs",
    "compute_fisher",
    "confidence",
    "make_controller",
    "make_states",
    "method_names",
    "method_registry",
    "predict_beliefs",
    "sample_environment",
    "signed_distance",
    "signed_distance_gradient",
    "wrap_angle",
]
