"""Replays of stored trials: the participant's view, frame by frame, with the commands drawn.

A replay rebuilds a trial's scene headless (`study.sim.scene.Scene`,
PyBullet DIRECT, the software renderer: no display needed) and puts it,
frame by frame, where the stored samples say it was: the arm at the
reached gripper pose of the sample (the same analytic IK the trial loop
uses, `Scene.move_gripper`), the grasped object under the gripper from its
grasp on, each released object where it was released (`ObjectEvent`,
from the trial's ``grasp`` and ``release`` events). The picture is the
participant's camera (`study.sim.camera.Camera`, the protocol's
``[display]``), and over it, with Pillow:

- two arrows from the gripper's grasp point, at its height: the **user's
  command** (`USER_RGB`, amber) and the **executed command** (`EXECUTED_RGB`,
  magenta; drawn on top, thinner, so where the two coincide, as under
  DC, the user's shows as a rim). Each is the planar part of its command,
  ``[vx, vy]`` in m/s, drawn as the displacement it gives in
  `ARROW_HORIZON_S` (2 s: the joystick's full 0.1 m/s is a 20 cm arrow,
  two fifths of the workspace; a typical 5 cm/s is 10 cm), projected into
  the image with the camera's own view and projection matrices
  (`study.sim.camera.project`). The yaw rate is not drawn;
- a legend naming the two colours (bottom left);
- the trial time, ``t = 3.47 s`` (top left; two decimals so no two frames
  are alike, which keeps a GIF writer from merging frames), and the panel's
  title (top right).

**The arm** (``ReplayConfig.arm``). The participant's window draws the
arm's links and hand see-through (``arm_opacity``, 0.1 by default; the
fingers opaque), which PyBullet's software renderer cannot: it draws a
link solid or, at opacity 0, not at all. ``"hidden"`` (the default) leaves
the links and hand out and draws the fingers: the task as the participant
saw it through the faint arm, in one render (some 25 ms at 480 x 360; the
solid arm, which fills much of the view, costs some 55 ms more).
``"see-through"`` renders each frame twice, the links hidden and
solid, and mixes the two per pixel with the weight ``1 - (1 -
arm_opacity)^2``: the window draws both faces of a see-through link, so
what lies behind one link keeps ``(1 - opacity)^2`` of its contrast there
(`study.sim.camera`; behind two or more links the window is darker than
the replay). A protocol's ``arm_opacity`` of 1 (an opaque arm) is drawn
solid, in one render, either way. A frame that shows the same sample and
object state as the frame before reuses its picture (the seconds before
the first input, a finished trial held in a comparison).

**Frames and time.** A trial's replay lasts its samples' time span, ``D
= t_last - t_first`` (the trial time of the first sample, 0, to the last,
the release or the timeout). At ``fps`` frames per second it has
`frame_count` ``= max(1, ceil(D * fps))`` frames (to within 1e-9 of a
frame, so that a duration of a whole number of frames by floating point
adds none). Frame ``k`` shows the trial at ``t_first + k / fps``, except
the last, which shows its end ``t_first + D`` (`frame_times`), so a replay
ends on the release (a replay of one frame shows only the end). Each
frame shows the latest sample at or before its time (a sample is the
state at the end of its control step) and every grasp and release up to
it. Played at ``fps``, the video lasts ``frame_count / fps`` seconds:
``D`` rounded up to a whole frame.

**Side by side** (`ReplayRenderer` given several trials): one panel per
trial, each ``width_px`` wide, left to right, on one timeline: the frames
are those of the longest trial, and a shorter one holds its last frame
(its time label says ``(ended)``).

**Files** (`write_replay`): the suffix chooses the format. ``.gif`` is
written with Pillow (which matplotlib brings): frames share one palette,
the colours of the first frame plus the overlay's own (`KEY_COLOURS`), so
the arrows, the text and the task's colours are exact in every frame. The
frames are held in memory until written, one byte a pixel (some 50 MB for
300 frames of 480 x 360). GIF stores frame delays in hundredths of a
second, so it plays at exactly ``fps`` only at 10, 20, 25 or 50 fps (15
fps is stored as 7/100 s, 14.3 fps), and at most `MAX_GIF_FPS`. ``.mp4``
(H.264, yuv420p) needs the optional imageio and imageio-ffmpeg (``pip
install imageio imageio-ffmpeg``); without them `check_video_output`
raises `ngsc.errors.DependencyNotInstalled` before anything is rendered.
Either file is written beside its path first and moved in place when
complete, so an interrupted replay leaves no partial file.

Example::

    from study.sim.replay import ReplayConfig, TrialReplay, write_replay

    trial = TrialReplay(title="NG", environment=env, t_s=t, pose=pose,
                        user_command=user, executed_command=cmd, events=events)
    write_replay([trial], "trial.gif", ReplayConfig(fps=15, width_px=480, height_px=360))
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

from ngsc.errors import DependencyNotInstalled, InvalidParameterError, InvalidStateError
from ngsc.geometry import Environment
from ngsc.types import FloatArray
from study.errors import OutputPathError
from study.sim.camera import Camera, project
from study.sim.ik import DEFAULT_FRAME, TableFrame
from study.sim.scene import Scene, SceneConfig

#: the arrows show the displacement their command gives in this long (s)
ARROW_HORIZON_S = 2.0
#: the user's command (amber)
USER_RGB = (255, 190, 0)
#: the executed command (magenta)
EXECUTED_RGB = (235, 0, 235)
#: the arrows' outline, so they stand out on the pale mat and the dark table alike
OUTLINE_RGB = (15, 15, 15)
#: the text and the boxes behind it
TEXT_RGB = (255, 255, 255)
BOX_RGB = (40, 40, 40)
#: the colours a GIF's palette always holds exactly (module docstring)
KEY_COLOURS: tuple[tuple[int, int, int], ...] = (
    USER_RGB,
    EXECUTED_RGB,
    OUTLINE_RGB,
    TEXT_RGB,
    BOX_RGB,
)
#: how the arm's links and hand are drawn (module docstring)
ARM_MODES = ("hidden", "see-through")
#: the file formats, by suffix
VIDEO_SUFFIXES = (".gif", ".mp4")
DEFAULT_FPS = 15.0
MAX_FPS = 60.0
#: GIF delays are hundredths of a second, and viewers slow down delays under 2/100 s
MAX_GIF_FPS = 50.0
DEFAULT_WIDTH_PX = 480
DEFAULT_HEIGHT_PX = 360
MIN_SIZE_PX = 64
MAX_SIZE_PX = 3840
#: a frame's time within this of a sample's or an event's counts as at or after it (s)
_TIME_TOLERANCE_S = 1e-9
#: the weight of the solid render for a link drawn at ``opacity`` (module docstring)
_MIX_POWER = 2
_MP4_INSTALL = "pip install imageio imageio-ffmpeg"


# --- what a replay shows ---------------------------------------------------------------


@dataclass(frozen=True)
class ObjectEvent:
    """A grasp or a release of a stored trial: when (trial time, s), which object, where (m).

    Where: the gripper's position then (table frame), which is where a
    grasped object is taken from and a released one put down.
    """

    t_s: float
    kind: Literal["grasp", "release"]
    object_index: int
    x_m: float
    y_m: float


def _array(name: str, value: Any, columns: int | None) -> FloatArray:
    a = np.asarray(value, dtype=float)
    shape = "(n,)" if columns is None else f"(n, {columns})"
    if a.ndim != (1 if columns is None else 2) or (columns is not None and a.shape[1] != columns):
        raise InvalidStateError(f"{name} must have shape {shape}, got {a.shape}")
    if not bool(np.all(np.isfinite(a))):
        raise InvalidStateError(f"{name} must be finite")
    return a


@dataclass(frozen=True)
class TrialReplay:
    """One stored attempt as a replay draws it: its samples' times, poses and commands.

    ``t_s`` (n,) the samples' trial times (non-decreasing); ``pose`` (n, 3)
    the reached gripper pose ``[x_m, y_m, yaw_rad]`` (table frame);
    ``user_command`` and ``executed_command`` (n, 3) ``[vx, vy, wz]`` (m/s,
    rad/s); ``events`` the grasps and releases in time order; ``title``
    the panel's label.
    """

    title: str
    environment: Environment
    t_s: FloatArray
    pose: FloatArray
    user_command: FloatArray
    executed_command: FloatArray
    events: tuple[ObjectEvent, ...] = ()

    def __post_init__(self) -> None:
        t = _array("t_s", self.t_s, None)
        n = len(t)
        if n == 0:
            raise InvalidStateError("a replay needs at least one sample")
        if bool(np.any(np.diff(t) < 0)):
            raise InvalidStateError("t_s must be non-decreasing (samples in step order)")
        object.__setattr__(self, "t_s", t)
        for name in ("pose", "user_command", "executed_command"):
            a = _array(name, getattr(self, name), 3)
            if len(a) != n:
                raise InvalidStateError(f"{name} has {len(a)} rows for {n} samples")
            object.__setattr__(self, name, a)
        events = tuple(self.events)
        if any(b.t_s < a.t_s for a, b in itertools.pairwise(events)):
            raise InvalidStateError("events must be in time order")
        n_objects = len(self.environment.objects)
        for e in events:
            if not 0 <= e.object_index < n_objects:
                raise InvalidStateError(
                    f"{e.kind} at {e.t_s:g} s names object {e.object_index}; the environment"
                    f" has {n_objects}"
                )
        object.__setattr__(self, "events", events)

    @property
    def start_s(self) -> float:
        return float(self.t_s[0])

    @property
    def duration_s(self) -> float:
        """The samples' time span ``t_last - t_first`` (s): what the replay lasts."""
        return float(self.t_s[-1] - self.t_s[0])

    def sample_at(self, t_s: float) -> int:
        """The index of the latest sample at or before trial time ``t_s`` (the first if none)."""
        i = int(np.searchsorted(self.t_s, t_s + _TIME_TOLERANCE_S, side="right")) - 1
        return max(i, 0)


