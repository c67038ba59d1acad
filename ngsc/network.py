"""The learned robot policy of Section VI-A: a torch network with the paper's multi-loss.

**Network** (`PolicyNetwork`). It works in the goal frame: e, the unit
direction from the gripper to the goal, and its left normal n. The state
``[p_gripper, cos phi, sin phi, p_obstacle, p_goal]`` is expanded inside the
network into 14 features: the obstacle relative to the gripper in that frame,
the distances to goal and obstacle, the obstacle proximity
``exp(-clearance / 3 cm)``, the side of the line to the goal the pole stands
on, sharpened (``clip(8 sin, -1, 1)``; the demonstrations' choice of side
follows it, see `ngsc.trajopt`), the positions on the table (for its
border), and the heading in the frame. The action head's vectors are goal-frame
coordinates, turned back into the table frame. Going to the goal is then a
constant of the head, and what is left to learn is how the obstacle and the
border bend it: in table coordinates, the network learned the goal direction
within an epoch and the bend around the pole barely at all (the autonomous
rollouts of such a network went as straight into the pole as a go-to-goal
field).
A trunk of two hidden layers gives the latent layer, from which three heads
read:

- the **action**: a unit velocity (2) and a rotation target ``[cos, sin]``
  (2), each normalised to unit length;
- the **approach position** ``p_approach`` of the pick phase (2);
- the **V(s) heatmap**, the MaxEnt IOC state log partition function over the
  workspace grid (`ngsc.ioc`), reconstructed by a linear layer to a 4 x 4
  map and convolutions with x2 up-sampling to the grid.

**Multi-loss**: ``L = |v - v*|^2 + w_rot |r - r*|^2 + w_app |p - p*|^2
[pick] + w_value |V - V*|^2``; the approach term only on pick-phase
samples, the value term on the first ``value_batch`` samples of each batch
(the decoder costs more than the rest of the network, and the heatmap
depends only on the obstacle and goal, which repeat across many samples).

**Inference** needs only the trunk and the action head, evaluated with
numpy in `ngsc.inference` (which imports neither torch nor this module, so
that a process that only runs trials never loads them). `NetworkPolicy` here
is `ngsc.inference.NetworkPolicy` built from a torch `PolicyNetwork` (kept
as its ``network``): the same float32 arrays, the same actions to the bit.

**Weights files** hold a plain dictionary (`FORMAT`, `FORMAT_VERSION`, the
architecture, the state dict of tensors, and metadata) written by
``torch.save`` and read back with ``torch.load(weights_only=True)``, so
loading runs no pickled code. `load_policy` checks the format, version,
architecture and every tensor's shape, and names the file in its error.
`export_inference_weights` writes the numpy inference file beside a weights
file (``policy.pt`` -> ``policy.npz``, with the SHA-256 of the ``.pt``, so
a stale export is refused; ``study train-policy`` writes both).
The weights trained by ``study train-policy`` ship in ``ngsc/weights/``
(`load_default_policy` here reads ``policy.pt`` with torch;
`ngsc.inference.load_default_policy` reads ``policy.npz`` without it).

Example::

    from ngsc.network import export_inference_weights, load_policy
    policy = load_policy("policy.pt")          # torch; policy.network is the module
    export_inference_weights("policy.pt")      # writes policy.npz beside it
"""

from __future__ import annotations

import functools
import hashlib
import io
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from ngsc import inference
from ngsc.errors import InvalidParameterError, WeightsError
from ngsc.geometry import OBSTACLE_RADIUS_M
from ngsc.inference import N_INPUT_FEATURES
from ngsc.policy import STATE_DIM
from ngsc.trajopt import Demonstration
from ngsc.types import FloatArray

