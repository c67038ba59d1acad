"""The participant's window under Xvfb: the real PyBullet GUI shows the task, titled, quiet.

Each test runs a script in a subprocess with a real window on a virtual
screen and reads the window's pixels back (PIL's ImageGrab).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.study.conftest import virtual_display

pytestmark = [pytest.mark.gui, pytest.mark.slow]

SCREEN_PX = (1280, 1024)

SCRIPT = r"""
import json, sys, time
from pathlib import Path
import numpy as np
from PIL import ImageGrab
import ngsc
from study.devices.scripted import GoalSeeker, ScriptedDevice
from study.record.recorder import TrialRecorder
from study.sim.console import window_titles
from study.sim.scene import Scene, SceneConfig
from study.runtime.trial_loop import LoopConfig, run_trial

shot, display, log = sys.argv[1], sys.argv[2], Path(sys.argv[3])
env = ngsc.STUDY_ENVIRONMENTS["E1"]
# a headless scene first: the import's "pybullet build time" goes to the log too
Scene(SceneConfig(gui=False, log_path=log)).connect().disconnect()
config = SceneConfig(
    gui=True, window_width_px=1024, window_height_px=640,
    window_title="ngsc-study: a test study", log_path=log,
)
scene = Scene(config).connect()
scene.set_environment(env)
scene.show_text("caption", "Trial 5 of 48    Mode B", line=0)
rec = TrialRecorder(None, 1)
steps = []
out = run_trial(scene, ScriptedDevice(GoalSeeker()), ngsc.make_controller("NG"), env, rec,
                LoopConfig(rules=ngsc.TaskRules(timeout_s=0.5), realtime=False),
                on_step=steps.append)
time.sleep(1.0)  # let the window draw its last frame
ImageGrab.grab(xdisplay=display).save(shot)
titles = sorted(window_titles().values())
scene.disconnect()
print(json.dumps({"steps": len(steps), "titles": titles, "titled": scene.window_titled}))
"""

#: the arm over the red object, drawn as the protocol says and opaque, and the robot away
SEE_THROUGH_SCRIPT = r"""
import sys, time
from PIL import ImageGrab
import ngsc
from study.sim.camera import Camera
from study.sim.scene import Scene, SceneConfig

out, display, x, y = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
env = ngsc.STUDY_ENVIRONMENTS["E1"]
scene = Scene(SceneConfig(gui=True, window_width_px=1024, window_height_px=640)).connect()
scene.set_environment(env)

def shot(name):
    for _ in range(10):
        scene.keyboard_events()
        time.sleep(0.05)
    ImageGrab.grab(xdisplay=display).save(f"{out}_{name}.png")

scene.move_gripper(x, y, env.start.yaw_rad)
shot("protocol")
scene.set_camera(Camera(arm_opacity=1.0))
shot("opaque")
scene.move_robot_away(True)
shot("away")
scene.disconnect()
"""

TEXT_SCRIPT = r"""
import json, sys, time
from PIL import ImageGrab
import ngsc
from study.sim.scene import Scene, SceneConfig

shot, display = sys.argv[1], sys.argv[2]
scene = Scene(SceneConfig(gui=True, window_width_px=800, window_height_px=600)).connect()
scene.set_environment(ngsc.STUDY_ENVIRONMENTS["E2"])
magenta = (1.0, 0.0, 1.0)
scene.show_text("caption", "Practice 4 of 4    Mode D", line=0, rgb=magenta)
scene.show_text(
    "message",
    "Paused. Press the pause button (button 2 on the joystick) to continue the trial.",
    line=2, rgb=magenta,
)
scene.show_text(
    "hint", "Experimenter: press X in this window to abort the trial.", line=3, rgb=magenta,
    size=1.2,
)
for _ in range(20):
    scene.keyboard_events()
    time.sleep(0.05)
