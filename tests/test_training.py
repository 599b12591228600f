"""Neural CBF training: loss pieces against the run-time filter, data, and a small retrain."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from formula_mpc.barriers import DistanceBarrier  # noqa: E402
from formula_mpc.barriers.certificate import CertificateError  # noqa: E402
from formula_mpc.barriers.certified import load_certified  # noqa: E402
from formula_mpc.barriers.neural import NeuralBarrier, sha256_file  # noqa: E402
from formula_mpc.config import BarrierFilterConfig, TrainConfig  # noqa: E402
from formula_mpc.safety_filter import cbf_rows as filter_rows  # noqa: E402
from formula_mpc.safety_filter import project  # noqa: E402
from formula_mpc.training import train  # noqa: E402
from formula_mpc.training.data import (  # noqa: E402
    cbf_rows_batch,
    closed_loop_pairs,
    surface_gap,
    uniform_pairs,
)
from formula_mpc.training.loss import (  # noqa: E402
    Batch,
    barrier_derivatives,
    cbf_rows,
    loss_terms,
    project_one_row,
)
from formula_mpc.training.model import NeuralCBF  # noqa: E402
from formula_mpc.training.trainer import (  # noqa: E402
    REJECTED_NAME,
    _tensors,
    deterministic_torch,
)

SMALL = TrainConfig.small()

# Stated bound for the small() retrain. Measured on the 2-core development VM
# (2026-12-20): held-out accuracy in the certified domain 99.6 %, no false-safe sample,
# certificate passed with safe clearance 7.1 cm (docs/neural_cbf.md).
SMALL_HELDOUT_ACCURACY = 0.98


def _batch(config: TrainConfig, n: int = 64, seed: int = 0) -> Batch:
    data = uniform_pairs(config, n, np.random.default_rng(seed))
    return Batch(
        **{k: v.to(torch.float64) for k, v in _tensors(data).items()}  # type: ignore[arg-type]
    )


def _model(dtype=torch.float64) -> NeuralCBF:
    return NeuralCBF(SMALL, torch.Generator().manual_seed(1), dtype=dtype)


def test_projection_matches_the_filter_qp_for_one_row() -> None:
    rng = np.random.default_rng(0)
    weights = np.array([1.0, BarrierFilterConfig().input_weight_omega])
    lower, upper = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    checked = 0
    for _ in range(200):
        A = rng.normal(size=(1, 2))
        b = rng.normal(size=1)
        u_hat = rng.uniform(lower, upper)
        u_check, u0 = project_one_row(
            torch.tensor(u_hat[None]),
            torch.tensor(A),
            torch.tensor(b),
            torch.tensor(lower[None]),
            torch.tensor(upper[None]),
            torch.tensor(weights),
        )
        u_check = u_check.numpy()[0]
        np.testing.assert_allclose(u0.numpy()[0], u_hat)
        if A[0] @ u_hat >= b[0]:
            np.testing.assert_allclose(u_check, u_hat)  # inactive row: unchanged
            continue
        unclipped = np.all((u_check > lower + 1e-9) & (u_check < upper - 1e-9))
        if unclipped:  # the closed form is the exact QP answer when the box is slack
            u_qp, _, _ = project(u_hat, A, b, lower, upper, weights, 1e4)
            np.testing.assert_allclose(u_check, u_qp, atol=1e-7)
            np.testing.assert_allclose(A[0] @ u_check, b[0], atol=1e-9)
            checked += 1
    assert checked > 20


def test_projection_is_differentiable() -> None:
    weights = torch.tensor([1.0, 0.001], dtype=torch.float64)
    lower = torch.tensor([[-1.0, -2.0]], dtype=torch.float64)
    upper = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    u_hat = torch.tensor([[0.3, 0.0]], dtype=torch.float64)

    def f(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return project_one_row(u_hat, A, b, lower, upper, weights)[0]

    A = torch.tensor([[0.8, 0.5]], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([0.6], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (A, b))


def test_torch_and_numpy_rows_match_the_safety_filter() -> None:
    config = SMALL
    data = uniform_pairs(config, 32, np.random.default_rng(3))
    data = dataclasses.replace(
        data,
        other_velocity=np.random.default_rng(4).normal(0, 0.3, (32, 2)),
        share=np.where(np.arange(32) % 2 == 0, 1.0, 0.5),
    )
    barrier = DistanceBarrier(config.robot.radius, config.clearance)
    values = barrier.evaluate(data.positions, data.circles)
    a1, a2 = config.filter.alpha1, config.filter.alpha2
    A_np, b_np = cbf_rows_batch(
        values, data.heading, data.speed, data.other_velocity, data.share, a1, a2
    )
    batch = Batch(**{k: v.to(torch.float64) for k, v in _tensors(data).items()})
    A_t, b_t = cbf_rows(
        batch,
        torch.tensor(values.h),
        torch.tensor(values.grad),
        torch.tensor(values.hess),
        a1,
        a2,
    )
    checked = 0
    for i in range(32):
        state = np.array([*data.positions[i], data.heading[i], data.speed[i]])
        A_ref, b_ref = filter_rows(
            state,
            values.h[i : i + 1],
            values.grad[i : i + 1],
            values.hess[i : i + 1],
            data.other_velocity[i : i + 1],
            data.share[i : i + 1],
            a1,
            a2,
        )
        np.testing.assert_allclose(A_np[i], A_ref[0], atol=1e-12)
        np.testing.assert_allclose(b_np[i], b_ref[0], atol=1e-12)
        np.testing.assert_allclose(A_t[i].numpy(), A_ref[0], atol=1e-6)
        velocity = data.speed[i] * np.array([np.cos(data.heading[i]), np.sin(data.heading[i])])
        h_dot = values.grad[i] @ (velocity - data.other_velocity[i])
        if h_dot + a1 * values.h[i] >= 0:  # the loss keeps the fixed rates (loss.cbf_rows)
            np.testing.assert_allclose(b_t[i].numpy(), b_ref[0], atol=1e-6)
            checked += 1
    assert checked >= 8


def test_autograd_hessian_matches_functional_hessian() -> None:
    model = _model()
    p = torch.tensor([[1.0, 2.0], [3.0, 0.5]], dtype=torch.float64)
    c = torch.tensor([[1.4, 2.2, 0.2], [2.0, 1.0, 0.3]], dtype=torch.float64)
    h, grad, hess = barrier_derivatives(model, p, c)
    for i in range(2):
        ref = torch.autograd.functional.hessian(
            lambda q, i=i: model(q[None], c[i : i + 1])[0], p[i]
        )
        torch.testing.assert_close(hess[i], ref)
    assert grad.shape == (2, 2) and h.shape == (2,)


def test_loss_terms_are_finite_and_differentiable() -> None:
    model = _model()
    terms = loss_terms(model, _batch(SMALL, 256), SMALL)
    assert set(terms) == {"safe", "unsafe", "cbf", "control", "regression"}
    total = sum(terms.values())
    total.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    assert all(float(t.detach()) >= 0 for t in terms.values())


def test_hinge_terms_vanish_for_a_margin_classifier() -> None:
    class Exact(torch.nn.Module):
        def forward(self, positions: torch.Tensor, circles: torch.Tensor) -> torch.Tensor:
            h = ((positions - circles[:, :2]) ** 2).sum(-1)
            return h - (0.1 + circles[:, 2] + SMALL.clearance) ** 2

    batch = _batch(SMALL, 512)
    terms = loss_terms(Exact(), batch, SMALL)  # type: ignore[arg-type]
    assert float(terms["regression"].detach()) < 1e-10
    # Only samples with |h_true| < gamma contribute to the hinge terms.
    near = float((batch.h_true.abs() < SMALL.gamma).double().mean())
    assert float((terms["safe"] + terms["unsafe"]).detach()) <= SMALL.gamma * near + 1e-12


def test_uniform_pairs_are_seeded_and_labelled() -> None:
    a = uniform_pairs(SMALL, 1000, np.random.default_rng(5))
    b = uniform_pairs(SMALL, 1000, np.random.default_rng(5))
    for field in dataclasses.fields(a):
        np.testing.assert_array_equal(getattr(a, field.name), getattr(b, field.name))
    gap = surface_gap(a.positions, a.circles, SMALL.robot.radius)
    np.testing.assert_array_equal(a.h_true >= 0, gap >= SMALL.clearance)
    assert np.all(a.lower <= a.upper)
    near = np.abs(gap - SMALL.clearance) <= SMALL.boundary_band
    assert near.mean() >= SMALL.boundary_fraction


def test_closed_loop_pairs_contain_obstacles_and_moving_neighbours() -> None:
    config = dataclasses.replace(SMALL, max_duration=2.0)
    pairs = closed_loop_pairs(config, (0,), ("paper-2",))
    neighbours = pairs.share == 0.5
    assert neighbours.any() and (~neighbours).any()
    np.testing.assert_allclose(pairs.circles[neighbours, 2], config.robot.radius)
    assert np.all(pairs.other_velocity[~neighbours] == 0)
    assert np.all(pairs.h_true > -1e-9)  # the analytic controller kept every pair safe


def test_deterministic_torch_restores_global_settings() -> None:
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    with deterministic_torch(1):
        assert torch.get_num_threads() == 1
        assert torch.are_deterministic_algorithms_enabled()
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == deterministic


TINY = dataclasses.replace(
    SMALL,
    stage1_steps=40,
    stage1_samples=4096,
    stage2_steps=10,
    max_duration=1.0,
    heldout_samples=2000,
    grid_radii=(0.2,),
)


def _refused(config: TrainConfig, out: Path) -> dict:
    with pytest.raises(CertificateError, match="trained weights not written"):
        train(config, out, progress=False)
    assert not (out / "default.safetensors").exists()
    assert not list(out.glob(".*.tmp"))
    return json.loads((out / REJECTED_NAME).read_text())


def test_under_trained_weights_are_refused_and_not_written(tmp_path: Path) -> None:
    record = _refused(TINY, tmp_path)
    assert record["weights_file"] is None
    assert record["certificate"]["passed"] is False
    assert record["certificate"]["reason"]


def test_training_is_bit_for_bit_reproducible(tmp_path: Path) -> None:
    first = _refused(TINY, tmp_path / "a")
    second = _refused(TINY, tmp_path / "b")
    assert first["sha256"] == second["sha256"]
    other = _refused(dataclasses.replace(TINY, seed=1), tmp_path / "c")
    assert other["sha256"] != first["sha256"]


@pytest.fixture(scope="module")
def small_report(tmp_path_factory: pytest.TempPathFactory):
    return train(SMALL, tmp_path_factory.mktemp("small"), progress=False)


def test_small_training_writes_weights_sidecar_and_figure(small_report) -> None:
    assert small_report.figure.is_file() and small_report.figure.stat().st_size > 10_000
    info = json.loads(small_report.sidecar.read_text())
    assert info["sha256"] == sha256_file(small_report.weights) == small_report.sha256
    assert TrainConfig.from_dict(info["train_config"]) == SMALL
    assert info["data_seeds"]["stage2_layouts"] == {"paper-2": [0]}
    assert info["certificate"]["sha256"] == small_report.sha256
    barrier = NeuralBarrier.load(small_report.weights)
    assert barrier.clearance == pytest.approx(SMALL.clearance)


def test_small_training_is_certified_and_reloads_with_its_certificate(small_report) -> None:
    certificate = small_report.certificate
    assert certificate["passed"]
    assert certificate["safe_clearance"] >= SMALL.safety_distance
    assert certificate["unsafe_clearance"] <= SMALL.live_clearance
    network, proof = load_certified(small_report.weights)
    assert proof.safe_clearance == pytest.approx(certificate["safe_clearance"], abs=1e-12)
    assert network.sha256 == small_report.sha256


def test_small_training_meets_the_stated_validation_bounds(small_report) -> None:
    heldout = small_report.validation["heldout"]["domain"]
    assert heldout["false_safe"] == 0
    assert heldout["min_gap_where_safe"] >= SMALL.safety_distance
    assert heldout["accuracy"] >= SMALL_HELDOUT_ACCURACY
    level = small_report.validation["level_set"]
    # The certificate's box bound is within one root cell's slope of the sampled level set.
    assert small_report.certificate["safe_clearance"] <= level["min_clearance"] + 1e-9
    runs = small_report.validation["trajectories"]
    assert runs["pairs"] > 0
    assert 0.0 <= runs["all"]["infeasible_rate"] <= 0.05


def test_formula_train_exits_1_with_one_line_when_the_certificate_refuses(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import formula_mpc.training as training
    from formula_mpc.cli import main

    monkeypatch.setattr(
        training, "train", lambda config, out, progress: train(TINY, out, progress=False)
    )
    assert main(["train", "--out", str(tmp_path), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained weights not written" in err[0]
    assert (tmp_path / REJECTED_NAME).is_file() and not (tmp_path / "default.safetensors").exists()