def object_events(
    records: Iterable[tuple[float, str, str | None]],
    t_s: FloatArray,
    pose: FloatArray,
    target_index: int,
) -> tuple[ObjectEvent, ...]:
    """The grasps and releases among a trial's stored events ``(t_s, kind, detail)``.

    The trial loop's detail is JSON naming the object (and, for a release,
    where: ``x_m``, ``y_m``); the position otherwise is the gripper's at the
    latest sample at or before the event (``t_s``, ``pose``: the samples).
    An event without the object (the synthetic runner stores none) means the
    target for a grasp and the object held for a release. Other kinds are
    left out; a release with nothing held is ignored.
    """
    times = np.asarray(t_s, dtype=float)
    out: list[ObjectEvent] = []
    held: int | None = None
    for t, kind, detail in sorted(records, key=lambda r: r[0]):
        if kind not in ("grasp", "release"):
            continue
        info = _detail(detail)
        i = max(int(np.searchsorted(times, t + _TIME_TOLERANCE_S, side="right")) - 1, 0)
        x, y = float(pose[i][0]), float(pose[i][1])
        if kind == "grasp":
            index = info.get("object", target_index)
            held = int(index)
            out.append(ObjectEvent(float(t), "grasp", held, x, y))
            continue
        index = info.get("object", held)
        if index is None:
            continue
        x = float(info.get("x_m", x))
        y = float(info.get("y_m", y))
        out.append(ObjectEvent(float(t), "release", int(index), x, y))
        held = None
    return tuple(out)


