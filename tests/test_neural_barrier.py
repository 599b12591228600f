"""Run-time neural barrier: exact derivatives, the shipped weights, and loading errors."""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from formula_mpc.barriers import DistanceBarrier
from formula_mpc.barriers.neural import (
    DEFAULT_WEIGHTS,
    TENSOR_SHAPES,
    NeuralBarrier,
    WeightsError,
    read_safetensors,
    sha256_file,
    silu_derivatives,
    write_safetensors,
)
from formula_mpc.barriers.weights_file import MAX_HEADER_BYTES
from formula_mpc.config import BarrierFilterConfig, RobotParams, TrainConfig
from formula_mpc.controllers.base import FilterStatus
from formula_mpc.dynamics import Unicycle
from formula_mpc.safety_filter import SafetyFilter

RNG_SEED = 7


def _pairs(n: int, seed: int = RNG_SEED) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.uniform((0.0, 0.0), (10.0, 4.5), size=(n, 2))
    radii = rng.uniform(0.1, 0.4, size=n)
    offsets = rng.normal(0.0, 0.6, size=(n, 2))
    return centres + offsets, np.column_stack([centres, radii])


def _random_tensors(seed: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    tensors = {name: rng.normal(0.0, 0.5, size=shape) for name, shape in TENSOR_SHAPES.items()}
    tensors["output_scale"] = np.array([4.0])
    return tensors


METADATA = {
    "format": "formula-mpc-neural-cbf",
    "version": "2",
    "robot_radius": "0.1",
    "clearance": "0.07",
}


def _write(tmp_path: Path, tensors: dict[str, np.ndarray], metadata=METADATA) -> Path:
    path = tmp_path / "w.safetensors"
    write_safetensors(path, tensors, metadata)
    path.with_suffix(".json").write_text(json.dumps({"sha256": sha256_file(path)}))
    return path


def test_default_weights_load_and_evaluate() -> None:
    barrier = NeuralBarrier.load()
    assert barrier.source == str(DEFAULT_WEIGHTS)
    assert barrier.robot_radius == RobotParams().radius
    positions, circles = _pairs(180)
    values = barrier.evaluate(positions, circles)
    assert values.h.shape == (180,)
    assert values.grad.shape == (180, 2)
    assert values.hess.shape == (180, 2, 2)
    assert np.all(np.isfinite(values.hess))
    np.testing.assert_allclose(values.hess, values.hess.transpose(0, 2, 1), atol=1e-12)
    np.testing.assert_allclose(barrier.value(positions, circles), values.h, rtol=0, atol=1e-12)


def test_run_time_path_does_not_import_torch() -> None:
    code = (
        "import sys\n"
        "from formula_mpc.barriers.neural import NeuralBarrier\n"
        "import numpy as np\n"
        "NeuralBarrier.load().evaluate(np.zeros((1, 2)), np.array([[1.0, 0.0, 0.2]]))\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("source", ["default", "random"])
def test_matches_torch_autograd_float64(source: str) -> None:
    torch = pytest.importorskip("torch")
    from formula_mpc.training.loss import barrier_derivatives
    from formula_mpc.training.model import NeuralCBF

    if source == "default":
        tensors, metadata = read_safetensors(DEFAULT_WEIGHTS)
    else:
        tensors, metadata = _random_tensors(), METADATA
    barrier = NeuralBarrier.from_tensors(tensors, metadata)
    model = NeuralCBF(TrainConfig(), torch.Generator().manual_seed(0), dtype=torch.float64)
    model.load_state_dict({k: torch.tensor(v) for k, v in tensors.items()})
    positions, circles = _pairs(256)
    h, grad, hess = barrier_derivatives(
        model, torch.tensor(positions), torch.tensor(circles, dtype=torch.float64)
    )
    values = barrier.evaluate(positions, circles)
    np.testing.assert_allclose(values.h, h.detach().numpy(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(values.grad, grad.detach().numpy(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(values.hess, hess.detach().numpy(), rtol=1e-9, atol=1e-9)


def test_derivatives_match_finite_differences() -> None:
    barrier = NeuralBarrier.from_tensors(_random_tensors(), METADATA)
    positions, circles = _pairs(50)
    values = barrier.evaluate(positions, circles)
    step = 1e-5
    for axis in range(2):
        shift = np.zeros(2)
        shift[axis] = step
        plus = barrier.evaluate(positions + shift, circles)
        minus = barrier.evaluate(positions - shift, circles)
        fd_grad = (plus.h - minus.h) / (2 * step)
        fd_hess = (plus.grad - minus.grad) / (2 * step)
        np.testing.assert_allclose(values.grad[:, axis], fd_grad, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(values.hess[:, :, axis], fd_hess, rtol=1e-6, atol=1e-6)


def test_silu_derivatives_are_stable_and_correct() -> None:
    a = np.array([-800.0, -30.0, -1.0, 0.0, 0.5, 30.0, 800.0])
    with np.errstate(all="raise"):
        s, d, dd = silu_derivatives(a)
    assert np.all(np.isfinite(s)) and np.all(np.isfinite(d)) and np.all(np.isfinite(dd))
    x = np.linspace(-6, 6, 101)
    step = 1e-5
    s_p, d_p, _ = silu_derivatives(x + step)
    s_m, d_m, _ = silu_derivatives(x - step)
    _, d, dd = silu_derivatives(x)
    np.testing.assert_allclose(d, (s_p - s_m) / (2 * step), atol=1e-8)
    np.testing.assert_allclose(dd, (d_p - d_m) / (2 * step), atol=1e-8)


def test_default_weights_imitate_the_analytic_barrier_near_obstacles() -> None:
    barrier = NeuralBarrier.load()
    analytic = DistanceBarrier(barrier.robot_radius, barrier.clearance)
    rng = np.random.default_rng(1)
    centres = rng.uniform((1.0, 1.0), (9.0, 3.5), size=(2000, 2))
    radii = rng.uniform(0.15, 0.35, size=2000)
    angle = rng.uniform(-np.pi, np.pi, size=2000)
    gap = rng.uniform(0.0, 1.0, size=2000)
    positions = centres + (0.1 + radii + gap)[:, None] * np.column_stack(
        [np.cos(angle), np.sin(angle)]
    )
    circles = np.column_stack([centres, radii])
    learned, exact = barrier.evaluate(positions, circles), analytic.evaluate(positions, circles)
    # Within the sensing range the learned barrier is close to the analytic one in value
    # and gradient, so the filter's rows have the same scale.
    assert np.max(np.abs(learned.h - exact.h)) < 0.05
    cosine = np.einsum("ni,ni->n", learned.grad, exact.grad) / (
        np.linalg.norm(learned.grad, axis=1) * np.linalg.norm(exact.grad, axis=1)
    )
    assert np.min(cosine) > 0.95
    # Never safe within the safety distance s.
    assert not np.any((learned.h >= 0) & (gap < 0.05))


def test_safety_filter_accepts_the_neural_barrier() -> None:
    robot = RobotParams()
    filt = SafetyFilter(NeuralBarrier.load(), Unicycle(robot), BarrierFilterConfig(), 0.05)
    state = np.array([0.0, 0.0, 0.0, 0.5])
    far = filt.certify_one(state, np.zeros(2), np.array([[3.0, 0.0, 0.2]]), np.zeros((0, 4)), [])
    assert far.status == FilterStatus.INACTIVE
    near = filt.certify_one(state, np.zeros(2), np.array([[0.6, 0.0, 0.2]]), np.zeros((0, 4)), [])
    assert near.status in (FilterStatus.ACTIVE, FilterStatus.INFEASIBLE)
    assert np.all(np.isfinite(near.u)) and near.u[0] < 0  # brakes towards the obstacle


def test_results_do_not_alias_the_scratch_buffers() -> None:
    barrier = NeuralBarrier.from_tensors(_random_tensors(), METADATA)
    positions, circles = _pairs(40)
    first = barrier.evaluate(positions, circles)
    kept = [first.h.copy(), first.grad.copy(), first.hess.copy()]
    barrier.evaluate(*_pairs(300, seed=2))  # grows the buffers
    barrier.evaluate(*_pairs(10, seed=3))  # reuses a prefix
    for before, after in zip(kept, (first.h, first.grad, first.hess), strict=True):
        np.testing.assert_array_equal(before, after)
    again = barrier.evaluate(positions, circles)
    np.testing.assert_array_equal(again.hess, first.hess)
    big = barrier.evaluate(*_pairs(5000, seed=4))  # above SCRATCH_ROWS: fresh arrays
    assert big.h.shape == (5000,)


def test_threads_evaluate_independently() -> None:
    from concurrent.futures import ThreadPoolExecutor

    barrier = NeuralBarrier.from_tensors(_random_tensors(), METADATA)
    batches = [_pairs(50 + 17 * k, seed=k) for k in range(8)]
    expected = [barrier.evaluate(p, c).hess for p, c in batches]
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda b: barrier.evaluate(*b).hess, batches * 20))
    for k, result in enumerate(results):
        np.testing.assert_array_equal(result, expected[k % len(batches)])


def test_empty_and_malformed_inputs() -> None:
    barrier = NeuralBarrier.load()
    empty = barrier.evaluate(np.zeros((0, 2)), np.zeros((0, 3)))
    assert empty.h.shape == (0,) and empty.grad.shape == (0, 2) and empty.hess.shape == (0, 2, 2)
    with pytest.raises(ValueError, match="positions must have shape"):
        barrier.evaluate(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="circles must have shape"):
        barrier.evaluate(np.zeros((3, 2)), np.zeros((2, 3)))


def test_reader_agrees_with_safetensors_library(tmp_path: Path) -> None:
    path = _write(tmp_path, _random_tensors())
    ours, metadata = read_safetensors(path)
    theirs = load_file(str(path))
    assert metadata == METADATA
    assert sorted(ours) == sorted(theirs)
    for name, value in theirs.items():
        np.testing.assert_array_equal(ours[name], value)
    assert NeuralBarrier.load(path).clearance == 0.07


def test_write_then_read_round_trips_exactly(tmp_path: Path) -> None:
    tensors = _random_tensors()
    tensors["fc1.bias"][:3] = [np.nextafter(1.0, 2.0), -0.0, 5e-324]  # every bit kept
    write_safetensors(tmp_path / "w.safetensors", tensors, METADATA)
    read, metadata = read_safetensors(tmp_path / "w.safetensors")
    assert metadata == METADATA and list(metadata) == sorted(METADATA)
    assert list(read) == sorted(tensors)
    for name, value in tensors.items():
        assert read[name].dtype == np.float64
        assert read[name].tobytes() == value.tobytes(), name
    with safe_open(str(tmp_path / "w.safetensors"), framework="numpy") as f:
        assert f.metadata() == METADATA


_WRITE_IN_A_FRESH_PROCESS = """
import sys
import numpy as np
from formula_mpc.barriers.weights_file import write_safetensors
rng = np.random.default_rng(3)
tensors = {f"t{k}": rng.normal(size=(k + 1, 2)) for k in range(6)}
metadata = {f"key{k}": f"value{k}" for k in range(12)}
write_safetensors(sys.argv[1], tensors, metadata)
"""


def test_writer_is_deterministic_across_processes_and_orders(tmp_path: Path) -> None:
    # The package writes __metadata__ in hash order, which differs between processes.
    for name in ("a", "b"):
        run = [sys.executable, "-c", _WRITE_IN_A_FRESH_PROCESS, str(tmp_path / name)]
        subprocess.run(run, check=True)
    assert (tmp_path / "a").read_bytes() == (tmp_path / "b").read_bytes()
    tensors = _random_tensors()
    write_safetensors(tmp_path / "c.safetensors", tensors, METADATA)
    shuffled = {k: tensors[k] for k in reversed(list(tensors))}
    write_safetensors(tmp_path / "d.safetensors", shuffled, dict(reversed(METADATA.items())))
    assert (tmp_path / "c.safetensors").read_bytes() == (tmp_path / "d.safetensors").read_bytes()


def test_rewriting_the_shipped_weights_gives_the_shipped_bytes(tmp_path: Path) -> None:
    tensors, metadata = read_safetensors(DEFAULT_WEIGHTS)
    write_safetensors(tmp_path / "w.safetensors", tensors, metadata)
    assert (tmp_path / "w.safetensors").read_bytes() == DEFAULT_WEIGHTS.read_bytes()
    info = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert sha256_file(tmp_path / "w.safetensors") == info["sha256"]


def test_float32_is_read_as_float64_and_other_dtypes_are_refused(tmp_path: Path) -> None:
    tensors = {k: v.astype(np.float32) for k, v in _random_tensors().items()}
    save_file(tensors, str(tmp_path / "w.safetensors"), metadata=METADATA)
    read, _ = read_safetensors(tmp_path / "w.safetensors")
    for name, value in tensors.items():
        assert read[name].dtype == np.float64
        np.testing.assert_array_equal(read[name], value)
    tensors["fc1.bias"] = np.arange(64, dtype=np.int64)
    save_file(tensors, str(tmp_path / "w.safetensors"), metadata=METADATA)
    with pytest.raises(
        WeightsError, match=re.escape("'fc1.bias' has dtype I64, expected F64 or F32")
    ):
        read_safetensors(tmp_path / "w.safetensors")


def test_header_length_is_capped_before_the_package_parses_it(tmp_path: Path) -> None:
    path = tmp_path / "w.safetensors"
    text = b'{"__metadata__":{"pad":"' + b"x" * MAX_HEADER_BYTES + b'"}}'
    path.write_bytes(struct.pack("<Q", len(text)) + text)
    with pytest.raises(WeightsError, match=f"header of {len(text)} bytes") as exc:
        read_safetensors(path)
    assert str(path) in _one_line(exc)


@pytest.mark.parametrize(
    "header",
    [b"[1, 2, 3]", b'{"a": {"dtype": "F64", "shape": [2], "data_offsets": [0, 8]}}', b"{x"],
)
def test_invalid_headers_are_refused_in_one_line(tmp_path: Path, header: bytes) -> None:
    path = tmp_path / "w.safetensors"
    header += b" " * (-len(header) % 8)
    path.write_bytes(struct.pack("<Q", len(header)) + header + bytes(16))
    with pytest.raises(WeightsError, match="invalid safetensors file") as exc:
        read_safetensors(path)
    assert _one_line(exc).startswith(f"{path}: ")


def _one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert "\n" not in message
    return message


def test_missing_file_and_sidecar(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="not found") as exc:
        NeuralBarrier.load(tmp_path / "nothing.safetensors")
    _one_line(exc)
    path = _write(tmp_path, _random_tensors())
    path.with_suffix(".json").unlink()
    with pytest.raises(WeightsError, match="sidecar") as exc:
        NeuralBarrier.load(path)
    _one_line(exc)
    assert issubclass(WeightsError, ValueError)


@pytest.mark.parametrize("keep", [0, 5, 8, 60, -16])
def test_truncated_file(tmp_path: Path, keep: int) -> None:
    path = _write(tmp_path, _random_tensors())
    data = path.read_bytes()
    path.write_bytes(data[:keep])
    with pytest.raises(WeightsError, match=r"truncated|invalid") as exc:
        NeuralBarrier.load(path)
    _one_line(exc)


def test_wrong_keys_and_shapes(tmp_path: Path) -> None:
    tensors = _random_tensors()
    tensors["fc4.weight"] = np.zeros((1, 1))
    with pytest.raises(WeightsError, match=re.escape("unexpected ['fc4.weight']")):
        NeuralBarrier.load(_write(tmp_path, tensors))
    tensors = _random_tensors()
    del tensors["fc2.bias"]
    with pytest.raises(WeightsError, match=re.escape("missing ['fc2.bias']")):
        NeuralBarrier.load(_write(tmp_path, tensors))
    tensors = _random_tensors()
    tensors["fc2.weight"] = np.zeros((32, 64))
    with pytest.raises(WeightsError, match=re.escape("'fc2.weight' has shape (32, 64)")):
        NeuralBarrier.load(_write(tmp_path, tensors))
    tensors = _random_tensors()
    tensors["fc1.bias"][3] = np.nan
    with pytest.raises(WeightsError, match="not finite"):
        NeuralBarrier.load(_write(tmp_path, tensors))


def test_wrong_metadata(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="metadata lacks"):
        NeuralBarrier.load(_write(tmp_path, _random_tensors(), metadata={"format": "x"}))
    wrong = dict(METADATA, version="3")
    with pytest.raises(WeightsError, match="version '3'"):
        NeuralBarrier.load(_write(tmp_path, _random_tensors(), metadata=wrong))
    old = dict(METADATA, version="1")
    with pytest.raises(WeightsError, match="absolute coordinates"):
        NeuralBarrier.load(_write(tmp_path, _random_tensors(), metadata=old))


def test_sha_mismatch(tmp_path: Path) -> None:
    path = _write(tmp_path, _random_tensors())
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF  # flip bits inside the last tensor
    path.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="sha256") as exc:
        NeuralBarrier.load(path)
    _one_line(exc)
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(WeightsError, match="invalid JSON"):
        NeuralBarrier.load(path)


def test_shipped_sidecar_matches_and_records_the_training() -> None:
    info = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert info["sha256"] == sha256_file(DEFAULT_WEIGHTS)
    assert info["validation"]["heldout"]["domain"]["false_safe"] == 0
    assert info["certificate"]["passed"] and info["certificate"]["sha256"] == info["sha256"]
    assert info["certificate"]["domain"] == TrainConfig().domain().to_dict()
    assert {"stage1", "stage2", "certificate"} <= set(info["timings_s"])
    # The shipped weights come from the current default config: changing a default of
    # TrainConfig means retraining (docs/neural_cbf.md, "Retraining the default").
    assert TrainConfig.from_dict(info["train_config"]) == TrainConfig()
    barrier = NeuralBarrier.load()
    assert barrier.clearance == pytest.approx(TrainConfig().clearance)
