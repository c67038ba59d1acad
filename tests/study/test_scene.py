"""The PyBullet scene: IK over the workspace, frames, grasp and release."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ngsc import STUDY_ENVIRONMENTS
from study.sim.ik import DEFAULT_FRAME
from study.sim.scene import Scene, SceneConfig


@pytest.fixture(scope="module")
def scene():
    with Scene(SceneConfig(gui=False)) as s:
        s.set_environment(STUDY_ENVIRONMENTS["E1"])
        yield s


def test_ik_reaches_a_grid_over_the_workspace_within_5_mm(scene: Scene) -> None:
    worst_m = 0.0
    for yaw in np.linspace(-math.pi, math.pi, 9):
        for x in np.linspace(0.0, 0.5, 21):
            for y in np.linspace(0.0, 0.5, 21):
                reached = scene.move_gripper(x, y, yaw)
                worst_m = max(worst_m, math.hypot(reached[0] - x, reached[1] - y))
                assert abs(reached[2] - yaw) < 1e-3, (x, y, yaw, reached)
                assert abs(scene.reached_height_m - DEFAULT_FRAME.gripper_height_m) < 0.005
    assert worst_m < 0.005


def test_frames_are_right_handed_and_invert() -> None:
    f = DEFAULT_FRAME
    ox, oy = f.to_world(0.0, 0.0)
    ax, ay = f.to_world(1.0, 0.0)
    bx, by = f.to_world(0.0, 1.0)
    cross = (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)
    assert cross > 0  # table x, y, z up map to a right-handed world frame (no mirror)
    assert f.to_table(*f.to_world(0.12, 0.34)) == pytest.approx((0.12, 0.34))
    assert bx > ox  # away from the robot is ahead of it


def test_an_unreachable_pose_shows_as_a_miss(scene: Scene) -> None:
    reached = scene.move_gripper(0.25, 2.0, 0.0)  # 2 m away
    assert reached[1] < 1.0  # the arm reports where it got, not the command


def test_grasp_carries_the_object_and_release_puts_it_down(scene: Scene) -> None:
    env = STUDY_ENVIRONMENTS["E1"]
    scene.set_environment(env)
    target = env.target.center
    pose = scene.move_gripper(target[0], target[1], 0.0)
    scene.grasp(env.target_index, pose[:2])
    pose = scene.move_gripper(0.3, 0.1, 0.5)
    assert scene.object_positions()[env.target_index] == pytest.approx(pose[:2])
    assert scene.release(pose[:2]) == env.target_index
    assert scene.held is None
    scene.move_gripper(0.1, 0.1, 0.0)
    assert scene.object_positions()[env.target_index] == pytest.approx(pose[:2])


def test_camera_image_shows_something(scene: Scene) -> None:
    img = scene.camera_image(160, 100)
    assert img.shape == (100, 160, 3)
    assert img.std() > 5