FORMAT = "ngsc-policy-weights"
FORMAT_VERSION = 1
DEFAULT_WEIGHTS = "policy.pt"
# the input features' constants are inference's (one definition for both)
_SIDE_GAIN = inference.SIDE_GAIN
_PROXIMITY_M = inference.PROXIMITY_M
_CENTRE_M = inference.CENTRE_M
_SCALE_M = inference.SCALE_M


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of `PolicyNetwork`."""

    hidden: int = 128
    latent: int = 64
    #: side of the V(s) heatmap; a power of two times 4 (4 x 4 up-sampled)
    grid_size: int = 16
    decoder_channels: int = 8

    def __post_init__(self) -> None:
        for name in ("hidden", "latent", "decoder_channels"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"{name} must be >= 1, got {getattr(self, name)}")
        ups = math.log2(self.grid_size / 4) if self.grid_size >= 4 else -1.0
        if ups < 1 or ups != int(ups):
            raise InvalidParameterError(
                f"grid_size must be 4 * 2^k with k >= 1, got {self.grid_size}"
            )

    @property
    def n_upsamplings(self) -> int:
        return int(math.log2(self.grid_size / 4))


def goal_frame(states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The unit direction to the goal e (N, 2) and its left normal n (N, 2)."""
    to_goal = states[:, 6:8] - states[:, 0:2]
    e = to_goal / (torch.linalg.vector_norm(to_goal, dim=1, keepdim=True) + 1e-6)
    n = torch.stack([-e[:, 1], e[:, 0]], dim=1)
    return e, n


def input_features(states: torch.Tensor) -> torch.Tensor:
    """The network's input features (N, 14) from raw policy states (N, 8) (module docstring)."""
    p = states[:, 0:2]
    obs = states[:, 4:6]
    goal = states[:, 6:8]
    e, n = goal_frame(states)
    to_obs = obs - p
    d_goal = torch.linalg.vector_norm(goal - p, dim=1, keepdim=True)
    d_obs = torch.linalg.vector_norm(to_obs, dim=1, keepdim=True)
    o_par = (to_obs * e).sum(dim=1, keepdim=True)
    o_perp = (to_obs * n).sum(dim=1, keepdim=True)
    heading = states[:, 2:4]
    return torch.cat(
        [
            o_par / _SCALE_M,
            o_perp / _SCALE_M,
            d_goal / _SCALE_M,
            d_obs / _SCALE_M,
            torch.exp(-(d_obs - OBSTACLE_RADIUS_M) / _PROXIMITY_M),
            torch.clamp(_SIDE_GAIN * o_perp / (d_obs + 1e-6), -1.0, 1.0),
            (p - _CENTRE_M) / _SCALE_M,
            (goal - _CENTRE_M) / _SCALE_M,
            (obs - _CENTRE_M) / _SCALE_M,
            (heading * e).sum(dim=1, keepdim=True),
            (heading * n).sum(dim=1, keepdim=True),
        ],
        dim=1,
    )


