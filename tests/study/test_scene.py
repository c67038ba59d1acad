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


def test_each_environment_shows_exactly_its_cylinders_where_and_in_the_colour_it_says() -> None:
    """Cylinders are reused between environments: none is left over, none has the old look."""
    from dataclasses import replace

    from study.sim.scene import BLUE, GREEN, OTHER_OBJECT, RED

    e1, e2 = STUDY_ENVIRONMENTS["E1"], STUDY_ENVIRONMENTS["E2"]
    wide = replace(e2, obstacle=replace(e2.obstacle, radius_m=e2.obstacle.radius_m * 1.5))
    with Scene(SceneConfig(gui=False)) as s:
        p, cid = s._p, s.client
        fixed = p.getNumBodies(physicsClientId=cid)  # the robot, the table and the mat
        for env in (e1, e2, wide, e1, e1):
            s.set_environment(env)
            cylinders = [*env.objects, env.obstacle, env.place]
            bodies = [*s._object_bodies, s.task_bodies()["pole"], s.task_bodies()["place"]]
            assert p.getNumBodies(physicsClientId=cid) == fixed + len(cylinders)
            assert len(set(bodies)) == len(cylinders)
            colours = [
                *(RED if i == env.target_index else OTHER_OBJECT for i in range(len(env.objects))),
                BLUE,
                GREEN,
            ]
            for c, body, rgba in zip(cylinders, bodies, colours, strict=True):
                (shape,) = p.getVisualShapeData(body, physicsClientId=cid)
                assert shape[3][0] == pytest.approx(c.height_m)  # (length, radius, ...)
                assert shape[3][1] == pytest.approx(c.radius_m)
                assert shape[7] == pytest.approx(rgba)
                pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
                wx, wy = s.frame.to_world(c.x_m, c.y_m)
                assert pos == pytest.approx((wx, wy, c.height_m / 2 + 0.001), abs=1e-9)
                assert orn == pytest.approx((0, 0, 0, 1))
            assert s.held is None and s.object_positions() == pytest.approx(env.object_positions())
            if env is e1:
                s.grasp(env.target_index, np.array([0.3, 0.2]))  # left held for the next one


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


def test_the_arm_takes_the_cameras_opacity_and_the_fingers_stay_opaque(scene: Scene) -> None:
    from study.sim.camera import Camera
    from study.sim.scene import FINGER_LINKS, SEE_THROUGH_LINKS

    def alphas() -> dict[int, float]:
        data = scene._p.getVisualShapeData(scene.robot, physicsClientId=scene.client)
        return {row[1]: row[7][3] for row in data}

    assert all(alphas()[k] == pytest.approx(Camera().arm_opacity) for k in SEE_THROUGH_LINKS)
    scene.set_camera(Camera(arm_opacity=1.0))
    assert set(alphas().values()) == {1.0}
    scene.set_camera(Camera(arm_opacity=0.2))
    a = alphas()
    assert all(a[k] == pytest.approx(0.2) for k in SEE_THROUGH_LINKS)
    assert all(a[k] == 1.0 for k in FINGER_LINKS)
    scene.set_camera(Camera())


# --- on-screen text --------------------------------------------------------------------

#: what the runner shows: a caption, a message and a small hint, the longest wording seen
SCREEN = [
    ("caption", 0, "Practice 4 of 4    Mode D", 1.6),
    (
        "message",
        2,
        "Paused. Press the pause button (button 2 on the joystick) to continue the trial.",
        1.6,
    ),
    ("hint", 3, "Experimenter: press X in this window to abort the trial.", 1.2),
]


@pytest.mark.parametrize(
    "size_px",
    [(640, 480), (800, 600), (1024, 640), (1280, 800), (1280, 1024), (1920, 1080), (3840, 2160)],
)
def test_text_stays_inside_the_window(size_px: tuple[int, int]) -> None:
    from study.sim.camera import Camera, project, unproject
    from study.sim.scene import TEXT_DEPTH_M, ScreenText, layout_text, text_width_px

    width, height = size_px
    texts = [ScreenText(line, text, (0, 0, 0), size) for _, line, text, size in SCREEN]
    rows = layout_text(texts, width, height)
    assert " ".join(r.text for r in rows).split() == " ".join(t.text for t in texts).split()
    assert rows[0].text == SCREEN[0][2]  # a short text stays whole, its spacing kept
    bottom = 0.0
    cam = Camera()
    for row in rows:
        assert row.width_px == pytest.approx(text_width_px(row.text, row.size))
        # the row's box: from the anchor right by its (over-estimated) width, up by its ascent
        assert 0 <= row.u_px and row.u_px + row.width_px <= width, row
        assert row.v_px - row.ascent_px >= bottom - 1e-9 and row.v_px <= height, row
        bottom = row.v_px
        # it grows with the window: the same share of the height at every size
        assert row.size == pytest.approx(
            next(s for _, _, t, s in SCREEN if row.text in t or t.startswith(row.text[:8]))
            * height
            / 800
        )
        # the anchor put in the world lands on that pixel, in front of the whole scene
        anchor = unproject(cam, row.u_px, row.v_px, TEXT_DEPTH_M, width, height)
        assert project(cam, anchor, width, height)[0] == pytest.approx(
            [row.u_px, row.v_px, TEXT_DEPTH_M]
        )
    # the texts stay in the top third, above most of the task
    assert bottom < height / 3


