"""The learned barrier's certificate: sound bounds, refusals, and its use at run time."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from formula_mpc.barriers.certificate import CertificateError, Domain, certify
from formula_mpc.barriers.certified import LearnedBarrier, certified_barrier, load_certified
from formula_mpc.barriers.intervals import box_bounds, interval_bounds, slope_bounds
from formula_mpc.barriers.neural import (
    DEFAULT_WEIGHTS,
    TENSOR_SHAPES,
    NeuralBarrier,
    read_safetensors,
    sha256_file,
    write_safetensors,
)
from formula_mpc.config import TrainConfig

DOMAIN = TrainConfig().domain()
RNG = np.random.default_rng(11)


def _random_network(seed: int = 3) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    rng = np.random.default_rng(seed)
    tensors = {name: rng.normal(0.0, 0.5, size=shape) for name, shape in TENSOR_SHAPES.items()}
    tensors["output_scale"] = np.array([4.0])
    metadata = {
        "format": "formula-mpc-neural-cbf",
        "version": "2",
        "robot_radius": "0.1",
        "clearance": "0.06",
    }
    return tensors, metadata


def _copy_default(tmp_path: Path) -> Path:
    path = tmp_path / "w.safetensors"
    shutil.copy(DEFAULT_WEIGHTS, path)
    shutil.copy(DEFAULT_WEIGHTS.with_suffix(".json"), path.with_suffix(".json"))
    return path


def _rewrite(path: Path, tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    """Overwrite the weights and give the sidecar the matching sha256 (a careful forger)."""
    write_safetensors(path, tensors, metadata)
    sidecar = path.with_suffix(".json")
    info = json.loads(sidecar.read_text()) if sidecar.exists() else {}
    info["sha256"] = sha256_file(path)
    sidecar.write_text(json.dumps(info))


def _boxes(n: int) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    d_lo = RNG.uniform(0.0, 2.5, n)
    d_hi = d_lo + RNG.uniform(0.0, 0.3, n)
    r_lo = RNG.uniform(0.05, 0.45, n)
    r_hi = r_lo + RNG.uniform(0.0, 0.05, n)
    return (d_lo**2, d_hi**2), (r_lo, r_hi)


@pytest.mark.parametrize("source", ["default", "random"])
def test_bounds_contain_every_sampled_value_and_slope(source: str) -> None:
    if source == "default":
        network = NeuralBarrier.load()
    else:
        network = NeuralBarrier.from_tensors(*_random_network())
    q, r = _boxes(400)
    low, high = box_bounds(network, q, r)
    plain_low, plain_high = interval_bounds(network, q, r)
    assert np.all(low >= plain_low - 1e-12) and np.all(high <= plain_high + 1e-12)
    (hq_lo, hq_hi), (hr_lo, hr_hi) = slope_bounds(network, q, r)
    for _ in range(20):
        t, u = RNG.random(400), RNG.random(400)
        qs, rs = q[0] + t * (q[1] - q[0]), r[0] + u * (r[1] - r[0])
        h = network.value_at(qs, rs)
        assert np.all(h >= low - 1e-9) and np.all(h <= high + 1e-9)
        out = network.network(qs, rs)
        assert np.all(out.h_q >= hq_lo - 1e-9) and np.all(out.h_q <= hq_hi + 1e-9)
        step = 1e-6
        h_r = (network.value_at(qs, rs + step) - network.value_at(qs, rs - step)) / (2 * step)
        assert np.all(h_r >= hr_lo - 1e-6) and np.all(h_r <= hr_hi + 1e-6)


def test_shipped_weights_are_proved_safe_and_not_vacuous() -> None:
    network, proof = load_certified()
    assert proof.passed, proof.reason
    assert proof.safe_clearance >= DOMAIN.safety_distance
    assert proof.unsafe_clearance <= DOMAIN.live_clearance
    assert proof.sha256 == network.sha256 == sha256_file(DEFAULT_WEIGHTS)
    # What was proved holds at dense samples over the whole domain, the interior included.
    gap = RNG.uniform(-(DOMAIN.robot_radius + 0.5), DOMAIN.max_gap, 200_000)
    radius = RNG.uniform(*DOMAIN.radius_range, 200_000)
    gap = np.maximum(gap, -(DOMAIN.robot_radius + radius))
    distance = gap + DOMAIN.robot_radius + radius
    h = network.value_at(distance**2, radius)
    assert gap[h >= 0].min() >= proof.safe_clearance - 1e-12
    assert gap[h < 0].max() <= proof.unsafe_clearance + 1e-12


def test_certificate_is_deterministic() -> None:
    network = NeuralBarrier.load()
    assert certify(network, DOMAIN) == certify(network, DOMAIN)


def test_random_weights_are_refuted_with_a_checkable_counterexample() -> None:
    network = NeuralBarrier.from_tensors(*_random_network())
    proof = certify(network, DOMAIN)
    assert not proof.passed
    point = proof.counterexample
    assert point is not None and "\n" not in proof.reason
    distance = point["gap"] + DOMAIN.robot_radius + point["radius"]
    h = float(network.value_at(np.array([distance**2]), np.array([point["radius"]]))[0])
    assert h == pytest.approx(point["h"], abs=1e-12)
    if point["kind"] == "false-safe":
        assert h >= 0 and point["gap"] < DOMAIN.required
    else:
        assert h < 0 and point["gap"] >= DOMAIN.live_clearance


def test_a_network_that_calls_everything_unsafe_is_refused() -> None:
    tensors, metadata = read_safetensors(DEFAULT_WEIGHTS)
    tensors["fc3.bias"] = tensors["fc3.bias"] - 10.0  # h < 0 everywhere
    proof = certify(NeuralBarrier.from_tensors(tensors, metadata), DOMAIN)
    assert not proof.passed and proof.counterexample["kind"] == "never-safe"


def test_random_weights_with_a_matching_sidecar_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "w.safetensors"
    _rewrite(path, *_random_network())
    with pytest.raises(CertificateError, match="no certificate"):
        load_certified(path)


def test_edited_weights_with_a_forged_sidecar_are_refused(tmp_path: Path) -> None:
    path = _copy_default(tmp_path)
    tensors, metadata = read_safetensors(path)
    tensors["fc3.bias"] = tensors["fc3.bias"] + 0.05  # calls points inside s safe
    _rewrite(path, tensors, metadata)
    with pytest.raises(CertificateError, match="other weights"):
        load_certified(path)
    # The forger also copies the new sha256 into the certificate: the re-proof refutes it.
    info = json.loads(path.with_suffix(".json").read_text())
    info["certificate"]["sha256"] = info["sha256"]
    path.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(CertificateError, match="refuted") as exc:
        load_certified(path)
    assert "\n" not in str(exc.value)


def test_edited_claims_in_the_sidecar_are_refused(tmp_path: Path) -> None:
    path = _copy_default(tmp_path)
    info = json.loads(path.with_suffix(".json").read_text())
    info["certificate"]["safe_clearance"] += 0.01
    path.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(CertificateError, match="claims clearances"):
        load_certified(path)
    info["certificate"]["safe_clearance"] -= 0.01
    info["certificate"]["resolution"] = 0.5
    path.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(CertificateError, match="resolution"):
        load_certified(path)


def test_certificate_for_another_robot_radius_is_refused() -> None:
    with pytest.raises(CertificateError, match="robot radius"):
        certified_barrier(None, robot_radius=0.15, clearance=0.07)


def test_domain_rejects_inconsistent_fields() -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(DOMAIN, radius_range=(0.5, 0.05))
    with pytest.raises(ValueError):
        dataclasses.replace(DOMAIN, live_clearance=0.01)
    with pytest.raises(ValueError, match="exactly the fields"):
        Domain.from_dict({**DOMAIN.to_dict(), "extra": 1.0})


def test_learned_barrier_keeps_the_runs_clearance_exactly() -> None:
    network, proof = load_certified()
    for clearance in (0.05, 0.07, 0.12):
        barrier = LearnedBarrier(network, proof, clearance)
        radius = RNG.uniform(0.1, 0.4, 50_000)
        gap = RNG.uniform(-0.05, 0.4, 50_000)
        centre = np.zeros((50_000, 2))
        circles = np.column_stack([centre, radius])
        positions = np.column_stack([gap + network.robot_radius + radius, np.zeros(50_000)])
        values = barrier.evaluate(positions, circles)
        assert not values.fallback.any()
        # Every point the filter may keep (h >= 0) has the run's clearance.
        assert gap[values.h >= 0].min() >= clearance - 1e-12
        # And the margin moves the level set: near-equality within the certificate's slack.
        assert gap[values.h >= 0].min() <= clearance + 0.02


def test_learned_barrier_is_translation_and_rotation_invariant() -> None:
    barrier = certified_barrier(None, 0.1, 0.07)
    positions = RNG.uniform(0.0, 3.0, (500, 2))
    circles = np.column_stack([RNG.uniform(0.0, 3.0, (500, 2)), RNG.uniform(0.05, 0.6, 500)])
    base = barrier.evaluate(positions, circles)
    for angle, shift in ((0.0, (1000.0, -1000.0)), (0.7, (-3.0, 5.0)), (np.pi, (0.0, 0.0))):
        turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        moved_p = positions @ turn.T + shift
        moved_c = np.column_stack([circles[:, :2] @ turn.T + shift, circles[:, 2]])
        moved = barrier.evaluate(moved_p, moved_c)
        np.testing.assert_allclose(moved.h, base.h, atol=1e-9)
        np.testing.assert_allclose(moved.grad, base.grad @ turn.T, atol=1e-9)
        np.testing.assert_allclose(moved.hess, turn @ base.hess @ turn.T, atol=1e-8)
        np.testing.assert_array_equal(moved.fallback, base.fallback)


def test_circles_outside_the_certified_radii_go_to_the_analytic_barrier() -> None:
    barrier = certified_barrier(None, 0.1, 0.07)
    positions = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    circles = np.array([[1.0, 0.0, 0.3], [2.0, 0.0, 1.5], [4.0, 0.0, 0.2]])
    values = barrier.evaluate(positions, circles)
    assert values.fallback.tolist() == [False, True, True]  # in range / too big / too far
    assert values.h[1] == pytest.approx(2.0**2 - (0.1 + 1.5 + 0.07) ** 2)


SHORT_RUN = Path(__file__).parent / "data" / "short-run.yaml"


def _formula(tmp_path: Path, *extra: str, barrier: dict | None = None):
    """``formula run`` of FORMULA on a 5 s scenario in a fresh process."""
    path = SHORT_RUN
    params = json.dumps({"barrier": barrier or {}})
    command = [sys.executable, "-m", "formula_mpc.cli", "run", "--scenario", str(path)]
    command += ["--controller"]
    command += ["formula", "--params", params, "--out", str(tmp_path / "run"), "--no-plots"]
    command += ["--quiet", *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=300)


def test_formula_run_refuses_uncertified_weights_with_exit_2(tmp_path: Path) -> None:
    path = tmp_path / "w.safetensors"
    _rewrite(path, *_random_network())
    done = _formula(tmp_path, barrier={"weights": str(path)})
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no certificate" in lines[0]
    assert not (tmp_path / "run" / "metrics.json").exists()


def test_uncertified_weights_run_only_by_recorded_opt_out(tmp_path: Path) -> None:
    path = tmp_path / "w.safetensors"
    _rewrite(path, *_random_network())
    done = _formula(tmp_path, barrier={"weights": str(path), "allow_uncertified": True})
    assert done.returncode == 0, done.stderr
    assert "uncertified" in done.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["barrier_uncertified"] is True
    assert metrics["barrier_sha256"] == sha256_file(path)
    recorded = yaml.safe_load((tmp_path / "run" / "scenario.yaml").read_text())
    assert recorded["controller"]["params"]["barrier"]["allow_uncertified"] is True


def test_every_run_records_the_barrier_it_used(tmp_path: Path) -> None:
    done = _formula(tmp_path)
    assert done.returncode == 0, done.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["barrier_kind"] == "neural"
    assert metrics["barrier_sha256"] == sha256_file(DEFAULT_WEIGHTS)
    assert metrics["barrier_uncertified"] is False
    recorded = yaml.safe_load((tmp_path / "run" / "scenario.yaml").read_text())
    assert recorded["controller"]["params"]["barrier"]["sha256"] == metrics["barrier_sha256"]


def test_a_safety_distance_beyond_the_certified_radii_is_refused() -> None:
    # s + margin = 0.6 m would grow the neighbour circles (0.1 m) by 0.53 m: out of range.
    with pytest.raises(CertificateError, match="certified radii"):
        certified_barrier(None, robot_radius=0.1, clearance=0.6)
    assert certified_barrier(None, robot_radius=0.1, clearance=0.2).shift > 0


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("max_gap", 1e12, "undecided"),
        ("safe_clearance", float("nan"), "claims clearances"),
        ("radius_range", [0.05, "x"], "invalid certificate"),
    ],
)
def test_hostile_sidecar_certificates_are_one_line_refusals(
    tmp_path: Path, field: str, value: object, match: str
) -> None:
    path = _copy_default(tmp_path)
    info = json.loads(path.with_suffix(".json").read_text())
    if field in info["certificate"]["domain"]:
        info["certificate"]["domain"][field] = value
    else:
        info["certificate"][field] = value
    path.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(CertificateError, match=match) as exc:
        load_certified(path)
    assert "\n" not in str(exc.value)


def test_the_analytic_barrier_is_never_recorded_as_uncertified() -> None:
    from formula_mpc.config import RobotParams, SimConfig
    from formula_mpc.controllers import make_controller
    from formula_mpc.metrics import barrier_record

    params = {"barrier": {"kind": "analytic", "allow_uncertified": True}}
    method = make_controller("formula", RobotParams(), SimConfig(), params)
    assert barrier_record(method.parameters())["barrier_uncertified"] is False


def test_the_opt_out_does_not_cover_another_robot_radius(tmp_path: Path) -> None:
    from formula_mpc.barriers.neural import WeightsError
    from formula_mpc.config import RobotParams, SimConfig
    from formula_mpc.controllers import make_controller

    params = {"barrier": {"allow_uncertified": True}}
    with pytest.raises(WeightsError, match="another robot"):
        make_controller("formula", RobotParams(radius=0.2), SimConfig(), params)


def test_interval_functions_still_import_from_the_certificate_with_a_warning() -> None:
    from formula_mpc.barriers import certificate, intervals

    with pytest.warns(DeprecationWarning, match="formula_mpc.barriers.intervals"):
        assert certificate.interval_bounds is intervals.interval_bounds
    assert certificate.box_bounds is intervals.box_bounds  # the certificate uses it
    with pytest.raises(AttributeError):
        _ = certificate.affine  # private in its new module, never exported here