def _detail(text: str | None) -> dict[str, Any]:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}


# --- frames and time -------------------------------------------------------------------


def frame_count(duration_s: float, fps: float) -> int:
    """How many frames a replay of ``duration_s`` has at ``fps``: ``max(1, ceil(D * fps))``.

    To within 1e-9 of a frame (module docstring).
    """
    return max(1, math.ceil(duration_s * fps - 1e-9))


def frame_times(duration_s: float, fps: float) -> FloatArray:
    """Each frame's time since the replay's start (s): ``k / fps``, the last one ``duration_s``."""
    n = frame_count(duration_s, fps)
    times = np.arange(n, dtype=float) / fps
    times[-1] = duration_s
    return times


@dataclass(frozen=True)
class ReplayConfig:
    """How a replay is drawn: its rate, one panel's size, the camera, the table frame.

    Sizes are even (H.264's yuv420p needs even sizes; GIFs keep the same rule).
    """

    fps: float = DEFAULT_FPS
    width_px: int = DEFAULT_WIDTH_PX
    height_px: int = DEFAULT_HEIGHT_PX
    camera: Camera = field(default_factory=Camera)
    frame: TableFrame = DEFAULT_FRAME
    #: ``"hidden"`` or ``"see-through"`` (module docstring)
    arm: str = "hidden"
    #: where PyBullet's console output goes (its start-up line): nowhere by default
    log_path: Path | None = Path(os.devnull)

    def __post_init__(self) -> None:
        if self.arm not in ARM_MODES:
            raise InvalidParameterError(
                f"arm must be one of {', '.join(ARM_MODES)}, got {self.arm!r}"
            )
        if not (isinstance(self.fps, int | float) and 0 < self.fps <= MAX_FPS):
            raise InvalidParameterError(f"fps must be in (0, {MAX_FPS:g}], got {self.fps!r}")
        for name in ("width_px", "height_px"):
            px = getattr(self, name)
            if not (isinstance(px, int) and MIN_SIZE_PX <= px <= MAX_SIZE_PX and px % 2 == 0):
                raise InvalidParameterError(
                    f"{name} must be an even number of pixels from {MIN_SIZE_PX} to"
                    f" {MAX_SIZE_PX}, got {px!r}"
                )


