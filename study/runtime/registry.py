"""The trial runners by name: ``pybullet`` (people, and simulated ones) and ``scripted`` (tests).

To plug in a runner, add a factory to `RUNNERS` (``"name":
"module:callable"``, imported only when asked for, or a callable); it
takes the runner options as keywords and returns a
`study.runtime.runner.TrialRunner`. The default, ``pybullet``, is
`study.runtime.teleop.make_runner`; ``scripted`` is
`study.runtime.scripted.ScriptedRunner`, synthetic trials for tests.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from study.errors import RunnerNotInstalledError
from study.runtime.runner import TrialRunner

#: Runner factories by name: "module:callable" (imported when asked for) or a callable.
#: The callable takes keyword options and returns a `TrialRunner`.
RUNNERS: dict[str, str | Callable[..., TrialRunner]] = {
    "pybullet": "study.runtime.teleop:make_runner",
    "scripted": "study.runtime.scripted:ScriptedRunner",
}

DEFAULT_RUNNER = "pybullet"


def load_runner(name: str = DEFAULT_RUNNER, **options: Any) -> TrialRunner:
    """The trial runner called ``name``, built with ``options``.

    Raises `RunnerNotInstalledError` if its module is not available.
    """
    try:
        target = RUNNERS[name]
    except KeyError:
        raise RunnerNotInstalledError(
            f"unknown trial runner {name!r}; known: {', '.join(RUNNERS)}"
        ) from None
    if callable(target):
        return _checked(target(**options), name)
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name == module_name:
            raise RunnerNotInstalledError(
                f"the {name} teleoperation runner is not installed yet ({module_name} is missing;"
                " it comes with the teleoperation issue); nothing was run"
            ) from None
        raise RunnerNotInstalledError(
            f"the {name} runner needs {e.name}, which is not installed (pip install {e.name})"
        ) from None
    return _checked(getattr(module, attr)(**options), name)


def _checked(runner: Any, name: str) -> TrialRunner:
    if not isinstance(runner, TrialRunner):
        raise RunnerNotInstalledError(f"runner {name!r} did not give a TrialRunner: {runner!r}")
    return runner
