"""What the participant's camera shows of the task: the protocol's camera against the earlier one.

Run: python benchmarks/visibility.py [--grid 7] [--window 1280x800] [--width-px 480]

For each camera, each study environment (E1-E4) and each task body (the
red target, the blue pole, the green place), over a ``--grid`` x
``--grid`` grid of gripper positions covering the workspace
(`study.sim.visibility.measure_visibility`: segmentation masks of a
headless scene with the window's view and lens at the window's aspect
ratio), it prints the fraction of positions where at least 50 % of the
body shows and the worst share seen, then the fraction of positions where
the fingers show inside the picture and the share of the window the
workspace mat covers.

The cameras, in the same run:

- ``protocol``: the paper protocol's ``[display]`` (protocols/ngsc_2020.toml);
- ``protocol, opaque arm``: the same view with ``arm_opacity = 1``;
- ``earlier``: protocol 1.0.0's (distance 0.9 m, yaw -90, pitch -68,
  target [0.6, 0, 0], an opaque arm);
- ``earlier, see-through arm``: that view with the protocol's arm opacity.
"""

from __future__ import annotations

import argparse
import time

import ngsc
from study.config.protocol import DEFAULT_PROTOCOL, load_protocol
from study.sim.scene import Scene, SceneConfig
from study.sim.visibility import PROTOCOL_1_0_CAMERA, VisibilityReport, measure_visibility

EARLIER = PROTOCOL_1_0_CAMERA


def _rows(label: str, reports: list[VisibilityReport]) -> list[str]:
    out = []
    for r in reports:
        cells = "  ".join(
            f"{b.share_at_least(0.5):5.0%} {b.worst:4.0%}" for b in r.objects.values()
        )
        out.append(f"| {label:27} | {r.environment} | {cells} | {r.gripper_in_view:7.0%} |")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=7)
    parser.add_argument("--window", default="1280x800", help="the window's size, WxH")
    parser.add_argument("--width-px", type=int, default=480, help="the measured image's width")
    args = parser.parse_args()
    width, height = (int(v) for v in args.window.lower().split("x"))

    paper = load_protocol(DEFAULT_PROTOCOL)
    protocol = paper.protocol.display
    cameras = {
        "protocol": protocol,
        "protocol, opaque arm": protocol.model_copy(update={"arm_opacity": 1.0}),
        "earlier": EARLIER,
        "earlier, see-through arm": EARLIER.model_copy(
            update={"arm_opacity": protocol.arm_opacity}
        ),
    }
    print(
        f"window {width} x {height}, {args.grid} x {args.grid} gripper positions,"
        f" masks {args.width_px} px wide"
    )
    print(
        "| camera | env | target >=50 % worst | pole >=50 % worst | place >=50 % worst |"
        " gripper in view |"
    )
    print("|---|---|---|---|---|---|")
    fractions = {}
    t0 = time.perf_counter()
    config = SceneConfig(gui=False, window_width_px=width, window_height_px=height)
    with Scene(config) as scene:
        for label, camera in cameras.items():
            scene.set_camera(camera)
            reports = [
                measure_visibility(
                    scene,
                    ngsc.STUDY_ENVIRONMENTS[name],
                    name=name,
                    grid_n=args.grid,
                    width_px=args.width_px,
                )
                for name in paper.protocol.design.environments
            ]
            for row in _rows(label, reports):
                print(row, flush=True)
            fractions[label] = (reports[0].workspace_fraction, reports[0].workspace_in_view)
    print()
    for label, (frac, inside) in fractions.items():
        print(
            f"{label:27}: the workspace mat covers {frac:5.1%} of the window"
            f" ({inside:.0%} of the mat inside it)"
        )
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
