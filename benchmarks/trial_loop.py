"""Per-step cost of a headless NG trial against bare PyBullet IK + joint reset, and 30 Hz pacing.

Run: /work/venv/bin/python benchmarks/trial_loop.py [--realtime-s 30]

1. A headless NG trial (scripted device, E1, the shipped network) step by
   step, against `pybullet.calculateInverseKinematics` (PyBullet's defaults)
   plus resetting the 7 arm joints along the same gripper path, in the same
   run. The time spent inside the NG controller's step and inside its
   network call are reported too, against the same reference: they show how
   much of the trial step the assistance itself costs.
2. The real-time loop (DC, an idle scripted device forced to real time):
   the measured period over ``--realtime-s`` seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

import ngsc
from ngsc.inference import load_policy
from ngsc.policy import RobotPolicy
from study.devices.base import DeviceAction
from study.devices.scripted import GoalSeeker, ScriptedDevice
from study.record import schema
from study.record.recorder import TrialRecorder
from study.runtime.trial_loop import LoopConfig, run_trial
from study.sim.ik import ARM_JOINTS, GRASP_LINK
from study.sim.scene import Scene, SceneConfig


class Timed:
    """Wraps a callable and adds up the seconds spent in it."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.seconds = 0.0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0


def ng_trial(
    scene: Scene,
    env: ngsc.Environment,
    parts: dict[str, float] | None = None,
    n_samples: int | None = None,
    policy: RobotPolicy | None = None,
) -> tuple[float, int, np.ndarray]:
    """(seconds, steps, gripper path) of one NG trial; ``parts`` gets the controller's share."""
    rec = TrialRecorder(None, 1)
    scene.set_environment(env)
    params = ngsc.ControllerParams()
    if n_samples is not None:
        params = dataclasses.replace(
            params, fisher=dataclasses.replace(params.fisher, n_samples=n_samples)
        )
    controller = ngsc.make_controller("NG", params, policy)
    if parts is not None:
        step = controller.step = Timed(controller.step)  # type: ignore[method-assign]
        network = controller.policy.actions = Timed(controller.policy.actions)  # type: ignore[method-assign]
    t0 = time.perf_counter()
    run_trial(
        scene,
        ScriptedDevice(GoalSeeker()),
        controller,
        env,
        rec,
        LoopConfig(realtime=False),
    )
    dt = time.perf_counter() - t0
    if parts is not None:
        parts["controller"] = step.seconds
        parts["network"] = network.seconds
    i = schema.SAMPLE_COLUMN_NAMES.index("x_m")
    path = np.array([r[i : i + 3] for r in rec.samples], dtype=float)  # x_m, y_m, yaw_rad
    return dt, len(rec.samples), path


def bare_ik(scene: Scene, path: np.ndarray) -> float:
    import pybullet as p

    f, cid, robot = scene.frame, scene.client, scene.robot
    t0 = time.perf_counter()
    for x, y, yaw in path:
        wx, wy = f.to_world(x, y)
        orn = p.getQuaternionFromEuler([math.pi, 0.0, f.yaw_to_world(yaw)])
        q = p.calculateInverseKinematics(
            robot, GRASP_LINK, [wx, wy, f.gripper_height_m], orn, physicsClientId=cid
        )
        for j in ARM_JOINTS:
            p.resetJointState(robot, j, q[j], physicsClientId=cid)
    return time.perf_counter() - t0


class Idle(ScriptedDevice):
    realtime = True


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--realtime-s", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--n-samples",
        type=int,
        default=None,
        help="NG's LWR sample count N per goal (default: the protocol default, 48)",
    )
    ap.add_argument("--weights", default=None, help="a policy weights file (default: shipped)")
    args = ap.parse_args()
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    policy = load_policy(args.weights) if args.weights else None
    with Scene(SceneConfig(gui=False)) as scene:
        ratios, trial_ms, bare_ms, ctrl_ms, net_ms = [], [], [], [], []
        for _ in range(args.repeats):
            parts: dict[str, float] = {}
            dt, n, path = ng_trial(scene, env, parts, args.n_samples, policy)
            db = bare_ik(scene, path)
            trial_ms.append(dt / n * 1e3)
            bare_ms.append(db / n * 1e3)
            ctrl_ms.append(parts["controller"] / n * 1e3)
            net_ms.append(parts["network"] / n * 1e3)
            ratios.append(dt / db)
        ref = float(np.median(bare_ms))
        print(
            f"NG trial: {n} steps; per step {np.median(trial_ms):.3f} ms (median of"
            f" {args.repeats}); bare IK + joint reset {ref:.3f} ms;"
            f" ratio {np.median(ratios):.2f}x (min {min(ratios):.2f}, max {max(ratios):.2f})"
        )
        print(
            f"  of which the NG controller step {np.median(ctrl_ms):.3f} ms"
            f" ({np.median(ctrl_ms) / ref:.2f}x the reference), its network call"
            f" {np.median(net_ms):.3f} ms ({np.median(net_ms) / ref:.2f}x)"
        )
        rec = TrialRecorder(None, 1)
        scene.set_environment(env)
        run_trial(
            scene,
            Idle(lambda o: DeviceAction()),
            ngsc.make_controller("DC"),
            env,
            rec,
            LoopConfig(rules=ngsc.TaskRules(timeout_s=args.realtime_s), realtime=True),
        )
        k = schema.SAMPLE_COLUMN_NAMES.index("loop_period_s")
        periods = np.array([r[k] for r in rec.samples[1:]]) * 1e3
        q = np.percentile(periods, [1, 50, 99, 99.9])
        print(
            f"real-time loop, {args.realtime_s:g} s, {len(periods)} periods: mean"
            f" {periods.mean():.3f} ms, p1 {q[0]:.3f}, p50 {q[1]:.3f}, p99 {q[2]:.3f},"
            f" p99.9 {q[3]:.3f}, max {periods.max():.3f} ms; |p99 - 33.333| ="
            f" {abs(q[2] - 1000 / 30):.3f} ms"
        )


if __name__ == "__main__":
    main()
