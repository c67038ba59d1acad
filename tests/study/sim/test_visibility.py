"""What the participant's camera shows: the task visible while the arm moves over it.

Measured on segmentation masks in a headless scene with the protocol's
camera and the window's matrices (`study.sim.visibility`); the real
window's pixels are checked under Xvfb in tests/study/test_gui.py.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

import ngsc
from study.sim.camera import (
    CAMERA_FOV_DEG,
    Camera,
    project,
    projection_matrix,
    pybullet_matrix,
    unproject,
)
from study.sim.ik import DEFAULT_FRAME
from study.sim.scene import Scene, SceneConfig
from study.sim.visibility import (
    PROTOCOL_1_0_CAMERA,
    grid_positions,
    measure_visibility,
    workspace_fraction,
)

EARLIER = PROTOCOL_1_0_CAMERA


def _table(reports) -> str:
    lines = [f"{'env':4} {'body':7} {'>=50 %':>7} {'worst':>6}"]
    for r in reports:
        for name, body in r.objects.items():
            lines.append(
                f"{r.environment:4} {name:7} {body.share_at_least(0.5):7.0%} {body.worst:6.0%}"
            )
        lines.append(f"{r.environment:4} gripper in view at {r.gripper_in_view:.0%} of positions")
    return "\n".join(lines)


@pytest.mark.slow
def test_the_protocols_camera_keeps_target_pole_and_place_visible(paper) -> None:
    camera = paper.protocol.display
    config = SceneConfig(gui=False, camera=camera)  # the window's default size and aspect
    with Scene(config) as scene:
        reports = [
            measure_visibility(scene, ngsc.STUDY_ENVIRONMENTS[name], name=name, width_px=320)
            for name in paper.protocol.design.environments
        ]
    table = _table(reports)
    print("\nprotocol camera, 7 x 7 gripper positions:\n" + table)
    assert len(reports) == 4 and all(len(r.positions) == 49 for r in reports)
    for r in reports:
        for name, body in r.objects.items():
            assert body.unoccluded_px > 50, (r.environment, name)  # big enough to measure
            assert body.share_at_least(0.5) >= 0.95, f"{r.environment} {name}\n{table}"
        # the fingers show, inside the picture, wherever the gripper goes
        assert r.gripper_in_view == 1.0, table
        assert r.workspace_in_view == pytest.approx(1.0)
    frac = reports[0].workspace_fraction
    earlier = workspace_fraction(EARLIER, DEFAULT_FRAME, 1280 / 800)
    print(f"workspace mat: {frac:.1%} of a 1280 x 800 window (earlier camera {earlier:.1%})")
    assert earlier == pytest.approx(0.051, abs=0.005)
    assert frac > 2.5 * earlier


def test_the_measure_sees_the_earlier_view_hide_the_task() -> None:
    """Not vacuous: with the earlier camera and an opaque arm the red object disappears."""
    with Scene(SceneConfig(gui=False, camera=EARLIER)) as scene:
        r = measure_visibility(scene, ngsc.STUDY_ENVIRONMENTS["E1"], name="E1", width_px=320)
    print("\nearlier camera, opaque arm:\n" + _table([r]))
    assert r.objects["target"].share_at_least(0.5) < 0.9
    assert r.objects["target"].worst == 0.0
    assert r.gripper_in_view < 0.5  # the hand hides its own fingers from behind


def test_a_see_through_arm_counts_only_when_faint_enough() -> None:
    """At opacity 0.6 one link leaves 16 % of the contrast: the links hide what lies behind."""
    cam = Camera(arm_opacity=0.6)
    with Scene(SceneConfig(gui=False, camera=cam)) as scene:
        r = measure_visibility(scene, ngsc.STUDY_ENVIRONMENTS["E1"], grid_n=3)
        assert min(b.worst for b in r.objects.values()) < 0.5
        # the scene is left as the camera draws it, not with the links hidden
        colour = scene._p.getVisualShapeData(scene.robot, physicsClientId=scene.client)[1][7]
        assert colour[3] == pytest.approx(0.6)


def test_grid_covers_the_workspace_edges_included() -> None:
    pts = np.array(grid_positions(7))
    assert pts.shape == (49, 2)
    assert pts.min(axis=0) == pytest.approx([0.0, 0.0])
    assert pts.max(axis=0) == pytest.approx([0.5, 0.5])


@pytest.mark.parametrize(
    "camera",
    [Camera(), EARLIER, Camera.model_validate({"camera_yaw_deg": 30.0, "camera_pitch_deg": -20.0})],
    ids=["default", "earlier", "side"],
)
def test_the_matrices_are_pybullets(camera: Camera) -> None:
    view = p.computeViewMatrixFromYawPitchRoll(
        camera.target_world_m, camera.distance_m, camera.yaw_deg, camera.pitch_deg, 0.0, 2
    )
    assert pybullet_matrix(camera.view_matrix()) == pytest.approx(list(view), abs=1e-6)
    proj = p.computeProjectionMatrixFOV(CAMERA_FOV_DEG, 1.6, 0.01, 10.0)
    assert pybullet_matrix(projection_matrix(1.6, 0.01, 10.0)) == pytest.approx(
        list(proj), abs=1e-6
    )
    # the target lands in the window's centre; unproject inverts project
    assert project(camera, camera.target_world_m, 800, 600)[0] == pytest.approx(
        [400, 300, camera.distance_m]
    )
    point = unproject(camera, 37.0, 555.0, 0.3, 800, 600)
    assert project(camera, point, 800, 600)[0] == pytest.approx([37.0, 555.0, 0.3])
    assert np.linalg.norm(camera.forward()) == pytest.approx(1.0)
    assert math.dist(camera.eye_world_m(), camera.target_world_m) == pytest.approx(
        camera.distance_m
    )