class PolicyNetwork(nn.Module):
    """State -> (action, approach position, V heatmap); see the module docstring."""

    def __init__(self, config: NetworkConfig = NetworkConfig()) -> None:
        super().__init__()
        self.config = config
        h, z, c = config.hidden, config.latent, config.decoder_channels
        self.trunk = nn.Sequential(
            nn.Linear(N_INPUT_FEATURES, h),
            nn.SiLU(),
            nn.Linear(h, h),
            nn.SiLU(),
            nn.Linear(h, z),
            nn.SiLU(),
        )
        self.action_head = nn.Linear(z, 4)
        self.approach_head = nn.Linear(z, 2)
        self.value_seed = nn.Linear(z, c * 16)
        layers: list[nn.Module] = []
        channels = c
        for k in range(config.n_upsamplings):
            out = 1 if k == config.n_upsamplings - 1 else max(channels // 2, 4)
            layers.append(nn.Upsample(scale_factor=2, mode="nearest"))
            layers.append(nn.Conv2d(channels, out, kernel_size=3, padding=1))
            if out != 1:
                layers.append(nn.SiLU())
            channels = out
        self.value_decoder = nn.Sequential(*layers)

    def latent(self, states: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.trunk(input_features(states))
        return out

    def actions_from_latent(self, latent: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Actions (N, 4): the head's goal-frame vectors turned into the table frame."""
        head = self.action_head(latent)
        e, n = goal_frame(states)
        v = head[:, 0:1] * e + head[:, 1:2] * n
        r = head[:, 2:3] * e + head[:, 3:4] * n
        v = nn.functional.normalize(v, dim=1, eps=1e-9)
        r = nn.functional.normalize(r, dim=1, eps=1e-9)
        return torch.cat([v, r], dim=1)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """Actions (N, 4) for states (N, 8)."""
        return self.actions_from_latent(self.latent(states), states)

    def approach(self, latent: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Predicted approach positions (N, 2) in metres (goal-frame offsets from the goal)."""
        head = self.approach_head(latent) * _SCALE_M
        e, n = goal_frame(states)
        out: torch.Tensor = states[:, 6:8] + head[:, 0:1] * e + head[:, 1:2] * n
        return out

    def value_map(self, latent: torch.Tensor) -> torch.Tensor:
        """Reconstructed heatmaps (N, grid, grid), in the scaled units of the training targets."""
        c = self.config.decoder_channels
        seed = nn.functional.silu(self.value_seed(latent)).view(-1, c, 4, 4)
        out: torch.Tensor = self.value_decoder(seed)[:, 0]
        return out


def network_layers(network: PolicyNetwork) -> list[inference.Layer]:
    """The trunk's linear layers and the action head as float32 (weight (out, in), bias) arrays."""
    trunk = [m for m in network.trunk if isinstance(m, nn.Linear)]
    return [
        (m.weight.detach().float().numpy().copy(), m.bias.detach().float().numpy().copy())
        for m in [*trunk, network.action_head]
    ]


class NetworkPolicy(inference.NetworkPolicy):
    """`ngsc.inference.NetworkPolicy` of a torch `PolicyNetwork`, which it keeps as ``network``.

    ``metadata`` is what the weights file said about its training.
    """

    def __init__(self, network: PolicyNetwork, metadata: Mapping[str, Any] | None = None) -> None:
        self.network = network
        super().__init__(network_layers(network), metadata)


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class PolicyDataset:
    """Training samples: states, action targets, approach targets, V heatmap targets."""

    #: policy states (S, 8)
    states: FloatArray
    #: action targets (S, 4): unit velocity, rotation [cos, sin]
    actions: FloatArray
    #: approach positions (S, 2), and whether each sample is of the pick phase (S,)
    approach: FloatArray
    pick: NDArray[np.bool_]
    #: index (S,) of each sample's heatmap in ``value_maps``
    map_index: NDArray[np.int64]
    #: heatmap targets (M, grid, grid): soft cost-to-go -V(s) divided by ``value_scale``
    value_maps: FloatArray
    value_scale: float

    def __len__(self) -> int:
        return int(self.states.shape[0])


def build_dataset(
    demos: list[Demonstration],
    value_maps: FloatArray,
    map_index: NDArray[np.int64],
    rng: np.random.Generator,
) -> PolicyDataset:
    """Samples from every waypoint but the last of each demonstration.

    ``value_maps`` (M, n, n) are the V(s) of the distinct (obstacle, goal)
    pairs and ``map_index`` (len(demos),) says which belongs to each
    demonstration. The gripper yaw of each sample is drawn uniformly from
    ``rng``: no target depends on the current yaw, so the network learns to
    ignore it, as a user may have turned the gripper anywhere.
    """
    if len(demos) != len(map_index):
        raise InvalidParameterError(
            f"need one map index per demonstration, got {len(map_index)} for {len(demos)}"
        )
    states, actions, approach, pick, index = [], [], [], [], []
    for k, d in enumerate(demos):
        t = d.waypoints.shape[0] - 1
        yaw = rng.uniform(-math.pi, math.pi, size=t)
        s = np.empty((t, STATE_DIM))
        s[:, 0:2] = d.waypoints[:-1]
        s[:, 2] = np.cos(yaw)
        s[:, 3] = np.sin(yaw)
        s[:, 4:6] = d.obstacle
        s[:, 6:8] = d.goal
        a = np.empty((t, 4))
        a[:, 0:2] = d.velocities()
        a[:, 2:4] = d.rotation
        states.append(s)
        actions.append(a)
        approach.append(np.broadcast_to(d.approach, (t, 2)))
        pick.append(np.full(t, d.phase == "pick"))
        index.append(np.full(t, map_index[k], dtype=np.int64))
    cost_to_go = -np.asarray(value_maps, dtype=float)
    scale = float(np.mean(cost_to_go)) or 1.0
    return PolicyDataset(
        np.concatenate(states),
        np.concatenate(actions),
        np.concatenate(approach),
        np.concatenate(pick),
        np.concatenate(index),
        cost_to_go / scale,
        scale,
    )


# ----------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainParams:
    """Optimisation of the multi-loss (module docstring)."""

    epochs: int = 20
    batch_size: int = 512
    learning_rate: float = 2e-3
    #: final learning rate as a fraction of the first (cosine schedule)
    final_lr_fraction: float = 0.02
    rotation_weight: float = 0.5
    approach_weight: float = 1.0
    value_weight: float = 0.2
    #: samples per batch that also reconstruct the heatmap
    value_batch: int = 32
    #: torch intra-op threads; 1 keeps the losses reproducible to the last bit
    threads: int = 1
    network: NetworkConfig = NetworkConfig()

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "value_batch", "threads"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise InvalidParameterError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not 0 < self.final_lr_fraction <= 1:
            raise InvalidParameterError(
                f"final_lr_fraction must be in (0, 1], got {self.final_lr_fraction}"
            )
        for name in ("rotation_weight", "approach_weight", "value_weight"):
            if getattr(self, name) < 0:
                raise InvalidParameterError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrainResult:
    """The trained network and the mean of each loss term per epoch."""

    network: PolicyNetwork
    #: per epoch: {"total", "action", "rotation", "approach", "value"}
    history: tuple[dict[str, float], ...]

    @property
    def final_losses(self) -> dict[str, float]:
        return dict(self.history[-1])


def train_network(
    data: PolicyDataset,
    seed: int,
    params: TrainParams = TrainParams(),
    progress: Callable[[int], None] | None = None,
) -> TrainResult:
    """A `PolicyNetwork` trained on ``data`` with Adam, reproducibly from ``seed``.

    ``progress(1)`` is called after every batch.
    """
    if seed < 0:
        raise InvalidParameterError(f"seed must be >= 0, got {seed}")
    if data.value_maps.shape[1] != params.network.grid_size:
        raise InvalidParameterError(
            f"heatmaps are {data.value_maps.shape[1]} cells wide but the network decodes"
            f" {params.network.grid_size}"
        )
    threads = torch.get_num_threads()
    torch.set_num_threads(params.threads)
    try:
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        net = PolicyNetwork(params.network)
        states = torch.from_numpy(data.states).float()
        actions = torch.from_numpy(data.actions).float()
        approach = torch.from_numpy(data.approach).float()
        pick = torch.from_numpy(data.pick).float()
        map_index = torch.from_numpy(data.map_index)
        maps = torch.from_numpy(data.value_maps).float()
        opt = torch.optim.Adam(net.parameters(), lr=params.learning_rate)
        n = len(data)
        n_batches = math.ceil(n / params.batch_size)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt,
            T_max=params.epochs * n_batches,
            eta_min=params.learning_rate * params.final_lr_fraction,
        )
        history = []
        for _ in range(params.epochs):
            order = torch.randperm(n, generator=gen)
            sums = dict.fromkeys(("total", "action", "rotation", "approach", "value"), 0.0)
            for b in range(n_batches):
                idx = order[b * params.batch_size : (b + 1) * params.batch_size]
                batch_states = states[idx]
                z = net.latent(batch_states)
                act = net.actions_from_latent(z, batch_states)
                l_act = ((act[:, 0:2] - actions[idx, 0:2]) ** 2).sum(1).mean()
                l_rot = ((act[:, 2:4] - actions[idx, 2:4]) ** 2).sum(1).mean()
                m = pick[idx]
                err = ((net.approach(z, batch_states) - approach[idx]) ** 2).sum(1)
                l_app = (err * m).sum() / m.sum().clamp(min=1.0)
                k = min(params.value_batch, len(idx))
                v_pred = net.value_map(z[:k])
                l_val = ((v_pred - maps[map_index[idx[:k]]]) ** 2).mean()
                loss = (
                    l_act
                    + params.rotation_weight * l_rot
                    + params.approach_weight * l_app
                    + params.value_weight * l_val
                )
                opt.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                opt.step()
                sched.step()
                w = len(idx) / n
                for key, value in (
                    ("total", loss),
                    ("action", l_act),
                    ("rotation", l_rot),
                    ("approach", l_app),
                    ("value", l_val),
                ):
                    sums[key] += float(value.detach()) * w
                if progress is not None:
                    progress(1)
            history.append(sums)
        net.eval()
        return TrainResult(net, tuple(history))
    finally:
        torch.set_num_threads(threads)


# ----------------------------------------------------------------------------- weights


def weights_payload(network: PolicyNetwork, metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The dictionary a weights file holds (write it with ``torch.save``)."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": asdict(network.config),
        "state_dict": {k: v.detach().float().clone() for k, v in network.state_dict().items()},
        "metadata": dict(metadata),
    }


def policy_from_payload(payload: object, source: str) -> NetworkPolicy:
    """The policy a weights payload describes; `WeightsError` naming ``source`` if it is bad."""
    if not isinstance(payload, dict):
        raise WeightsError(f"{source}: not an ngsc policy weights file (no dictionary inside)")
    if payload.get("format") != FORMAT:
        raise WeightsError(
            f"{source}: not an ngsc policy weights file (format {payload.get('format')!r},"
            f" expected {FORMAT!r})"
        )
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise WeightsError(
            f"{source}: weights format version {version!r}, this ngsc reads version"
            f" {FORMAT_VERSION}; retrain with `study train-policy`"
        )
    try:
        config = NetworkConfig(**payload["config"])
    except (KeyError, TypeError, InvalidParameterError) as e:
        raise WeightsError(f"{source}: bad network configuration: {e}") from e
    state = payload.get("state_dict")
    if not isinstance(state, dict):
        raise WeightsError(f"{source}: no state_dict")
    network = PolicyNetwork(config)
    expected = network.state_dict()
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    if missing or extra:
        raise WeightsError(
            f"{source}: tensors do not match the network: missing {missing}, unexpected {extra}"
        )
    for key, tensor in expected.items():
        got = state[key]
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(tensor.shape):
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise WeightsError(
                f"{source}: tensor {key!r} has shape {shape}, expected {tuple(tensor.shape)}"
            )
        if not bool(torch.isfinite(got).all()):
            raise WeightsError(f"{source}: tensor {key!r} holds non-finite values")
    network.load_state_dict(state)
    network.eval()
    metadata = payload.get("metadata")
    return NetworkPolicy(network, metadata if isinstance(metadata, dict) else {})


def load_policy(path: str | Path) -> NetworkPolicy:
    """The `NetworkPolicy` in the weights file at ``path``.

    Raises `WeightsError`, naming the file, when it is missing, truncated or
    not readable, or does not match this network (format, version,
    architecture, tensor shapes).
    """
    return _read_weights(Path(path))[0]


def _read_weights(path: Path) -> tuple[NetworkPolicy, str]:
    """The policy in the weights file at ``path`` and the SHA-256 of the bytes it was read from."""
    if not path.is_file():
        raise WeightsError(
            f"policy weights file {path} does not exist; train one with `study train-policy`"
        )
    try:
        data = path.read_bytes()
    except OSError as e:
        raise WeightsError(f"policy weights file {path} is not readable ({e.strerror})") from e
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
        raise WeightsError(
            f"policy weights file {path} is truncated or not a torch weights file"
            f" ({str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__})"
        ) from e
    return policy_from_payload(payload, str(path)), hashlib.sha256(data).hexdigest()


def inference_path(path: str | Path) -> Path:
    """The numpy inference file of the weights file at ``path``: the same name, ``.npz``."""
    return Path(path).with_suffix(".npz")


def export_inference_weights(path: str | Path) -> Path:
    """Write the numpy inference file (`ngsc.inference`) of the weights file at ``path``; its path.

    The file goes beside the weights file (`inference_path`), with the
    SHA-256 of the bytes read, so that `ngsc.inference.load_policy` refuses
    it once the weights file changes. Raises `WeightsError` like
    `load_policy`.
    """
    path = Path(path)
    if inference_path(path) == path:
        raise WeightsError(f"{path}: a weights file cannot end in .npz (its inference file does)")
    policy, sha256 = _read_weights(path)
    arrays: dict[str, inference.Float32Array] = {}
    for name, (weight, bias) in zip(inference.LAYERS, network_layers(policy.network), strict=True):
        arrays[f"{name}.weight"] = weight
        arrays[f"{name}.bias"] = bias
    return inference.write_inference_weights(
        inference_path(path),
        arrays,
        asdict(policy.network.config),
        policy.metadata,
        path,
        sha256,
    )


def default_weights_path() -> Path:
    """Where the shipped weights are: ``ngsc/weights/policy.pt`` inside the package."""
    return Path(str(resources.files("ngsc") / "weights" / DEFAULT_WEIGHTS))


@functools.cache
def load_default_policy() -> NetworkPolicy:
    """The network policy trained and shipped with the package (offline), with its torch module.

    Loaded once per process and shared: `NetworkPolicy.actions` is a pure
    function of its input, so every controller can use the same instance.
    What runs trials uses `ngsc.inference.load_default_policy` instead (the
    same actions, without torch).
    """
    return load_policy(default_weights_path())