# --- drawing ---------------------------------------------------------------------------


def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size_px)
    except (OSError, TypeError, ValueError):  # a Pillow without FreeType: its bitmap font
        return ImageFont.load_default()


@dataclass(frozen=True)
class _Style:
    """Sizes of the overlay for one panel height (px)."""

    line_px: int
    outline_px: int
    font: ImageFont.FreeTypeFont | ImageFont.ImageFont
    pad_px: int

    @classmethod
    def for_height(cls, height_px: int) -> _Style:
        line = max(3, round(height_px / 90))
        return cls(
            line_px=line,
            outline_px=max(1, line // 2),
            font=_font(max(10, round(height_px / 24))),
            pad_px=max(3, round(height_px / 90)),
        )


def _grown(triangle: FloatArray, by_px: float) -> list[tuple[float, float]]:
    """``triangle`` (3, 2) with every side moved ``by_px`` outward (inward if negative)."""
    a, b, c = triangle
    sides = np.array([np.hypot(*(b - c)), np.hypot(*(c - a)), np.hypot(*(a - b))])
    centre = (sides[:, None] * triangle).sum(axis=0) / sides.sum()  # the incentre
    s = 0.5 * sides.sum()
    inradius = math.sqrt(max(s * (s - sides[0]) * (s - sides[1]) * (s - sides[2]), 0.0)) / s
    scale = max(inradius + by_px, 0.0) / inradius if inradius > 0 else 1.0
    return [(float(x), float(y)) for x, y in centre + scale * (triangle - centre)]


def _arrow(
    draw: ImageDraw.ImageDraw,
    start: FloatArray,
    end: FloatArray,
    rgb: tuple[int, int, int],
    style: _Style,
    rim_px: int = 0,
) -> None:
    """An outlined arrow from ``start`` to ``end`` (pixels); nothing if shorter than 2 px.

    ``rim_px`` widens it on every side (the user's arrow, under the executed one).
    Drawn here from a line and a triangle: Pillow has no arrows, and
    matplotlib's would cost a figure per frame.
    """
    d = end - start
    length = float(np.hypot(*d))
    if length < 2.0:
        return
    u = d / length
    n = np.array([-u[1], u[0]])
    head = min(0.5 * length, 3.0 * style.line_px + 4.0)
    base = end - u * head
    tip = np.array([end, base + n * head * 0.6, base - n * head * 0.6])
    shaft = [(float(start[0]), float(start[1])), (float(base[0]), float(base[1]))]
    width = style.line_px + 2 * rim_px
    edge = style.outline_px
    draw.line(shaft, fill=OUTLINE_RGB, width=width + 2 * edge)
    draw.polygon(_grown(tip, rim_px + edge), fill=OUTLINE_RGB)
    draw.line(shaft, fill=rgb, width=width)
    draw.polygon(_grown(tip, rim_px), fill=rgb)


def _text_box(
    draw: ImageDraw.ImageDraw, xy: tuple[float, float], text: str, style: _Style, anchor: str
) -> None:
    """``text`` on a dark box; ``anchor`` "la" puts its top-left at ``xy``, "ra" its top-right."""
    left, top, right, bottom = draw.textbbox(xy, text, font=style.font, anchor=anchor)
    p = style.pad_px
    draw.rectangle((left - p, top - p, right + p, bottom + p), fill=BOX_RGB)
    draw.text(xy, text, fill=TEXT_RGB, font=style.font, anchor=anchor)


def _fit(draw: ImageDraw.ImageDraw, text: str, style: _Style, max_width_px: float) -> str:
    """``text`` shortened with "..." to fit ``max_width_px``."""
    if draw.textlength(text, font=style.font) <= max_width_px:
        return text
    while text and draw.textlength(text + "...", font=style.font) > max_width_px:
        text = text[:-1]
    return text.rstrip() + "..."


def _legend(draw: ImageDraw.ImageDraw, height_px: int, style: _Style) -> None:
    """The two arrows' colours and names, bottom left."""
    p = style.pad_px
    rows = (("user command", USER_RGB), ("executed command", EXECUTED_RGB))
    line_h = draw.textbbox((0, 0), "Ag", font=style.font)[3] + p
    swatch = 5 * style.line_px + 12
    text_w = max(draw.textlength(name, font=style.font) for name, _ in rows)
    box_w = 3 * p + swatch + text_w
    box_h = len(rows) * line_h + p
    x0, y1 = 2 * p, height_px - 2 * p
    y0 = y1 - box_h
    draw.rectangle((x0, y0, x0 + box_w, y1), fill=BOX_RGB)
    for i, (name, rgb) in enumerate(rows):
        cy = y0 + p + i * line_h + line_h / 2
        start = np.array([x0 + p, cy])
        _arrow(draw, start, start + np.array([swatch, 0.0]), rgb, style)
        draw.text((x0 + 2 * p + swatch, cy), name, fill=TEXT_RGB, font=style.font, anchor="lm")


class _Panel:
    """One trial's scene, stepped forward through its frames."""

    def __init__(self, trial: TrialReplay, config: ReplayConfig) -> None:
        self.trial = trial
        self.config = config
        self.style = _Style.for_height(config.height_px)
        self.scene = Scene(
            SceneConfig(
                gui=False, frame=config.frame, camera=config.camera, log_path=config.log_path
            )
        )
        self._applied = 0
        self._key: tuple[int, int] | None = None
        self._picture: NDArray[np.uint8] | None = None

    def open(self) -> None:
        self.scene.connect()
        self.scene.set_environment(self.trial.environment)
        if self.config.camera.arm_opacity >= 1.0:
            self.scene.set_arm_opacity(1.0)
        elif self.config.arm == "hidden":
            self.scene.set_arm_opacity(0.0)

    def close(self) -> None:
        self.scene.disconnect()

    def image(self, offset_s: float) -> Image.Image:
        """The panel at ``offset_s`` into the replay (forward only): scene, arrows, text."""
        trial, scene = self.trial, self.scene
        t = trial.start_s + min(offset_s, trial.duration_s)
        events = trial.events
        while self._applied < len(events) and events[self._applied].t_s <= t + _TIME_TOLERANCE_S:
            e = events[self._applied]
            xy = np.array([e.x_m, e.y_m])
            if e.kind == "grasp":
                if scene.held is not None:  # a grasp while holding cannot be; put it down first
                    scene.release(xy)
                scene.grasp(e.object_index, xy)
            else:
                if scene.held != e.object_index:
                    scene.grasp(e.object_index, xy)
                scene.release(xy)
            self._applied += 1
        i = trial.sample_at(t)
        key = (i, self._applied)
        if key != self._key or self._picture is None:
            x, y, yaw = (float(v) for v in trial.pose[i])
            scene.move_gripper(x, y, yaw)
            self._picture = self._render()
            self._key = key
        picture = Image.fromarray(self._picture)
        ended = offset_s > trial.duration_s + _TIME_TOLERANCE_S
        self._overlay(picture, i, t, ended)
        return picture

    def _render(self) -> NDArray[np.uint8]:
        """The participant's view, the arm as ``config.arm`` says (module docstring)."""
        scene, cfg = self.scene, self.config
        w, h, opacity = cfg.width_px, cfg.height_px, cfg.camera.arm_opacity
        if opacity >= 1.0 or cfg.arm == "hidden":
            return scene.camera_image(w, h)
        scene.set_arm_opacity(0.0)
        behind = scene.camera_image(w, h).astype(np.float32)
        scene.set_arm_opacity(1.0)
        solid = scene.camera_image(w, h).astype(np.float32)
        weight = np.float32(1.0 - (1.0 - opacity) ** _MIX_POWER)
        mixed = np.rint(behind + weight * (solid - behind))
        return mixed.astype(np.uint8)

    def _overlay(self, picture: Image.Image, i: int, t_s: float, ended: bool) -> None:
        trial, cfg, style = self.trial, self.config, self.style
        w, h, f = cfg.width_px, cfg.height_px, cfg.frame
        draw = ImageDraw.Draw(picture)
        x, y = float(trial.pose[i][0]), float(trial.pose[i][1])
        z = f.gripper_height_m
        points = [(*f.to_world(x, y), z)]
        for command in (trial.user_command[i], trial.executed_command[i]):
            vx, vy = float(command[0]), float(command[1])
            ex, ey = x + vx * ARROW_HORIZON_S, y + vy * ARROW_HORIZON_S
            points.append((*f.to_world(ex, ey), z))
        uvd = project(cfg.camera, points, w, h)
        if bool(np.all(uvd[:, 2] > 0)):  # in front of the eye (always, for the study's views)
            start = uvd[0, :2]
            rim = style.outline_px + max(1, round(style.line_px / 2))  # shows past the other's
            _arrow(draw, start, uvd[1, :2], USER_RGB, style, rim_px=rim)
            _arrow(draw, start, uvd[2, :2], EXECUTED_RGB, style)
        p = style.pad_px
        clock = f"t = {t_s:.2f} s" + (" (ended)" if ended else "")
        _text_box(draw, (2 * p, 2 * p), clock, style, "la")
        used = draw.textlength(clock, font=style.font) + 6 * p
        title = _fit(draw, trial.title, style, w - used - 4 * p)
        if title:
            _text_box(draw, (w - 2 * p, 2 * p), title, style, "ra")
        _legend(draw, h, style)


class ReplayRenderer:
    """Frames of one or more trials side by side on one timeline (module docstring).

    A context manager: each trial gets its own headless PyBullet client,
    closed on exit. Frames are drawn in order (`frames`); each is an (H, W,
    3) uint8 array, W the panels' widths together.
    """

    def __init__(self, trials: Sequence[TrialReplay], config: ReplayConfig = ReplayConfig()):
        if not trials:
            raise InvalidStateError("a replay needs at least one trial")
        self.trials = tuple(trials)
        self.config = config
        self.duration_s = max(t.duration_s for t in self.trials)
        self.times = frame_times(self.duration_s, config.fps)
        self._panels: list[_Panel] = []

    @property
    def n_frames(self) -> int:
        return len(self.times)

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height) of a frame: the panels side by side."""
        return self.config.width_px * len(self.trials), self.config.height_px

    def __enter__(self) -> ReplayRenderer:
        try:
            for trial in self.trials:
                panel = _Panel(trial, self.config)
                self._panels.append(panel)
                panel.open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for panel in self._panels:
            panel.close()
        self._panels = []

    def frames(self) -> Iterator[NDArray[np.uint8]]:
        """Every frame in order (inside the ``with`` block)."""
        if len(self._panels) != len(self.trials):
            raise InvalidStateError("frames() is used inside `with ReplayRenderer(...)`")
        w, h = self.size_px
        for offset in self.times:
            frame = Image.new("RGB", (w, h))
            draw = ImageDraw.Draw(frame)
            for j, panel in enumerate(self._panels):
                x = j * self.config.width_px
                frame.paste(panel.image(float(offset)), (x, 0))
                if j:  # a dark rule between two panels
                    draw.line([(x, 0), (x, h - 1)], fill=BOX_RGB, width=1)
            yield np.asarray(frame)


# --- files -----------------------------------------------------------------------------


def check_video_output(path: str | os.PathLike[str], fps: float = DEFAULT_FPS) -> str:
    """The format of ``path`` by its suffix, ``"gif"`` or ``"mp4"``; checked before rendering.

    Raises `OutputPathError` for another suffix or a GIF faster than
    `MAX_GIF_FPS`, `DependencyNotInstalled` for an MP4 without imageio and
    imageio-ffmpeg.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        shown = f"the suffix {p.suffix!r}" if p.suffix else "no suffix"
        raise OutputPathError(
            f"--out {p} has {shown}: give a .gif or an .mp4 file (the suffix chooses the format)"
        )
    if suffix == ".gif" and fps > MAX_GIF_FPS:
        raise OutputPathError(
            f"--out {p}: a GIF plays at most {MAX_GIF_FPS:g} frames per second, got --fps"
            f" {fps:g}; lower --fps or write an .mp4"
        )
    if suffix == ".mp4":
        _mp4_writer_module()
    return suffix[1:]


