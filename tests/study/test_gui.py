"""The participant's window under Xvfb: the real PyBullet GUI shows the scene, not a blank frame."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.gui, pytest.mark.slow]

SCRIPT = r"""
import sys, time
import numpy as np
from PIL import ImageGrab
import ngsc
from study.devices.scripted import GoalSeeker, ScriptedDevice
from study.record.recorder import TrialRecorder
from study.sim.scene import Scene, SceneConfig
from study.runtime.trial_loop import LoopConfig, run_trial

env = ngsc.STUDY_ENVIRONMENTS["E1"]
scene = Scene(SceneConfig(gui=True, window_width_px=1024, window_height_px=640)).connect()
scene.set_environment(env)
scene.show_text("caption", "Trial 5 of 48    Mode B", line=0)
rec = TrialRecorder(None, 1)
steps = []
out = run_trial(scene, ScriptedDevice(GoalSeeker()), ngsc.make_controller("NG"), env, rec,
                LoopConfig(rules=ngsc.TaskRules(timeout_s=0.5), realtime=False),
                on_step=steps.append)
time.sleep(1.0)  # let the window draw its last frame
ImageGrab.grab(xdisplay=sys.argv[2]).save(sys.argv[1])
scene.disconnect()
print(len(steps))
"""


def _xvfb() -> str:
    path = shutil.which("Xvfb")
    if path is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("Xvfb is missing in CI: apt-get install -y xvfb")
        pytest.skip("Xvfb is not installed (apt-get install -y xvfb)")
    return path


@pytest.fixture
def display():
    xvfb = _xvfb()
    for n in range(99, 120):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            break
    disp = f":{n}"
    proc = subprocess.Popen(
        [xvfb, disp, "-screen", "0", "1024x640x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    for _ in range(100):
        if Path(f"/tmp/.X11-unix/X{n}").exists():
            break
        time.sleep(0.05)
    try:
        yield disp
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _colour_mask(img: np.ndarray, channel: int) -> np.ndarray:
    """Pixels where one channel clearly dominates (lit or shaded faces of a saturated colour)."""
    rgb = img.astype(int)
    others = np.delete(rgb, channel, axis=-1)
    return (rgb[..., channel] > 90) & np.all(rgb[..., channel : channel + 1] - others > 60, axis=-1)


def test_window_shows_red_blue_and_green_cylinders(display: str, tmp_path: Path) -> None:
    shot = Path(os.environ.get("STUDY_GUI_SCREENSHOT", tmp_path / "participant_view.png"))
    env = {**os.environ, "DISPLAY": display}
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(shot), display],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert int(res.stdout.strip().splitlines()[-1]) == 15  # 0.5 s at 30 Hz
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.std() > 10, "blank frame"
    for name, channel in (("red", 0), ("green", 1), ("blue", 2)):
        mask = _colour_mask(img, channel)
        # lit and shaded, a cylinder covers a few hundred pixels at this size
        assert mask.sum() > 100, f"no {name} cylinder in the window ({mask.sum()} px)"
