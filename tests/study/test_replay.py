"""`study replay`: stored trials rendered from the participant's camera, decoded back.

One small real database for the module: the paper's protocol cut to one
environment (E1), one set, no practice, the analytic robot policy, and
simulated participant S01's four trials (one per method) run through the
dry-run's runner (headless PyBullet, the trial loop, the real storage);
S02 runs one trial only, so it has nothing to compare with. The videos
are decoded (Pillow for GIF, imageio for MP4) and their pixels checked:
the task's colours, the two arrows at the gripper, the red object on the
place at the end, the frame count against the samples' duration.
"""

from __future__ import annotations

import math
import sqlite3
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from ngsc import STUDY_ENVIRONMENTS
from study.cli import app
from study.config.protocol import load_protocol
from study.record import database as storage
from study.runtime.dryrun import make_simulated_runner
from study.runtime.session import init_study, run_participant
from study.sim.camera import Camera, project
from study.sim.ik import DEFAULT_FRAME
from study.sim.replay import (
    EXECUTED_RGB,
    USER_RGB,
    ReplayConfig,
    ReplayRenderer,
    TrialReplay,
    frame_count,
    frame_times,
    object_events,
)
from tests.study.conftest import mutate

cli = CliRunner()

#: the scene's colours as the software renderer shades them, and the overlay's, as tests
RGB = tuple[int, int, int]


def near(pixels: np.ndarray, rgb: RGB, tolerance: float) -> np.ndarray:
    """Where ``pixels`` (..., 3) are within ``tolerance`` (Euclidean, 0-255) of ``rgb``."""
    return np.linalg.norm(pixels.astype(float) - np.array(rgb, dtype=float), axis=-1) <= tolerance


def red(p: np.ndarray) -> np.ndarray:
    r, g, b = (p[..., i].astype(int) for i in range(3))
    return (r > 120) & (g < 60) & (b < 60)


def blue(p: np.ndarray) -> np.ndarray:
    r, g, b = (p[..., i].astype(int) for i in range(3))
    return (b > 120) & (r < 60) & (g < 110)


def green(p: np.ndarray) -> np.ndarray:
    r, g, b = (p[..., i].astype(int) for i in range(3))
    return (g > 90) & (r < 60) & (b < 60)


@dataclass(frozen=True)
class StudyDb:
    path: Path
    #: S01's completed trial of each method: its id
    trial_of: dict[str, int]
    #: S02's one completed trial, and one of its planned ones
    lone: int
    planned: int

    def samples(self, trial_id: int) -> np.ndarray:
        """(t_s, x_m, y_m) of the trial's samples in step order."""
        with sqlite3.connect(self.path) as conn:
            rows = conn.execute(
                "SELECT t_s, x_m, y_m FROM samples WHERE trial_id = ? ORDER BY step", (trial_id,)
            ).fetchall()
        return np.array(rows, dtype=float)

    def duration_s(self, trial_id: int) -> float:
        t = self.samples(trial_id)[:, 0]
        return float(t[-1] - t[0])


@pytest.fixture(scope="session")
def study_db(tmp_path_factory: pytest.TempPathFactory, paper_text: str) -> StudyDb:
    folder = tmp_path_factory.mktemp("replay")
    text = mutate(paper_text, 'environments = ["E1", "E2", "E3", "E4"]', 'environments = ["E1"]')
    text = mutate(text, "participants = 16", "participants = 4")
    text = mutate(text, "sets = 3", "sets = 1")
    text = mutate(text, "trials_per_method = 1", "trials_per_method = 0")
    text = mutate(text, 'robot_policy = "network"', 'robot_policy = "analytic"')
    protocol = folder / "protocol.toml"
    protocol.write_text(text, encoding="utf-8")
    pf = load_protocol(protocol)
    db = folder / "study.db"
    init_study(db, pf, simulated=True)
    for code, max_trials in (("S01", None), ("S02", 1)):
        runner = make_simulated_runner(pf, code)
        runner.open()
        try:
            run_participant(db, code, runner, pf, max_trials=max_trials)
        finally:
            runner.close()
    with sqlite3.connect(db) as conn:
        rows = conn.execute(
            "SELECT t.id, p.code, t.method, t.status FROM trials t"
            " JOIN participants p ON p.id = t.participant_id ORDER BY t.id"
        ).fetchall()
    s01 = {method: i for i, code, method, status in rows if code == "S01" and status == "completed"}
    s02 = [(i, status) for i, code, _, status in rows if code == "S02"]
    assert sorted(s01) == ["DC", "LB", "NG", "OA"]
    assert [status for _, status in s02] == ["completed", "planned", "planned", "planned"]
    return StudyDb(db, s01, s02[0][0], s02[1][0])


