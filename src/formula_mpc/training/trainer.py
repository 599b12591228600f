"""Two-stage training of the neural CBF (paper IV-C): ``train(config, out_dir) -> report``.

Stage 1 fits the network to uniform samples over the workspace with the loss of
:mod:`formula_mpc.training.loss` plus the regression term toward the analytic barrier;
stage 2 fine-tunes it on (robot, circle) pairs near the safe-set boundary that the
analytic CLF+CBF-QP controller visited in closed-loop runs of ``paper-2``, ``paper-4`` and
``paper-8``, mixed with a replay fraction of stage-1 samples. Both use Adam (lr 1e-3) on
mini-batches of 512.

The weights are written only if the certificate of
:mod:`formula_mpc.barriers.certificate` proves, over the whole declared domain, that the
network never calls an unsafe point safe (and is not vacuous); otherwise :func:`train`
writes the report as ``rejected.json``, no weights, and raises
:class:`~formula_mpc.barriers.certificate.CertificateError`.

Reproducibility: every random draw comes from generators seeded from ``config.seed``
(``numpy.random.SeedSequence`` for the samples and batch order, a ``torch.Generator`` for
the initial weights); training runs in float32 with ``torch.use_deterministic_algorithms``
and a fixed thread count (``config.threads``), both restored afterwards. The same config
gives the same weights bit for bit on the same machine and torch build.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from formula_mpc.barriers.certificate import CertificateError, certify
from formula_mpc.barriers.neural import NeuralBarrier
from formula_mpc.barriers.weights_file import read_safetensors, sha256_file
from formula_mpc.config import TrainConfig, config_to_dict
from formula_mpc.run_output import output_dir
from formula_mpc.training.data import PairData, closed_loop_pairs, stage2_pool, uniform_pairs
from formula_mpc.training.loss import LOSS_TERMS, Batch, loss_terms, total_loss
from formula_mpc.training.model import NeuralCBF, export_tensors, save_weights, weights_metadata
from formula_mpc.training.validation import (
    classification_summary,
    plot_level_sets,
    validation_report,
)

DTYPE = torch.float32
"""Training precision; the exported weights are float64."""
FIGURE_NAME = "neural_cbf_levelsets.png"
"""File name of the level-set figure written next to the weights."""
REJECTED_NAME = "rejected.json"
"""File name of the report written instead of the weights when the certificate fails."""
ARCHITECTURE = (
    "features (||p - c||^2, r) -> fixed affine map -> 64 -> 64 -> 1 MLP, SiLU, linear "
    "output, times L^2 (formula_mpc.training.model)"
)
"""The network as the sidecar describes it."""
_POSTFIX_EVERY = 50


@dataclass(frozen=True)
class TrainReport:
    """What :func:`train` wrote and measured.

    Attributes:
        weights: The safetensors weights file.
        sidecar: The JSON sidecar (config, seeds, sha256, validation, certificate,
            timings).
        figure: The level-set PNG.
        sha256: Hex sha256 of the weights file.
        validation: The validation report (:mod:`formula_mpc.training.validation`).
        certificate: The certificate (:meth:`Certificate.to_dict`), passed.
        timings: Seconds spent per phase (``stage1``, ``stage2``, ``data``, ...) [s].
        losses: Mean unweighted loss terms over the last 10% of each stage's steps.
        data_seeds: Every seed the samples and runs were drawn from.
    """

    weights: Path
    sidecar: Path
    figure: Path
    sha256: str
    validation: dict[str, Any]
    certificate: dict[str, Any]
    timings: dict[str, float]
    losses: dict[str, dict[str, float]]
    data_seeds: dict[str, Any]


@contextmanager
def deterministic_torch(threads: int) -> Iterator[None]:
    """Deterministic kernels and a fixed thread count inside the block, restored after."""
    old_threads = torch.get_num_threads()
    old_deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(old_deterministic)
        torch.set_num_threads(old_threads)


def data_seeds(config: TrainConfig) -> dict[str, Any]:
    """Seeds of every random stream, derived from ``config.seed``."""
    stage1, heldout, jitter, batches, init = (
        int(s) for s in np.random.SeedSequence(config.seed).generate_state(5)
    )
    return {
        "seed": config.seed,
        "stage1_samples": stage1,
        "heldout_samples": heldout,
        "stage2_jitter": jitter,
        "batch_order": batches,
        "weight_init": init,
        "stage2_layouts": {name: list(config.stage2_seeds) for name in config.stage2_scenarios},
        "heldout_layouts": {name: list(config.heldout_seeds) for name in config.stage2_scenarios},
    }


def _tensors(data: PairData) -> dict[str, torch.Tensor]:
    return {f.name: torch.as_tensor(getattr(data, f.name), dtype=DTYPE) for f in fields(Batch)}


def _batch(pool: dict[str, torch.Tensor], index: torch.Tensor) -> Batch:
    return Batch(**{name: tensor[index] for name, tensor in pool.items()})


def _merge(a: Batch, b: Batch) -> Batch:
    return Batch(
        **{f.name: torch.cat([getattr(a, f.name), getattr(b, f.name)]) for f in fields(Batch)}
    )


def run_stage(
    model: NeuralCBF,
    draw: Callable[[], Batch],
    steps: int,
    config: TrainConfig,
    regression_weight: float,
    desc: str,
    progress: bool,
) -> dict[str, float]:
    """One stage: ``steps`` Adam steps (fresh optimizer, cosine-decayed step size).

    Args:
        model: Trained in place.
        draw: Returns the next mini-batch.
        steps: Number of steps.
        config: Loss settings and learning rates.
        regression_weight: Weight of the regression term in this stage.
        desc: Progress bar label.
        progress: Show the bar with the running (EMA) loss terms.

    Returns:
        Mean unweighted loss terms over the last 10% of the steps.
    """
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=max(steps, 1), eta_min=config.final_learning_rate
    )
    tail = max(1, steps // 10)
    sums = dict.fromkeys(LOSS_TERMS, 0.0)
    running: dict[str, float] = {}
    bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False, mininterval=0.5)
    for step in bar:
        terms = loss_terms(model, draw(), config)
        loss = total_loss(terms, config, regression_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        values = {name: float(t.detach()) for name, t in terms.items()}
        running = {k: 0.98 * running.get(k, v) + 0.02 * v for k, v in values.items()}
        if step >= steps - tail:
            for name in LOSS_TERMS:
                sums[name] += values[name]
        if progress and step % _POSTFIX_EVERY == 0:
            bar.set_postfix({k: f"{v:.2e}" for k, v in running.items()}, refresh=False)
    bar.close()
    return {name: total / tail for name, total in sums.items()} if steps else {}


def train(config: TrainConfig, out_dir: str | Path, *, progress: bool = True) -> TrainReport:
    """Train the neural CBF in two stages, certify it, and write weights, sidecar and figure.

    Args:
        config: Every setting (:class:`~formula_mpc.config.TrainConfig`).
        out_dir: Folder for ``default.safetensors``, ``default.json`` and
            ``neural_cbf_levelsets.png`` (created if needed).
        progress: Show tqdm progress bars with the running loss terms.

    Returns:
        Paths, sha256, validation figures, certificate, timings and final loss terms.

    Raises:
        CertificateError: when the certificate fails; ``rejected.json`` then holds the
            report and no weights file is written (an earlier one is left as it was).
    """
    out = output_dir(out_dir)
    seeds = data_seeds(config)
    timings: dict[str, float] = {}
    losses: dict[str, dict[str, float]] = {}
    start = time.perf_counter()
    with deterministic_torch(config.threads):
        tic = time.perf_counter()
        pool1 = uniform_pairs(
            config, config.stage1_samples, np.random.default_rng(seeds["stage1_samples"])
        )
        visited = closed_loop_pairs(config, config.stage2_seeds)
        pool2 = stage2_pool(config, visited, np.random.default_rng(seeds["stage2_jitter"]))
        heldout = uniform_pairs(
            config, config.heldout_samples, np.random.default_rng(seeds["heldout_samples"])
        )
        timings["data"] = time.perf_counter() - tic

        generator = torch.Generator().manual_seed(seeds["weight_init"])
        model = NeuralCBF(config, generator, dtype=DTYPE)
        order = torch.Generator().manual_seed(seeds["batch_order"])
        tensors1 = _tensors(pool1)
        n1 = len(pool1)

        def draw_stage1(size: int = config.batch_size) -> Batch:
            return _batch(tensors1, torch.randint(n1, (size,), generator=order))

        tic = time.perf_counter()
        losses["stage1"] = run_stage(
            model,
            draw_stage1,
            config.stage1_steps,
            config,
            config.regression_weight,
            "stage 1",
            progress,
        )
        timings["stage1"] = time.perf_counter() - tic
        stage1_barrier = NeuralBarrier.from_tensors(export_tensors(model), weights_metadata(config))
        after_stage1 = classification_summary(config, stage1_barrier, heldout)

        tensors2 = _tensors(pool2)
        n2 = len(pool2)
        n_replay = (
            round(config.stage2_replay_fraction * config.batch_size) if n2 else config.batch_size
        )

        def draw_stage2() -> Batch:
            replay = draw_stage1(n_replay)
            if n_replay == config.batch_size:
                return replay
            index = torch.randint(n2, (config.batch_size - n_replay,), generator=order)
            return _merge(_batch(tensors2, index), replay)

        tic = time.perf_counter()
        losses["stage2"] = run_stage(
            model,
            draw_stage2,
            config.stage2_steps,
            config,
            config.stage2_regression_weight,
            "stage 2",
            progress,
        )
        timings["stage2"] = time.perf_counter() - tic

    weights = out / "default.safetensors"
    staged = out / ".default.safetensors.tmp"
    save_weights(model, config, staged)
    sha = sha256_file(staged)
    tensors, metadata = read_safetensors(staged)
    barrier = NeuralBarrier.from_tensors(tensors, metadata, source=str(weights), sha256=sha)

    tic = time.perf_counter()
    certificate = certify(barrier, config.domain(), resolution=config.certificate_resolution)
    timings["certificate"] = time.perf_counter() - tic
    tic = time.perf_counter()
    runs = closed_loop_pairs(config, config.heldout_seeds)
    validation = validation_report(config, barrier, heldout, runs)
    validation["after_stage1"] = after_stage1
    timings["validation"] = time.perf_counter() - tic
    timings["total"] = time.perf_counter() - start

    record = {
        "format": metadata["format"],
        "version": metadata["version"],
        "weights_file": weights.name,
        "sha256": sha,
        "architecture": ARCHITECTURE,
        "robot_radius": config.robot.radius,
        "clearance": config.clearance,
        "certificate": certificate.to_dict(),
        "train_config": config_to_dict(config),
        "data_seeds": seeds,
        "data_sizes": {
            "stage1": len(pool1),
            "stage2": len(pool2),
            "stage2_visited": len(visited),
            "heldout_samples": len(heldout),
            "heldout_pairs": len(runs),
        },
        "data_sha256": {
            "stage1": pool1.fingerprint(),
            "stage2_visited": visited.fingerprint(),
            "heldout_samples": heldout.fingerprint(),
            "heldout_pairs": runs.fingerprint(),
        },
        "losses": losses,
        "validation": validation,
        "timings_s": timings,
        "figure": FIGURE_NAME,
        "environment": {
            "torch": torch.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
            "machine": platform.machine(),
        },
    }
    if not certificate.passed:
        staged.unlink()
        rejected = out / REJECTED_NAME
        record["weights_file"] = None
        rejected.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        raise CertificateError(
            f"trained weights not written: certificate {certificate.reason}; report in {rejected}"
        )
    staged.replace(weights)
    (out / REJECTED_NAME).unlink(missing_ok=True)
    figure = plot_level_sets(config, barrier, out / FIGURE_NAME, certificate.safe_clearance)
    sidecar = weights.with_suffix(".json")
    sidecar.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    return TrainReport(
        weights=weights,
        sidecar=sidecar,
        figure=figure,
        sha256=sha,
        validation=validation,
        certificate=record["certificate"],
        timings=timings,
        losses=losses,
        data_seeds=seeds,
    )


__all__ = [
    "ARCHITECTURE",
    "FIGURE_NAME",
    "REJECTED_NAME",
    "TrainReport",
    "data_seeds",
    "deterministic_torch",
    "run_stage",
    "train",
]