def _mp4_writer_module() -> Any:
    try:
        import imageio.v2 as iio
    except ImportError as e:
        raise DependencyNotInstalled(_mp4_missing("imageio")) from e
    # imageio finds imageio-ffmpeg's ffmpeg binary itself, at the first frame: looked for here
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        raise DependencyNotInstalled(_mp4_missing("imageio-ffmpeg"))
    return iio


def _mp4_missing(package: str) -> str:
    return (
        f"writing an .mp4 needs imageio and imageio-ffmpeg ({package} is not installed):"
        f" {_MP4_INSTALL}; or write a .gif, which needs nothing more"
    )


def _gif_palette(first: Image.Image) -> Image.Image:
    """One palette for every frame: the first frame's colours and `KEY_COLOURS` exactly."""
    adaptive = first.quantize(colors=256 - len(KEY_COLOURS), method=Image.Quantize.MEDIANCUT)
    colours = list(adaptive.getpalette() or [])[: 3 * (256 - len(KEY_COLOURS))]
    colours += [0] * (3 * (256 - len(KEY_COLOURS)) - len(colours))
    for rgb in KEY_COLOURS:
        colours += list(rgb)
    palette = Image.new("P", (1, 1))
    palette.putpalette(colours)
    return palette


def _write_gif(frames: Iterable[NDArray[np.uint8]], path: Path, fps: float) -> None:
    images: list[Image.Image] = []
    palette: Image.Image | None = None
    for frame in frames:
        image = Image.fromarray(frame)
        if palette is None:
            palette = _gif_palette(image)
        images.append(image.quantize(palette=palette, dither=Image.Dither.NONE))
    if not images:
        raise InvalidStateError("no frames to write")
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        # GIF delays are whole hundredths of a second; Pillow would truncate, this rounds
        duration=10 * max(1, round(100 / fps)),
        loop=0,
        optimize=False,
    )