def invoke(*args: str) -> tuple[int, str, str]:
    result = cli.invoke(app, ["replay", *args], env={"STUDY_DB": None})
    return result.exit_code, result.stdout, result.stderr


def gif_frames(path: Path) -> list[np.ndarray]:
    with Image.open(path) as gif:
        frames = []
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")))
    return frames


def gripper_px(db: StudyDb, trial_id: int, t_s: float, width: int, height: int) -> np.ndarray:
    """Where the gripper's grasp point was at trial time ``t_s`` in a panel of that size."""
    s = db.samples(trial_id)
    i = max(int(np.searchsorted(s[:, 0], t_s + 1e-9, side="right")) - 1, 0)
    f = DEFAULT_FRAME
    world = (*f.to_world(s[i, 1], s[i, 2]), f.gripper_height_m)
    return project(Camera(), [world], width, height)[0, :2]


def place_px(width: int, height: int) -> np.ndarray:
    place = STUDY_ENVIRONMENTS["E1"].place
    world = (*DEFAULT_FRAME.to_world(place.x_m, place.y_m), 0.0)
    return project(Camera(), [world], width, height)[0, :2]


def window(frame: np.ndarray, centre: np.ndarray, half_px: int) -> np.ndarray:
    u, v = (round(float(c)) for c in centre)
    return frame[max(v - half_px, 0) : v + half_px, max(u - half_px, 0) : u + half_px]


