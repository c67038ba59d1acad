"""``study train-policy``: demonstrations, MaxEnt IOC and the policy network, from a seed.

The pipeline (`train_policy_weights`):

1. the trajectory optimizer (`ngsc.trajopt`) makes pick-and-place
   demonstrations on ``--environments`` random environments;
2. MaxEnt IOC (`ngsc.ioc`) learns the cost weights from ``--ioc-demos`` of
   them, and soft value iteration gives V(s) for every distinct
   (obstacle, goal) pair;
3. the network (`ngsc.network`) is trained with the multi-loss;
4. the weights and their metadata (seed, data size, final losses, version)
   are written to ``--out`` (torch), its metadata to ``<out>.json``, and the
   numpy inference file that trials read (`ngsc.inference`) beside it, with
   the ``.npz`` suffix.

``--export-only`` writes only the inference file, from the weights already
at ``--out`` (after a weights file was replaced by hand, whose old export
`ngsc.inference.load_policy` now refuses as stale).

Everything follows from ``--seed``: the same seed on the same machine gives
the same losses. Register it in the main CLI with
``app.command("train-policy")(train_policy.train_policy)``.

Example (the shipped weights; about 4 minutes on an idle 2-core machine)::

    study train-policy --seed 0 --workers 2 --out ngsc/weights/policy.pt

A quick run::

    study train-policy --seed 1 --environments 20 --epochs 2 --out /tmp/policy.pt

The shipped inference file again, from the shipped weights::

    study train-policy --export-only --out ngsc/weights/policy.pt
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

import ngsc
from ngsc import ioc, network, trajopt
from study.cli.common import fail

app = typer.Typer(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


@dataclass(frozen=True)
class PipelineParams:
    """Sizes of the training pipeline."""

    n_environments: int = 1000
    n_ioc_demos: int = 240
    #: processes for the demonstrations (the data do not depend on it)
    workers: int = 1
    demos: trajopt.DemoParams = trajopt.DemoParams()
    ioc: ioc.IOCParams = ioc.IOCParams()
    train: network.TrainParams = network.TrainParams()


@dataclass(frozen=True)
class PipelineResult:
    network: network.PolicyNetwork
    metadata: dict[str, Any]


ProgressFactory = Callable[[str, int], Callable[[int], None]]


def _no_progress(_label: str, _total: int) -> Callable[[int], None]:
    return lambda _n: None


def train_policy_weights(
    seed: int, params: PipelineParams, progress: ProgressFactory = _no_progress
) -> PipelineResult:
    """The trained network and its metadata; writes nothing.

    ``progress(label, total)`` returns the callback that advances one stage's bar.
    """
    t0 = time.perf_counter()
    envs, demos, rejected = trajopt.generate_demonstrations(
        params.n_environments,
        seed,
        params.demos,
        progress("demonstrations", params.n_environments),
        workers=params.workers,
    )
    if not demos:
        raise ngsc.InvalidParameterError("the trajectory optimizer produced no demonstration")
    t_demos = time.perf_counter() - t0

    # IOC on an evenly spread subset; V(s) for every distinct (obstacle, goal).
    pick_every = max(1, len(demos) // params.n_ioc_demos)
    ioc_demos = demos[::pick_every][: params.n_ioc_demos]
    batch = ioc.IOCBatch.from_trajectories(
        [d.waypoints for d in ioc_demos],
        np.array([d.goal for d in ioc_demos]),
        np.array([d.obstacle for d in ioc_demos]),
        params.ioc,
    )
    learned = ioc.learn_weights(
        batch, params.ioc, progress=progress("MaxEnt IOC", params.ioc.epochs)
    )
    uniform = ioc.learn_weights(batch, params.ioc, active=(True, False, False, False))
    ll_learned = float(np.mean(ioc.log_likelihoods(learned.weights, batch, params.ioc)))
    ll_uniform = float(np.mean(ioc.log_likelihoods(uniform.weights, batch, params.ioc)))
    keys: dict[tuple[float, float, float, float], int] = {}
    map_index = np.empty(len(demos), dtype=np.int64)
    for k, d in enumerate(demos):
        key = (float(d.obstacle[0]), float(d.obstacle[1]), float(d.goal[0]), float(d.goal[1]))
        map_index[k] = keys.setdefault(key, len(keys))
    pairs = np.array(list(keys))
    maps = ioc.value_maps(learned.weights, pairs[:, 0:2], pairs[:, 2:4], params.ioc)
    maps = _pool(maps, params.train.network.grid_size)
    t_ioc = time.perf_counter() - t0 - t_demos

    data = network.build_dataset(demos, maps, map_index, np.random.default_rng([seed, 1]))
    n_batches = math.ceil(len(data) / params.train.batch_size)
    result = network.train_network(
        data, seed, params.train, progress("training", params.train.epochs * n_batches)
    )
    t_train = time.perf_counter() - t0 - t_demos - t_ioc
    metadata: dict[str, Any] = {
        "ngsc_version": ngsc.__version__,
        "torch_version": str(torch.__version__),
        "seed": seed,
        "n_environments": len(envs),
        "n_demonstrations": len(demos),
        "n_rejected_demonstrations": rejected,
        "n_samples": len(data),
        "n_value_maps": len(pairs),
        "value_scale": data.value_scale,
        "ioc_weights": dict(zip(ioc.FEATURE_NAMES, learned.weights.tolist(), strict=True)),
        "ioc_log_likelihood_learned": ll_learned,
        "ioc_log_likelihood_uniform": ll_uniform,
        "final_losses": result.final_losses,
        "loss_history": [dict(h) for h in result.history],
        "seconds": {"demonstrations": t_demos, "ioc": t_ioc, "training": t_train},
        "params": _jsonable(asdict(params)),
    }
    return PipelineResult(result.network, _jsonable(metadata))


def _pool(maps: np.ndarray, size: int) -> np.ndarray:
    """Heatmaps (M, n, n) averaged over blocks down to (M, size, size)."""
    n = maps.shape[1]
    if n % size:
        raise ngsc.InvalidParameterError(
            f"the IOC grid ({n}) must be a multiple of the network's heatmap ({size})"
        )
    f = n // size
    out: np.ndarray = maps.reshape(-1, size, f, size, f).mean(axis=(2, 4))
    return out


def _jsonable(value: Any) -> Any:
    """``value`` with tuples as lists, so the metadata survives a JSON round trip."""
    return json.loads(json.dumps(value))


def write_weights(path: Path, result: PipelineResult) -> int:
    """Write the weights file, ``<path>.json`` (its metadata, to read) and its inference file.

    Returns the weights file's size in bytes. The inference file
    (`ngsc.network.export_inference_weights`) is exported from the file just
    written, so it holds exactly what a later `ngsc.network.load_policy` reads.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(network.weights_payload(result.network, result.metadata), tmp)
    tmp.replace(path)
    path.with_suffix(path.suffix + ".json").write_text(
        json.dumps(result.metadata, indent=2, sort_keys=True) + "\n"
    )
    network.export_inference_weights(path)
    return path.stat().st_size