def _write_mp4(frames: Iterable[NDArray[np.uint8]], path: Path, fps: float) -> None:
    iio = _mp4_writer_module()
    writer = iio.get_writer(
        path,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        quality=8,
        macro_block_size=1,  # the sizes are even already; 16 would rescale the frames
        ffmpeg_log_level="error",
    )
    try:
        for frame in frames:
            writer.append_data(frame)
    finally:
        writer.close()


@dataclass(frozen=True)
class ReplayResult:
    """What `write_replay` wrote: the file, its frames, their rate, the trial time they span."""

    path: Path
    n_frames: int
    fps: float
    duration_s: float
    width_px: int
    height_px: int
    panels: int


def write_replay(
    trials: Sequence[TrialReplay],
    path: str | os.PathLike[str],
    config: ReplayConfig = ReplayConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> ReplayResult:
    """Render ``trials`` side by side (one: a single replay) into the video file ``path``.

    The suffix chooses the format (`check_video_output`); the file appears
    only when complete (module docstring). ``progress(done, total)`` is
    called after each frame.
    """
    out = Path(path)
    kind = check_video_output(out, config.fps)
    tmp = out.with_name(f".{out.stem}.partial-{os.getpid()}{out.suffix}")
    with ReplayRenderer(trials, config) as renderer:
        total = renderer.n_frames

        def counted() -> Iterator[NDArray[np.uint8]]:
            for k, frame in enumerate(renderer.frames(), start=1):
                yield frame
                if progress is not None:
                    progress(k, total)

        try:
            if kind == "gif":
                _write_gif(counted(), tmp, config.fps)
            else:
                _write_mp4(counted(), tmp, config.fps)
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)
        width, height = renderer.size_px
        return ReplayResult(
            out, total, config.fps, renderer.duration_s, width, height, len(renderer.trials)
        )