ImageGrab.grab(xdisplay=display).save(shot)
rows = [[r.text, r.u_px, r.v_px, r.width_px, r.ascent_px] for r in scene.text_rows()]
print(json.dumps({"size": scene.window_size_px(), "rows": rows}))
scene.disconnect()
"""


@pytest.fixture
def display():
    with virtual_display(SCREEN_PX[0], SCREEN_PX[1], first=99) as disp:
        yield disp


def _run(script: str, display: str, *args: str) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(
        [sys.executable, "-c", script, *args],
        env={**os.environ, "DISPLAY": display},
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return res


def _window(path: Path, width: int, height: int) -> np.ndarray:
    """The window's pixels (it sits at the screen's top-left corner; Xvfb has no window manager)."""
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))[:height, :width]


def _colour_mask(img: np.ndarray, channel: int) -> np.ndarray:
    """Pixels where one channel clearly dominates (lit or shaded faces of a saturated colour)."""
    rgb = img.astype(int)
    others = np.delete(rgb, channel, axis=-1)
    return (rgb[..., channel] > 90) & np.all(rgb[..., channel : channel + 1] - others > 60, axis=-1)


#: what PyBullet prints on the console (import, window start and end)
PYBULLET_LINES = ("pybullet build time", "argv[0]", "GL_VENDOR", "ven = ", "Thread", "semaphore")


def test_window_shows_the_cylinders_has_the_studys_title_and_a_quiet_console(
    display: str, tmp_path: Path
) -> None:
    shot = Path(os.environ.get("STUDY_GUI_SCREENSHOT", tmp_path / "participant_view.png"))
    log = tmp_path / "pybullet.log"
    res = _run(SCRIPT, display, str(shot), display, str(log))
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["steps"] == 15  # 0.5 s at 30 Hz
    img = _window(shot, 1024, 640)
    assert img.std() > 10, "blank frame"
    for name, channel in (("red", 0), ("green", 1), ("blue", 2)):
        mask = _colour_mask(img, channel)
        # lit and shaded, a cylinder covers a few hundred pixels at this size
        assert mask.sum() > 300, f"no {name} cylinder in the window ({mask.sum()} px)"
    # the study's name on the window (X11: Xvfb is one)
    assert report["titled"] and report["titles"] == ["ngsc-study: a test study"]
    # nothing of PyBullet's on the terminal: stdout is the script's one line, stderr empty
    assert res.stdout.strip().splitlines() == [json.dumps(report)]
    assert res.stderr == ""
    text = log.read_text()
    for line in PYBULLET_LINES:
        assert line in text, f"{line!r} not in the log"


def test_the_red_object_shows_through_the_arm(display: str, tmp_path: Path) -> None:
    """Where an opaque arm hides the red object, the see-through arm shows it (the real window)."""
    import ngsc
    from study.sim.camera import Camera
    from study.sim.scene import Scene, SceneConfig
    from study.sim.visibility import measure_visibility

    # the grid position where an opaque arm hides most of the red object, by the mask measure
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    config = SceneConfig(camera=Camera(arm_opacity=1.0), window_width_px=1024, window_height_px=640)
    with Scene(config) as scene:
        r = measure_visibility(scene, env)
    shares = r.objects["target"].shares
    x, y = r.positions[int(np.argmin(shares))]
    assert min(shares) < 0.2
    _run(SEE_THROUGH_SCRIPT, display, str(tmp_path / "view"), display, str(x), str(y))
    red = {
        name: int(_colour_mask(_window(tmp_path / f"view_{name}.png", 1024, 640), 0).sum())
        for name in ("protocol", "opaque", "away")
    }
    assert red["away"] > 300, red
    assert red["opaque"] < 0.5 * red["away"], red  # the arm does hide it when opaque
    assert red["protocol"] >= 0.5 * red["away"], red  # and it shows through at the protocol's


def _bands(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of image rows holding masked pixels: (first, last) row of each."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(rows) > 1)
    starts = np.r_[rows[0], rows[breaks + 1]]
    ends = np.r_[rows[breaks], rows[-1]]
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def test_pause_text_fits_an_800_by_600_window(display: str, tmp_path: Path) -> None:
    shot = tmp_path / "text.png"
    res = _run(TEXT_SCRIPT, display, str(shot), display)
    report = json.loads(next(ln for ln in res.stdout.splitlines() if ln.startswith("{")))
    assert report["size"] == [800, 600]
    rows = report["rows"]
    assert len(rows) >= 3
    img = _window(shot, 800, 600).astype(int)
    magenta = (img[..., 0] > 150) & (img[..., 2] > 150) & (img[..., 1] < 90)
    ys, xs = np.nonzero(magenta)
    assert ys.size > 500, "no text in the window"
    # nothing touches the window's border: the text is not cut off
    assert xs.min() > 2 and xs.max() < 800 - 3 and ys.min() > 2 and ys.max() < 600 - 3
    bands = _bands(magenta)
    assert len(bands) == len(rows), (bands, rows)
    for (top, bottom), (text, u, v, width, ascent) in zip(bands, rows, strict=True):
        cols = np.flatnonzero(magenta[top : bottom + 1].any(axis=0))
        # the drawn row lies within its laid-out box and is most of it (not cut short)
        assert u - 3 <= cols.min() and cols.max() <= u + width + 3, text
        assert cols.max() - cols.min() >= 0.6 * width, text
        assert v - ascent - 4 <= top and bottom <= v + 4, text