@contextmanager
def _rich_progress(console: Console) -> Iterator[ProgressFactory]:
    columns = (
        TextColumn("{task.description:<16}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console, transient=False) as bar:

        def factory(label: str, total: int) -> Callable[[int], None]:
            task = bar.add_task(label, total=total)
            return lambda n: bar.advance(task, n)

        yield factory


@app.command()
def train_policy(
    out: Annotated[
        Path, typer.Option("--out", help="Weights file to write.", dir_okay=False)
    ] = Path("policy.pt"),
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of everything.")] = 0,
    environments: Annotated[
        int, typer.Option("--environments", min=1, help="Random training environments.")
    ] = PipelineParams.n_environments,
    ioc_demos: Annotated[
        int, typer.Option("--ioc-demos", min=1, help="Demonstrations the IOC learns from.")
    ] = PipelineParams.n_ioc_demos,
    epochs: Annotated[
        int, typer.Option("--epochs", min=1, help="Training epochs.")
    ] = network.TrainParams.epochs,
    ioc_epochs: Annotated[
        int, typer.Option("--ioc-epochs", min=1, help="MaxEnt IOC gradient steps.")
    ] = ioc.IOCParams.epochs,
    workers: Annotated[
        int, typer.Option("--workers", min=1, help="Processes for the demonstrations.")
    ] = 1,
    export_only: Annotated[
        bool,
        typer.Option(
            "--export-only",
            help="Train nothing: write the numpy inference file (.npz) of the weights at --out.",
        ),
    ] = False,
) -> None:
    """Generate demonstrations, learn V(s) by MaxEnt IOC, train the policy network.

    Reproducible from the seed; writes the weights, a .json of their metadata and the
    numpy inference file (.npz) that trials read.

    Example: study train-policy --seed 0 --workers 2 --out ngsc/weights/policy.pt
    """
    if network.inference_path(out) == out:
        fail(f"--out {out}: the weights file cannot end in .npz (its inference file does)", 2)
    if export_only:
        try:
            written = network.export_inference_weights(out)
        except (ngsc.Error, OSError) as e:
            fail(f"train-policy --export-only failed: {e}")
        typer.echo(f"wrote {written} from {out}")
        return
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    params = PipelineParams(
        n_environments=environments,
        n_ioc_demos=ioc_demos,
        workers=workers,
        ioc=ioc.IOCParams(epochs=ioc_epochs),
        train=network.TrainParams(epochs=epochs),
    )
    try:
        with _rich_progress(console) as progress:
            result = train_policy_weights(seed, params, progress)
        size = write_weights(out, result)
    except (ngsc.Error, OSError) as e:
        fail(f"train-policy failed: {e}")
    losses = ", ".join(f"{k} {v:.6f}" for k, v in result.metadata["final_losses"].items())
    typer.echo(
        f"wrote {out} ({size / 1e6:.2f} MB) and {network.inference_path(out)}:"
        f" {result.metadata['n_demonstrations']} demonstrations,"
        f" {result.metadata['n_samples']} samples; final losses: {losses}"
    )