def moving_frame(db: StudyDb, trial_id: int, fps: float) -> int:
    """A frame in the first half of the trial where both commands are at least 3 cm/s."""
    with sqlite3.connect(db.path) as conn:
        rows = np.array(
            conn.execute(
                "SELECT t_s, user_vx, user_vy, cmd_vx, cmd_vy FROM samples WHERE trial_id = ?"
                " ORDER BY step",
                (trial_id,),
            ).fetchall()
        )
    times = frame_times(db.duration_s(trial_id), fps)
    for k, t in enumerate(times[: len(times) // 2]):
        i = max(int(np.searchsorted(rows[:, 0], t + 1e-9, side="right")) - 1, 0)
        if min(np.hypot(*rows[i, 1:3]), np.hypot(*rows[i, 3:5])) > 0.03:
            return k
    raise AssertionError("no frame with both commands moving")


# --- the time line ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("duration_s", "fps", "frames"),
    [(2.0, 15, 30), (2.01, 15, 31), (0.0, 15, 1), (543 / 30, 15, 272), (0.05, 4, 1)],
)
def test_a_replay_has_ceil_duration_times_fps_frames_the_last_at_the_end(
    duration_s: float, fps: float, frames: int
) -> None:
    assert frame_count(duration_s, fps) == frames
    times = frame_times(duration_s, fps)
    assert len(times) == frames
    assert times[-1] == duration_s  # the last frame is the trial's end (the only one, if one)
    np.testing.assert_allclose(times[:-1], np.arange(frames - 1) / fps)


def test_events_without_detail_grasp_the_target_and_release_what_is_held() -> None:
    t = np.array([0.0, 0.5, 1.0, 1.5])
    pose = np.array([[0.1, 0.1, 0], [0.2, 0.2, 0], [0.3, 0.3, 0], [0.4, 0.4, 0]], dtype=float)
    events = object_events(
        [
            (1.5, "release", ""),
            (0.5, "grasp", ""),
            (0.7, "note", "trigger with no object within 2 cm"),
            (0.0, "first_input", ""),
        ],
        t,
        pose,
        target_index=1,
    )
    assert [(e.kind, e.object_index, e.x_m, e.y_m) for e in events] == [
        ("grasp", 1, 0.2, 0.2),
        ("release", 1, 0.4, 0.4),
    ]
    stored = object_events(
        [
            (0.5, "grasp", '{"object": 0, "target": false}'),
            (1.2, "release", '{"object": 0, "x_m": 0.33, "y_m": 0.34}'),
        ],
        t,
        pose,
        target_index=1,
    )
    assert [(e.kind, e.object_index, e.x_m, e.y_m) for e in stored] == [
        ("grasp", 0, 0.2, 0.2),
        ("release", 0, 0.33, 0.34),
    ]


def test_the_see_through_arm_mixes_the_hidden_and_the_solid_render() -> None:
    """One frame three ways: see-through = hidden + (1 - (1 - a)^2) (solid - hidden), to 1."""
    env = STUDY_ENVIRONMENTS["E1"]
    trial = TrialReplay(
        "check",
        env,
        t_s=np.array([0.0]),
        pose=np.array([[0.25, 0.30, 1.2]]),
        user_command=np.zeros((1, 3)),
        executed_command=np.zeros((1, 3)),
    )

    def frame(arm: str, opacity: float) -> np.ndarray:
        config = ReplayConfig(
            width_px=160, height_px=120, camera=Camera(arm_opacity=opacity), arm=arm
        )
        with ReplayRenderer([trial], config) as renderer:
            (only,) = list(renderer.frames())
        return only.astype(int)

    hidden, ghost, solid = frame("hidden", 0.1), frame("see-through", 0.1), frame("hidden", 1.0)
    arm = np.abs(solid - hidden).sum(axis=2) > 30
    assert arm.mean() > 0.05  # the arm covers part of the view
    weight = 1 - 0.9**2
    expected = hidden + weight * (solid - hidden)
    assert np.abs(ghost - expected).max() <= 1.0
    assert np.abs(ghost - hidden)[arm].mean() > 5  # the ghost shows


# --- the command --------------------------------------------------------------------------


def test_a_gif_replay_shows_the_scene_the_arrows_and_ends_on_the_place(
    study_db: StudyDb, tmp_path: Path
) -> None:
    trial, fps, w, h = study_db.trial_of["NG"], 5.0, 320, 240
    out = tmp_path / "trial.gif"
    code, stdout, stderr = invoke(
        "--db",
        str(study_db.path),
        "--trial",
        str(trial),
        "--out",
        str(out),
        "--fps",
        str(fps),
        "--size",
        f"{w}x{h}",
    )
    assert code == 0, stderr
    frames = gif_frames(out)
    duration = study_db.duration_s(trial)
    assert duration > 5.0  # a real trial, not a single step
    assert len(frames) == math.ceil(duration * fps - 1e-9) == frame_count(duration, fps)
    assert f"{len(frames)} frames at 5 fps" in stdout
    assert all(f.shape == (h, w, 3) for f in frames)
    with Image.open(out) as gif:
        assert gif.info["duration"] == 200  # 1/5 s
    first = frames[0]
    assert red(first).sum() > 20 and blue(first).sum() > 200 and green(first).sum() > 50
    # the arrows start at the gripper, where the samples put it then
    k = moving_frame(study_db, trial, fps)
    t = frame_times(duration, fps)[k]
    around = window(frames[k], gripper_px(study_db, trial, t, w, h), 40)
    assert near(around, USER_RGB, 10).sum() > 15
    assert near(around, EXECUTED_RGB, 10).sum() > 15
    # the last frame: the red object stands on the green place, the arrows' colours in the
    # legend only (the trial ended with the release)
    last = frames[-1]
    assert red(window(last, place_px(w, h), 20)).sum() > 20
    assert not red(window(first, place_px(w, h), 20)).any()
    # frames differ from one another (a GIF writer merges equal ones): the clock runs
    assert not np.array_equal(frames[0], frames[1])


def test_an_mp4_replay_decodes_to_its_frames(study_db: StudyDb, tmp_path: Path) -> None:
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    trial, fps, w, h = study_db.trial_of["DC"], 4.0, 320, 240
    out = tmp_path / "trial.mp4"
    code, _, stderr = invoke(
        "--db",
        str(study_db.path),
        "--trial",
        str(trial),
        "--out",
        str(out),
        "--fps",
        str(fps),
        "--size",
        f"{w}x{h}",
    )
    assert code == 0, stderr
    reader = imageio.get_reader(out, format="FFMPEG")
    try:
        assert reader.get_meta_data()["fps"] == fps
        frames = [np.asarray(f) for f in reader]
    finally:
        reader.close()
    assert len(frames) == frame_count(study_db.duration_s(trial), fps)
    assert frames[0].shape == (h, w, 3)
    first = frames[0]
    assert red(first).sum() > 20 and blue(first).sum() > 200 and green(first).sum() > 50
    k = moving_frame(study_db, trial, fps)
    t = frame_times(study_db.duration_s(trial), fps)[k]
    around = window(frames[k], gripper_px(study_db, trial, t, w, h), 40)
    # H.264 blurs colour over 2 x 2 pixels: the arrows' colours within a wider tolerance
    assert near(around, EXECUTED_RGB, 70).sum() > 10  # DC: the executed arrow on top
    assert near(around, USER_RGB, 70).sum() > 3  # and the user's rim around it


def test_compare_puts_one_panel_per_method_side_by_side(study_db: StudyDb, tmp_path: Path) -> None:
    fps, w, h = 2.0, 160, 120
    out = tmp_path / "compare.gif"
    code, stdout, stderr = invoke(
        "--db",
        str(study_db.path),
        "--trial",
        str(study_db.trial_of["LB"]),
        "--compare",
        "--out",
        str(out),
        "--fps",
        str(fps),
        "--size",
        f"{w}x{h}",
    )
    assert code == 0, stderr
    order = ["DC", "NG", "LB", "OA"]  # the protocol's method order
    assert ", ".join(f"{m} trial {study_db.trial_of[m]}" for m in order) in stdout
    frames = gif_frames(out)
    durations = [study_db.duration_s(study_db.trial_of[m]) for m in order]
    assert len(frames) == frame_count(max(durations), fps)
    assert frames[0].shape == (h, 4 * w, 3)
    for j in range(4):  # every panel shows the scene
        panel = frames[0][:, j * w : (j + 1) * w]
        assert blue(panel).sum() > 50 and green(panel).sum() > 10 and red(panel).sum() > 5
    # the shortest trial holds its last frame once it has ended
    shortest = int(np.argmin(durations))
    times = frame_times(max(durations), fps)
    held = int(np.argmax(times > durations[shortest] + 1e-9))  # the first frame after its end
    assert held < len(frames) - 1
    panel = slice(shortest * w, (shortest + 1) * w)
    assert np.array_equal(frames[held][:, panel], frames[-1][:, panel])
    assert not np.array_equal(frames[held - 2][:, panel], frames[-1][:, panel])
    longest = int(np.argmax(durations))
    panel = slice(longest * w, (longest + 1) * w)
    assert not np.array_equal(frames[-2][:, panel], frames[-1][:, panel])


# --- errors: one line, exit 2 ---------------------------------------------------------------


def one_error(code: int, stdout: str, stderr: str, expected: int = 2) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert code == expected and len(lines) == 1, (code, stdout, stderr)
    assert lines[0].startswith("error: ") and "Traceback" not in stdout + stderr
    return lines[0]


def test_an_unknown_trial_id_is_bad_input(study_db: StudyDb, tmp_path: Path) -> None:
    out = tmp_path / "x.gif"
    line = one_error(*invoke("--db", str(study_db.path), "--trial", "999", "--out", str(out)))
    assert "no trial 999" in line and "from 1 to 16" in line
    line = one_error(
        *invoke("--db", str(study_db.path), "--trial", str(study_db.planned), "--out", str(out))
    )
    assert "planned and has no samples" in line
    assert not out.exists()


def test_a_database_without_the_study_is_bad_input(tmp_path: Path) -> None:
    out = tmp_path / "x.gif"
    empty = tmp_path / "schema_only.db"
    storage.create_schema(storage.make_engine(empty))  # the tables, no study in them
    line = one_error(*invoke("--db", str(empty), "--trial", "1", "--out", str(out)))
    assert "holds no study" in line
    line = one_error(*invoke("--db", str(tmp_path / "none.db"), "--trial", "1", "--out", str(out)))
    assert "no study database" in line
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE notes (text TEXT)")
    line = one_error(*invoke("--db", str(other), "--trial", "1", "--out", str(out)))
    assert "not a study database" in line


@pytest.mark.parametrize("name", ["trial.avi", "trial", "trial.gif.txt"])
def test_an_out_that_is_not_gif_or_mp4_is_bad_input(
    study_db: StudyDb, tmp_path: Path, name: str
) -> None:
    out = tmp_path / name
    line = one_error(*invoke("--db", str(study_db.path), "--trial", "1", "--out", str(out)))
    assert "give a .gif or an .mp4 file" in line
    assert not out.exists()


def test_bad_sizes_and_rates_are_bad_input(study_db: StudyDb, tmp_path: Path) -> None:
    base = ["--db", str(study_db.path), "--trial", "1", "--out", str(tmp_path / "x.gif")]
    assert "even number" in one_error(*invoke(*base, "--size", "321x240"))
    assert "WIDTHxHEIGHT" in one_error(*invoke(*base, "--size", "big"))
    assert "at most 50" in one_error(*invoke(*base, "--fps", "60"))
    one_error(*invoke(*base, "--fps", "0"))


def test_compare_without_another_method_is_bad_input(study_db: StudyDb, tmp_path: Path) -> None:
    line = one_error(
        *invoke(
            "--db",
            str(study_db.path),
            "--trial",
            str(study_db.lone),
            "--compare",
            "--out",
            str(tmp_path / "x.gif"),
        )
    )
    assert "S02 has no completed trial of another method in E1" in line


def test_an_mp4_without_imageio_says_what_to_install(
    study_db: StudyDb, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "imageio", None)  # import imageio raises ImportError
    monkeypatch.setitem(sys.modules, "imageio.v2", None)
    out = tmp_path / "x.mp4"
    line = one_error(
        *invoke("--db", str(study_db.path), "--trial", "1", "--out", str(out)), expected=1
    )
    assert "pip install imageio imageio-ffmpeg" in line and "or write a .gif" in line
    assert not out.exists()