def test_pybullets_font_is_never_wider_than_estimated() -> None:
    from study.sim.scene import text_width_px

    # widths measured in PyBullet's window at text size 1.0 (pixels)
    measured = {
        "MMMMMMMMMM": 108,
        "WWWWWWWWWW": 129,
        "Paused. Press the pause button to continue.": 281,
        "Experimenter: press X in this window to abort the trial.": 349,
        "Trial 5 of 48    Mode B": 140,
        "0123456789": 77,
    }
    for text, px in measured.items():
        assert px <= text_width_px(text, 1.0) <= 1.4 * px, text
    assert 28 <= text_width_px("iiiiiiiiii", 1.0)  # narrow letters: a loose bound


def test_long_text_wraps_and_ends_in_an_ellipsis() -> None:
    from study.sim.scene import MAX_ROWS_PER_SLOT, ScreenText, layout_text

    rows = layout_text([ScreenText(0, "word " * 200, (0, 0, 0), 1.6)], 640, 480)
    assert len(rows) == MAX_ROWS_PER_SLOT and rows[-1].text.endswith("...")
    long_word = layout_text([ScreenText(0, "x" * 300, (0, 0, 0), 1.6)], 640, 480)
    assert all(r.u_px + r.width_px <= 640 for r in long_word)
    lines = layout_text([ScreenText(0, "one\ntwo\tthree", (0, 0, 0), 1.6)], 640, 480)
    assert [r.text for r in lines] == ["one", "two three"]


def test_show_text_is_a_no_op_headless(scene: Scene) -> None:
    scene.show_text("message", "hello", line=2)
    assert scene.text_rows() == []


# --- PyBullet's console output -----------------------------------------------------------

CONSOLE_SCRIPT = r"""
import sys
from pathlib import Path
import ngsc
from study.sim.scene import Scene, SceneConfig
print("before")
scene = Scene(SceneConfig(gui=False, log_path=Path(sys.argv[1]))).connect()
scene.set_environment(ngsc.STUDY_ENVIRONMENTS["E1"])
print("connected")
scene.disconnect()
print("after", flush=True)
"""


def test_pybullets_console_output_goes_to_the_log(tmp_path) -> None:
    import subprocess
    import sys

    log = tmp_path / "logs" / "pybullet.log"
    res = subprocess.run(
        [sys.executable, "-c", CONSOLE_SCRIPT, str(log)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["before", "connected", "after"]  # Python's own output stays
    assert res.stderr == ""
    assert "pybullet build time" in log.read_text()


def test_moving_the_robot_away_and_back_leaves_the_arm_where_it_was(scene: Scene) -> None:
    scene.move_gripper(0.3, 0.3, 0.0)
    before = scene.gripper_points_world()
    scene.move_robot_away(True)
    scene.move_gripper(0.3, 0.3, 0.0)
    assert scene.gripper_points_world()[0][2] < -50
    scene.move_robot_away(False)
    scene.move_gripper(0.3, 0.3, 0.0)
    assert scene.gripper_points_world() == pytest.approx(before)
    assert scene.reached_height_m == pytest.approx(DEFAULT_FRAME.gripper_height_m, abs=1e-3)


def test_a_move_leaves_the_arm_at_the_ik_joints_at_rest(scene: Scene) -> None:
    from study.sim.ik import ARM_JOINTS, panda_ik, panda_ik_joints

    scene.set_environment(STUDY_ENVIRONMENTS["E2"])
    q7 = float(scene.joint_positions()[6])
    wx, wy = DEFAULT_FRAME.to_world(0.3, 0.2)
    world_yaw = DEFAULT_FRAME.yaw_to_world(0.7)
    expected = panda_ik_joints(wx, wy, DEFAULT_FRAME.gripper_height_m, world_yaw, q7)
    assert panda_ik(wx, wy, DEFAULT_FRAME.gripper_height_m, world_yaw, q7).tolist() == expected
    scene.move_gripper(0.3, 0.2, 0.7)
    assert scene.joint_positions().tolist() == expected
    states = scene._p.getJointStates(scene.robot, ARM_JOINTS, physicsClientId=scene.client)
    assert [s[0] for s in states] == pytest.approx(expected, abs=1e-12)
    assert [s[1] for s in states] == [0.0] * 7  # reset at rest, as resetJointState leaves it
