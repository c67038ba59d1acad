"""Numpy inference of the learned robot policy: what a trial needs of the network, without torch.

The trained network (`ngsc.network`, Section VI-A) is a torch module, and
torch takes about 2 s and 190 MiB of resident memory to import. A trial only
evaluates the trunk and the action head, so this module does that with
numpy, from float32 arrays, and imports neither torch nor the training code:
a process that only runs trials (a dry-run's or a sweep's worker) never
loads them.

**Evaluation** (`NetworkPolicy.actions`). The state ``[p_gripper, cos phi,
sin phi, p_obstacle, p_goal]`` becomes the network's 14 input features
(`ngsc.network.input_features` says what they are), the three hidden layers
(SiLU) and the action head are plain float32 matrix products, and the head's
goal-frame vectors are turned back into the table frame and normalised. For
the ~150 states of an NG step this is faster than a torch call
(per-operator overhead) and leaves torch's global thread setting alone (see
``benchmarks/ngsc_network_step.py``). Like any numpy code, it wants
``OPENBLAS_NUM_THREADS=1`` in a loop that runs beside other work: threaded
BLAS on matrices this small only adds contention. A batch of one state (LB
calls the network on one state per step) takes a shorter route with
exactly the same numbers (`NetworkPolicy.actions`).

**Inference files** (``.npz``, read with ``allow_pickle=False``, so loading
runs no pickled code) are exported from a torch weights file
(``ngsc.network.export_inference_weights``; ``study train-policy`` writes
both). One holds the four layers in float32, in torch's orientation
(``trunk.0.weight`` (hidden, 14), ``trunk.0.bias`` (hidden,), ``trunk.2.*``,
``trunk.4.*``, ``action_head.*`` (4, latent)), and a JSON ``header``: the
format and its version, the network's configuration, the training metadata
of the weights file, the weights file's name and its SHA-256. `load_policy`
refuses a file whose weights file, beside it, has another SHA-256 (a stale
export), as well as a wrong format, version, shape, dtype or a non-finite
value, with one line naming the file (`ngsc.errors.WeightsError`).

Example::

    from ngsc.inference import load_default_policy
    from ngsc.policy import make_states

    policy = load_default_policy()          # ngsc/weights/policy.npz, checked against policy.pt
    states = make_states([[0.1, 0.1]], 0.0, [0.25, 0.25], [0.4, 0.4])
    policy.actions(states)                  # (1, 4): unit velocity, rotation [cos, sin]
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ngsc.errors import WeightsError
from ngsc.geometry import OBSTACLE_RADIUS_M
from ngsc.policy import check_states
from ngsc.types import FloatArray

FORMAT = "ngsc-policy-inference"
FORMAT_VERSION = 1
DEFAULT_INFERENCE_WEIGHTS = "policy.npz"
#: the torch module's layers that inference needs, in order: the trunk's linear layers, the head
LAYERS = ("trunk.0", "trunk.2", "trunk.4", "action_head")
N_INPUT_FEATURES = 14
#: gain of the sharpened side feature clip(k sin, -1, 1)
SIDE_GAIN = 8.0
#: length scale of the obstacle proximity feature exp(-clearance / l), in metres
PROXIMITY_M = 0.03
#: state columns of the table-frame features: gripper, goal, obstacle
TABLE_COLUMNS = [0, 1, 6, 7, 4, 5]
#: table centre and half size (m): the scale of the network's inputs
CENTRE_M = 0.25
SCALE_M = 0.25

Float32Array = NDArray[np.float32]
#: one linear layer: weight (out, in) and bias (out,), float32, in torch's orientation
Layer = tuple[Float32Array, Float32Array]


class NetworkPolicy:
    """A `ngsc.policy.RobotPolicy` (batched): the trained network's action, evaluated with numpy.

    ``layers`` are the trunk's three linear layers and the action head, each
    a weight (out, in) and a bias (out,) as torch stores them; they are
    copied into float32. ``metadata`` is what the weights file said about
    its training.
    """

    def __init__(self, layers: Sequence[Layer], metadata: Mapping[str, Any] | None = None) -> None:
        if len(layers) < 2:
            raise WeightsError(f"a policy network has hidden layers and a head, got {len(layers)}")
        self.metadata: dict[str, Any] = dict(metadata or {})
        # (in, out) and C-contiguous: `h @ w` on a (N, in) batch
        self._layers = [
            (np.asarray(w, dtype=np.float32).T.copy(), np.asarray(b, dtype=np.float32).copy())
            for w, b in layers
        ]

    def actions(self, states: FloatArray) -> FloatArray:
        """Actions (N, 4) for states (N, 8): unit velocity and rotation target ``[cos, sin]``."""
        s = check_states(states)
        if s.shape[0] == 1:
            return _one_state(self._layers, s)
        return self._batch(s)

    def _batch(self, s: FloatArray) -> FloatArray:
        """`actions` for checked states (N, 8), any N: the numbers `_one_state` reproduces."""
        # `ngsc.network.input_features` on 1-D columns: this runs inside every
        # NG step, where a handful of (N, 2) temporaries cost as much as a layer.
        px, py = s[:, 0], s[:, 1]
        gx, gy = s[:, 6] - px, s[:, 7] - py
        d_goal = np.hypot(gx, gy)
        inv = 1.0 / (d_goal + 1e-6)
        ex, ey = gx * inv, gy * inv  # e; the normal n is (-ey, ex)
        ox, oy = s[:, 4] - px, s[:, 5] - py
        d_obs = np.hypot(ox, oy)
        o_perp = oy * ex - ox * ey
        x = np.empty((N_INPUT_FEATURES, s.shape[0]), dtype=np.float32)
        x[0] = (ox * ex + oy * ey) / SCALE_M
        x[1] = o_perp / SCALE_M
        x[2] = d_goal / SCALE_M
        x[3] = d_obs / SCALE_M
        x[4] = np.exp((OBSTACLE_RADIUS_M - d_obs) / PROXIMITY_M)
        x[5] = np.clip(SIDE_GAIN * o_perp / (d_obs + 1e-6), -1.0, 1.0)
        x[6:12] = ((s[:, TABLE_COLUMNS] - CENTRE_M) / SCALE_M).T
        x[12] = s[:, 2] * ex + s[:, 3] * ey
        x[13] = s[:, 3] * ex - s[:, 2] * ey
        # float32 like the trained weights; SiLU as x (1 + tanh(x / 2)) / 2,
        # which numpy evaluates faster than x / (1 + exp(-x)).
        h = x.T
        *hidden, (w_out, b_out) = self._layers
        for w, b in hidden:
            h = h @ w
            h += b
            h *= 0.5 + 0.5 * np.tanh(0.5 * h)
        head = (h @ w_out + b_out).astype(np.float64)
        out = np.empty((s.shape[0], 4))
        for k in (0, 2):
            a, c = head[:, k], head[:, k + 1]
            vx = a * ex - c * ey
            vy = a * ey + c * ex
            inv = 1.0 / np.maximum(np.hypot(vx, vy), 1e-9)
            out[:, k] = vx * inv
            out[:, k + 1] = vy * inv
        return out


def _one_state(layers: Sequence[Layer], s: FloatArray) -> FloatArray:
    """`NetworkPolicy._batch` for one state (1, 8): the same numbers in fewer numpy calls.

    On one state, nearly all of the batched code's time is the overhead of
    numpy calls on 1-element arrays. Here the features' and the output's
    additions, multiplications and divisions are Python float operations
    (IEEE double, rounded as numpy's float64 element-wise loops round); the
    transcendental functions stay numpy's (`np.hypot` and `np.exp` may differ
    from `math`'s in the last bit), both distances in one `np.hypot` call.
    The layers are the batched code's float32 operations on a (1, n) row
    (numpy's matrix-vector route, whose last bits differ from those of a
    batch of several states, as they do for the batched code on one state).
    Nothing is cached between calls: a policy may be shared by threads.
    """
    px, py, cphi, sphi, obx, oby, gbx, gby = s[0].tolist()
    gx, gy = gbx - px, gby - py
    ox, oy = obx - px, oby - py
    d_goal, d_obs = np.hypot([gx, ox], [gy, oy]).tolist()
    inv = 1.0 / (d_goal + 1e-6)
    ex, ey = gx * inv, gy * inv
    o_perp = oy * ex - ox * ey
    side = SIDE_GAIN * o_perp / (d_obs + 1e-6)  # finite: the states are checked
    features = [
        (ox * ex + oy * ey) / SCALE_M,
        o_perp / SCALE_M,
        d_goal / SCALE_M,
        d_obs / SCALE_M,
        np.exp((OBSTACLE_RADIUS_M - d_obs) / PROXIMITY_M),
        min(max(side, -1.0), 1.0),  # np.clip of a finite value
        (px - CENTRE_M) / SCALE_M,
        (py - CENTRE_M) / SCALE_M,
        (gbx - CENTRE_M) / SCALE_M,
        (gby - CENTRE_M) / SCALE_M,
        (obx - CENTRE_M) / SCALE_M,
        (oby - CENTRE_M) / SCALE_M,
        cphi * ex + sphi * ey,
        sphi * ex - cphi * ey,
    ]
    h = np.array([features], dtype=np.float32)
    *hidden, (w_out, b_out) = layers
    for w, b in hidden:
        h = h @ w
        h += b
        t = np.multiply(h, 0.5)
        np.tanh(t, out=t)
        t *= 0.5
        t += 0.5
        h *= t
    h = h @ w_out
    h += b_out
    a0, c0, a1, c1 = h[0].tolist()  # float32 to float64, exact
    vx0, vy0 = a0 * ex - c0 * ey, a0 * ey + c0 * ex
    vx1, vy1 = a1 * ex - c1 * ey, a1 * ey + c1 * ex
    n0, n1 = np.hypot([vx0, vx1], [vy0, vy1]).tolist()
    inv0, inv1 = 1.0 / max(n0, 1e-9), 1.0 / max(n1, 1e-9)
    return np.array([[vx0 * inv0, vy0 * inv0, vx1 * inv1, vy1 * inv1]])


# ----------------------------------------------------------------------------- files


def expected_shapes(hidden: int, latent: int) -> dict[str, tuple[int, ...]]:
    """The shape of every array of an inference file, for a network of these layer widths."""
    widths = [(N_INPUT_FEATURES, hidden), (hidden, hidden), (hidden, latent), (latent, 4)]
    shapes: dict[str, tuple[int, ...]] = {}
    for name, (n_in, n_out) in zip(LAYERS, widths, strict=True):
        shapes[f"{name}.weight"] = (n_out, n_in)
        shapes[f"{name}.bias"] = (n_out,)
    return shapes


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, in hex."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_inference_weights(
    path: str | os.PathLike[str],
    layers: Mapping[str, Float32Array],
    config: Mapping[str, Any],
    metadata: Mapping[str, Any],
    source: str | os.PathLike[str],
    source_sha256: str,
) -> Path:
    """Write an inference file (module docstring) at ``path``, atomically; its path.

    ``layers`` maps every name of `expected_shapes` to its array; ``source``
    is the weights file they were read from (stored by name: it must stay
    beside the inference file) and ``source_sha256`` the SHA-256 of the bytes
    that were read.
    """
    path = Path(path)
    expected = expected_shapes(int(config["hidden"]), int(config["latent"]))
    if set(layers) != set(expected):
        raise WeightsError(f"{path}: layers {sorted(layers)}, expected {sorted(expected)}")
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": dict(config),
        "source": Path(source).name,
        "source_sha256": source_sha256,
        "metadata": dict(metadata),
    }
    arrays: dict[str, Any] = {k: np.ascontiguousarray(layers[k], np.float32) for k in expected}
    arrays["header"] = np.array(json.dumps(header, sort_keys=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    tmp.replace(path)
    return path


def load_policy(path: str | os.PathLike[str]) -> NetworkPolicy:
    """The `NetworkPolicy` of the inference file at ``path`` (a ``.pt`` path reads its ``.npz``).

    Raises `WeightsError`, naming the file, when it is missing, truncated or
    not an inference file, of another format version, when its arrays do
    not match the network it describes, and when the weights file it was
    exported from, beside it, is missing or has changed since (a stale export).
    """
    path = Path(path)
    if path.suffix == ".pt":
        path = path.with_suffix(".npz")
    if not path.is_file():
        raise WeightsError(
            f"policy inference file {path} does not exist; export it from its weights file with"
            f" `study train-policy --export-only --out {path.with_suffix('.pt')}`"
        )
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise WeightsError(
            f"policy inference file {path} is truncated or not a numpy weights file ({first})"
        ) from e
    header = _header(arrays.pop("header", None), path)
    source = path.parent / str(header.get("source", ""))
    recorded = header.get("source_sha256")
    if not source.is_file():
        raise WeightsError(f"{path}: the weights file it was exported from, {source}, is missing")
    actual = file_sha256(source)
    if actual != recorded:
        raise WeightsError(
            f"{path} is stale: exported from a {source.name} with SHA-256 {str(recorded)[:12]}...,"
            f" the file beside it has {actual[:12]}...; re-export it with"
            f" `study train-policy --export-only --out {source}`"
        )
    config = header.get("config")
    try:
        if not isinstance(config, dict):
            raise TypeError("no configuration")
        expected = expected_shapes(int(config["hidden"]), int(config["latent"]))
    except (KeyError, TypeError, ValueError) as e:
        raise WeightsError(f"{path}: bad network configuration: {e}") from e
    missing = sorted(set(expected) - set(arrays))
    extra = sorted(set(arrays) - set(expected))
    if missing or extra:
        raise WeightsError(
            f"{path}: arrays do not match the network: missing {missing}, unexpected {extra}"
        )
    for name, shape in expected.items():
        a = arrays[name]
        if a.dtype != np.float32 or a.shape != shape:
            raise WeightsError(
                f"{path}: array {name!r} is {a.dtype} {a.shape}, expected float32 {shape}"
            )
        if not np.all(np.isfinite(a)):
            raise WeightsError(f"{path}: array {name!r} holds non-finite values")
    layers = [(arrays[f"{name}.weight"], arrays[f"{name}.bias"]) for name in LAYERS]
    metadata = header.get("metadata")
    return NetworkPolicy(layers, metadata if isinstance(metadata, dict) else {})


def _header(raw: NDArray[Any] | None, path: Path) -> dict[str, Any]:
    """The JSON header of an inference file, its format and version checked."""
    if raw is None or raw.shape != () or raw.dtype.kind != "U":
        raise WeightsError(f"{path}: not an ngsc policy inference file (no header)")
    try:
        header = json.loads(str(raw))
    except json.JSONDecodeError as e:
        raise WeightsError(f"{path}: not an ngsc policy inference file (header: {e})") from e
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        got = header.get("format") if isinstance(header, dict) else None
        raise WeightsError(
            f"{path}: not an ngsc policy inference file (format {got!r}, expected {FORMAT!r})"
        )
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise WeightsError(
            f"{path}: inference format version {version!r}, this ngsc reads version"
            f" {FORMAT_VERSION}; re-export it with `study train-policy --export-only`"
        )
    return header


def default_inference_path() -> Path:
    """Where the shipped inference file is: ``ngsc/weights/policy.npz`` inside the package."""
    return Path(str(resources.files("ngsc") / "weights" / DEFAULT_INFERENCE_WEIGHTS))


@functools.cache
def load_default_policy() -> NetworkPolicy:
    """The network policy trained and shipped with the package (offline), without torch.

    Loaded once per process and shared: `NetworkPolicy.actions` is a pure
    function of its input, so every controller can use the same instance.
    """
    return load_policy(default_inference_path())
