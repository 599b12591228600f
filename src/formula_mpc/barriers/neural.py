"""Run-time neural barrier: the paper's 5-64-64-1 SiLU MLP in numpy (SPEC part 4, paper IV-C).

The network maps a robot position ``p`` and one circle ``(c, r)`` to ``h`` [m^2]::

    z  = M [p; c; r] + m                   fixed input map (see below)
    y  = w3 . silu(W2 silu(W1 z + b1) + b2) + b3
    h  = L^2 y

The fixed affine input map ``(M, m)`` feeds the network ``(p - c) / L``, the radius
scaled to [-1, 1] over the training range, and the circle centre scaled to [-k, k] over
the workspace (``TrainConfig.centre_feature_scale``); ``L^2`` rescales the output to m^2,
the unit of the analytic barrier
``||p - c||^2 - (R_rob + r + s')^2`` that the network imitates. The map is invertible,
so this is still an MLP on the paper's five inputs; :mod:`formula_mpc.training` trains
it and stores ``M``, ``m`` and ``L^2`` with the weights. Here ``M`` and ``m`` are folded
into the first layer and ``L^2`` into the last, so :meth:`NeuralBarrier.evaluate` is a
plain MLP on ``[p, c, r]``.

Derivatives with respect to ``p`` are written out by hand (no torch at run time). With
``a1 = W1' x + b1'``, ``J = W1'[:, :2]`` (constant), ``D = W2 diag(silu'(a1)) J`` and
``a2 = W2 silu(a1) + b2``::

    grad h = D^T (w3' * silu'(a2)) = J^T (silu'(a1) * W2^T (w3' * silu'(a2)))
    hess h = D^T diag(w3' * silu''(a2)) D + J^T diag((W2^T (w3' * silu'(a2))) * silu''(a1)) J

with ``silu(a) = a s(a)``, ``silu' = s (1 + a (1 - s))``, ``silu'' = s (1 - s) (2 + a (1 - 2 s))``
and ``s`` the logistic function.

Weights file: safetensors (an 8-byte little-endian header length, a JSON header, raw
little-endian tensors), read and written here with numpy alone (the writer is
deterministic: sorted names and keys, so equal weights give equal bytes and sha256); a
JSON sidecar with the same stem
records the training configuration, data seeds, validation figures and the file's
sha256, which :meth:`NeuralBarrier.load` checks.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.base import BarrierValues
from formula_mpc.errors import InputError

Array = NDArray[np.float64]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
"""Folder of the shipped weights."""
DEFAULT_WEIGHTS = WEIGHTS_DIR / "default.safetensors"
"""The shipped default weights, trained by ``formula_mpc.training.train`` (default config)."""

FORMAT = "formula-mpc-neural-cbf"
"""Value of the ``format`` metadata entry of a weights file."""
FORMAT_VERSION = "1"
"""Value of the ``version`` metadata entry this reader understands."""
HIDDEN = 64
"""Width of both hidden layers (paper IV-C)."""
INPUT_DIM = 5
"""Network input: robot position (2) and one circle (px, py, r) (paper IV-C)."""

TENSOR_SHAPES: dict[str, tuple[int, ...]] = {
    "input_weight": (INPUT_DIM, INPUT_DIM),
    "input_bias": (INPUT_DIM,),
    "fc1.weight": (HIDDEN, INPUT_DIM),
    "fc1.bias": (HIDDEN,),
    "fc2.weight": (HIDDEN, HIDDEN),
    "fc2.bias": (HIDDEN,),
    "fc3.weight": (1, HIDDEN),
    "fc3.bias": (1,),
    "output_scale": (1,),
}
"""Every tensor of a weights file and its shape."""
METADATA_KEYS = ("format", "version", "robot_radius", "clearance")
"""Metadata entries a weights file must carry (``robot_radius``, ``clearance`` in m)."""

GEMM_ROWS = 32
"""Row block of the hidden-layer matrix products in :meth:`NeuralBarrier.evaluate`."""
SCRATCH_ROWS = 4096
"""Largest batch whose scratch arrays :meth:`NeuralBarrier.evaluate` keeps between calls."""

_DTYPES = {"F64": np.dtype("<f8"), "F32": np.dtype("<f4")}
_MAX_HEADER = 1 << 20


class WeightsError(InputError):
    """A weights file or its sidecar is missing, truncated or does not match; one line."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_safetensors(path: Path) -> tuple[dict[str, Array], dict[str, str]]:
    """Read a safetensors file with numpy (float32 or float64 tensors only).

    Args:
        path: The ``.safetensors`` file.

    Returns:
        ``(tensors, metadata)``: float64 arrays by name, and the header's ``__metadata__``.

    Raises:
        WeightsError: when the file is missing, truncated or not a valid safetensors file.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    data = path.read_bytes()
    if len(data) < 8:
        raise WeightsError(f"{path}: truncated weights file ({len(data)} bytes, no header)")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > _MAX_HEADER or 8 + header_len > len(data):
        raise WeightsError(
            f"{path}: truncated or invalid weights file (header of {header_len} bytes, "
            f"file of {len(data)} bytes)"
        )
    try:
        header = json.loads(data[8 : 8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{path}: invalid safetensors header ({exc})") from None
    if not isinstance(header, dict):
        raise WeightsError(f"{path}: invalid safetensors header (not a JSON object)")
    metadata = header.pop("__metadata__", None) or {}
    body = memoryview(data)[8 + header_len :]
    tensors: dict[str, Array] = {}
    for name, info in header.items():
        try:
            dtype = _DTYPES[info["dtype"]]
            shape = tuple(int(n) for n in info["shape"])
            start, stop = (int(n) for n in info["data_offsets"])
        except (KeyError, TypeError, ValueError):
            raise WeightsError(f"{path}: tensor {name!r}: unsupported or invalid entry") from None
        expected = dtype.itemsize * math.prod(shape)
        if stop > len(body):
            raise WeightsError(
                f"{path}: truncated weights file (tensor {name!r} ends at byte {stop} of a "
                f"{len(body)}-byte body)"
            )
        if not 0 <= start <= stop or stop - start != expected:
            raise WeightsError(f"{path}: tensor {name!r}: byte range does not match its shape")
        array = np.frombuffer(body[start:stop], dtype=dtype).reshape(shape)
        tensors[name] = array.astype(np.float64)
    return tensors, {str(k): str(v) for k, v in dict(metadata).items()}


def write_safetensors(path: Path, tensors: dict[str, Array], metadata: dict[str, str]) -> None:
    """Write float64 tensors as safetensors, byte-for-byte deterministically.

    Tensors are stored in name order, the JSON header has sorted keys and no spaces
    (padded with spaces to a multiple of 8 bytes, as the format allows), so the same
    arrays and metadata always give the same file and sha256.

    Args:
        path: Output file.
        tensors: Arrays by name; written as little-endian float64.
        metadata: String entries of the header's ``__metadata__``.
    """
    header: dict[str, Any] = {"__metadata__": {k: str(metadata[k]) for k in sorted(metadata)}}
    blobs = []
    offset = 0
    for name in sorted(tensors):
        array = np.ascontiguousarray(tensors[name], dtype=_DTYPES["F64"])
        blob = array.tobytes()
        header[name] = {
            "dtype": "F64",
            "shape": list(array.shape),
            "data_offsets": [offset, offset + len(blob)],
        }
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header, separators=(",", ":"), sort_keys=True).encode("utf-8")
    text += b" " * (-len(text) % 8)
    Path(path).write_bytes(struct.pack("<Q", len(text)) + text + b"".join(blobs))


def read_sidecar(weights_path: Path) -> dict[str, Any]:
    """Load the JSON sidecar of a weights file and check the file's sha256 against it.

    Raises:
        WeightsError: when the sidecar is missing or invalid, or the sha256 differs.
    """
    weights_path = Path(weights_path)
    sidecar = weights_path.with_suffix(".json")
    if not sidecar.is_file():
        raise WeightsError(f"{weights_path}: sidecar {sidecar.name} not found")
    try:
        info = json.loads(sidecar.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{sidecar}: invalid JSON ({exc})") from None
    expected = info.get("sha256") if isinstance(info, dict) else None
    if not isinstance(expected, str):
        raise WeightsError(f"{sidecar}: no 'sha256' entry")
    actual = sha256_file(weights_path)
    if actual != expected:
        raise WeightsError(
            f"{weights_path}: sha256 {actual[:12]}... does not match the sidecar's "
            f"{expected[:12]}... (file changed or wrong sidecar)"
        )
    return info


def check_tensors(tensors: dict[str, Array], source: str) -> None:
    """Check names, shapes and finiteness of a weights dict.

    Raises:
        WeightsError: naming the first wrong key or shape.
    """
    missing = sorted(set(TENSOR_SHAPES) - set(tensors))
    extra = sorted(set(tensors) - set(TENSOR_SHAPES))
    if missing or extra:
        raise WeightsError(f"{source}: wrong tensors (missing {missing}, unexpected {extra})")
    for name, shape in TENSOR_SHAPES.items():
        if tensors[name].shape != shape:
            raise WeightsError(
                f"{source}: tensor {name!r} has shape {tensors[name].shape}, expected {shape}"
            )
        if not np.all(np.isfinite(tensors[name])):
            raise WeightsError(f"{source}: tensor {name!r} is not finite")


def silu_derivatives(a: Array) -> tuple[Array, Array, Array]:
    """``silu(a)``, ``silu'(a)`` and ``silu''(a)`` elementwise (``a`` is left unchanged).

    The logistic function is ``s = (1 + tanh(a / 2)) / 2``, which cannot overflow; with
    ``q = s (1 - s)``: ``silu = a s``, ``silu' = s + a q``, ``silu'' = q (2 + a - 2 a s)``.
    """
    s = np.tanh(0.5 * a)
    s *= 0.5
    s += 0.5
    q = s - s * s
    silu = a * s
    d = a * q
    d += s
    dd = 2.0 + a
    dd -= 2.0 * silu
    dd *= q
    return silu, d, dd


def _silu_derivatives_into(a: Array, silu: Array, d: Array, dd: Array, tmp: Array) -> None:
    """:func:`silu_derivatives` written into ``silu``, ``d``, ``dd`` (``tmp`` is scratch)."""
    np.multiply(a, 0.5, out=tmp)
    np.tanh(tmp, out=tmp)
    tmp *= 0.5
    tmp += 0.5  # s
    np.multiply(a, tmp, out=silu)
    np.multiply(tmp, tmp, out=dd)
    np.subtract(tmp, dd, out=dd)  # q = s - s^2
    np.multiply(a, dd, out=d)
    d += tmp  # s + a q
    np.multiply(silu, -2.0, out=tmp)
    tmp += a
    tmp += 2.0
    dd *= tmp  # q (2 + a - 2 a s)


def _silu(a: Array) -> Array:
    """``silu(a)`` in place."""
    s = np.tanh(0.5 * a)
    s *= 0.5
    s += 0.5
    a *= s
    return a


@dataclass(frozen=True, eq=False)
class NeuralBarrier:
    """Learned position barrier against circles, interchangeable with ``DistanceBarrier``.

    Build it with :meth:`load` or :meth:`from_tensors`. Arrays are the folded network
    (module docstring).

    Attributes:
        w1: First layer weights on ``[p, c, r]`` (input map folded in), shape ``(64, 5)``.
        b1: First layer bias, shape ``(64,)``.
        w2: Second layer weights, shape ``(64, 64)``.
        b2: Second layer bias, shape ``(64,)``.
        w3: Output weights times ``L^2``, shape ``(64,)`` [m^2].
        b3: Output bias times ``L^2`` [m^2].
        robot_radius: Robot radius the barrier was trained for [m].
        clearance: Surface clearance the barrier's zero level set imitates [m].
        source: Where the weights came from (a path, or ``"<arrays>"``).
    """

    w1: Array
    b1: Array
    w2: Array
    b2: Array
    w3: Array
    b3: float
    robot_radius: float
    clearance: float
    source: str = "<arrays>"

    def __post_init__(self) -> None:
        # Derived constants (not fields): the input Jacobian J = w1[:, :2] of the first
        # layer's pre-activation in position is constant, so the second layer's position
        # Jacobian is d1 @ [J0 * W2^T | J1 * W2^T], one matmul; J_j J_j^T flattened, (64, 4).
        jac = self.w1[:, :2]
        w2t = np.ascontiguousarray(self.w2.T)
        object.__setattr__(self, "_jac", np.ascontiguousarray(jac))
        object.__setattr__(self, "_w1t", np.ascontiguousarray(self.w1.T))
        object.__setattr__(self, "_w2t", w2t)
        object.__setattr__(self, "_w2_jac", np.hstack([jac[:, :1] * w2t, jac[:, 1:] * w2t]))
        object.__setattr__(self, "_jac_outer", np.einsum("ji,jk->jik", jac, jac).reshape(-1, 4))
        object.__setattr__(self, "_scratch", threading.local())

    @classmethod
    def from_tensors(
        cls, tensors: dict[str, Array], metadata: dict[str, str], source: str = "<arrays>"
    ) -> NeuralBarrier:
        """Build from the unfolded tensors of a weights file (:data:`TENSOR_SHAPES`).

        Raises:
            WeightsError: for wrong keys, shapes, non-finite values or metadata.
        """
        check_tensors(tensors, source)
        missing = [key for key in METADATA_KEYS if key not in metadata]
        if missing:
            raise WeightsError(f"{source}: metadata lacks {missing}")
        if metadata["format"] != FORMAT or metadata["version"] != FORMAT_VERSION:
            raise WeightsError(
                f"{source}: format {metadata['format']!r} version {metadata['version']!r}, "
                f"expected {FORMAT!r} version {FORMAT_VERSION!r}"
            )
        try:
            robot_radius = float(metadata["robot_radius"])
            clearance = float(metadata["clearance"])
        except ValueError:
            raise WeightsError(f"{source}: robot_radius and clearance must be numbers") from None
        fc1 = tensors["fc1.weight"]
        scale = float(tensors["output_scale"][0])
        return cls(
            w1=fc1 @ tensors["input_weight"],
            b1=fc1 @ tensors["input_bias"] + tensors["fc1.bias"],
            w2=tensors["fc2.weight"].copy(),
            b2=tensors["fc2.bias"].copy(),
            w3=scale * tensors["fc3.weight"][0],
            b3=scale * float(tensors["fc3.bias"][0]),
            robot_radius=robot_radius,
            clearance=clearance,
            source=source,
        )

    @classmethod
    def load(cls, path: str | Path | None = None) -> NeuralBarrier:
        """Load a weights file and check it against its sidecar.

        Args:
            path: A ``.safetensors`` file with a ``.json`` sidecar of the same stem;
                ``None`` loads the shipped default (:data:`DEFAULT_WEIGHTS`).

        Raises:
            WeightsError: (a ``ValueError``) with a one-line message for a missing,
                truncated or mismatched file (wrong keys or shapes, sha256 mismatch).
        """
        weights = DEFAULT_WEIGHTS if path is None else Path(path)
        tensors, metadata = read_safetensors(weights)
        read_sidecar(weights)
        return cls.from_tensors(tensors, metadata, source=str(weights))

    def value(self, positions: Array, circles: Array) -> Array:
        """Barrier values only, shape ``(n,)`` [m^2]; cheaper than :meth:`evaluate`."""
        x = _inputs(positions, circles)
        a1 = x @ self._w1t  # type: ignore[attr-defined]
        a1 += self.b1
        a2 = _silu(a1) @ self._w2t  # type: ignore[attr-defined]
        a2 += self.b2
        return _silu(a2) @ self.w3 + self.b3

    def evaluate(self, positions: Array, circles: Array) -> BarrierValues:
        """Value, gradient and Hessian in position for ``n`` pairs in one batched pass.

        Args:
            positions: Robot positions, shape ``(n, 2)`` [m].
            circles: Circles ``[x, y, r]``, shape ``(n, 3)`` [m].

        Returns:
            ``h (n,)`` [m^2], ``grad (n, 2)`` [m], ``hess (n, 2, 2)`` [1].
        """
        x = _inputs(positions, circles)
        n = len(x)
        buf = self._buffers(n)
        a1, s1, d1, dd1 = buf["a1"], buf["s1"], buf["d1"], buf["dd1"]
        a2, s2, d2, dd2 = buf["a2"], buf["s2"], buf["d2"], buf["dd2"]
        beta, back, curv, tmp = buf["beta"], buf["back"], buf["curv"], buf["tmp"]
        jacobian = buf["jacobian"]
        np.matmul(x, self._w1t, out=a1)  # type: ignore[attr-defined]
        a1 += self.b1
        _silu_derivatives_into(a1, s1, d1, dd1, tmp)
        _matmul_rows(s1, self._w2t, a2)  # type: ignore[attr-defined]
        a2 += self.b2
        _silu_derivatives_into(a2, s2, d2, dd2, tmp)
        h = s2 @ self.w3 + self.b3
        # D_x, D_y = d a2 / d px, d a2 / d py, each (n, 64), from one matmul.
        _matmul_rows(d1, self._w2_jac, jacobian)  # type: ignore[attr-defined]
        d_x, d_y = jacobian[:, :HIDDEN], jacobian[:, HIDDEN:]
        np.multiply(d2, self.w3, out=beta)
        _matmul_rows(beta, self.w2, back)  # W2^T (w3' * silu'(a2)), the layer-1 adjoint
        np.multiply(back, d1, out=tmp)
        grad = tmp @ self._jac  # type: ignore[attr-defined]
        np.multiply(dd2, self.w3, out=curv)
        np.multiply(back, dd1, out=tmp)
        hess = tmp @ self._jac_outer  # type: ignore[attr-defined]
        np.multiply(curv, d_x, out=tmp)
        h_xy = np.einsum("ij,ij->i", tmp, d_y)
        hess[:, 0] += np.einsum("ij,ij->i", tmp, d_x)
        hess[:, 1] += h_xy
        hess[:, 2] += h_xy
        np.multiply(curv, d_y, out=tmp)
        hess[:, 3] += np.einsum("ij,ij->i", tmp, d_y)
        return BarrierValues(h=h, grad=grad, hess=hess.reshape(n, 2, 2))

    def _buffers(self, n: int) -> dict[str, Array]:
        """Scratch arrays for ``n`` rows, reused between calls (per thread, up to
        :data:`SCRATCH_ROWS` rows). Allocating a megabyte of temporaries per call makes
        the allocator hand memory back to the OS and fault it in again on the next call,
        which tripled the time for 180 pairs on our VM."""
        if n > SCRATCH_ROWS:
            return _new_buffers(n)
        local = self._scratch  # type: ignore[attr-defined]
        cache: dict[str, Array] | None = getattr(local, "buffers", None)
        if cache is None or len(cache["a1"]) < n:
            cache = _new_buffers(max(n, 32))
            local.buffers = cache
        return {name: array[:n] for name, array in cache.items()}


def _matmul_rows(a: Array, b: Array, out: Array) -> None:
    """``out = a @ b`` in blocks of :data:`GEMM_ROWS` rows.

    OpenBLAS runs a matrix product on several threads above a size threshold. On a busy
    2-core machine the helper thread waits for a core: a (180 x 64) @ (64 x 128) product
    took 8 ms instead of 0.09 ms. Blocks of 32 rows stay below the threshold and cost the
    same as one single-threaded product.
    """
    for start in range(0, len(a), GEMM_ROWS):
        stop = start + GEMM_ROWS
        np.matmul(a[start:stop], b, out=out[start:stop])


def _new_buffers(n: int) -> dict[str, Array]:
    names = ("a1", "s1", "d1", "dd1", "a2", "s2", "d2", "dd2", "beta", "back", "curv", "tmp")
    buffers = {name: np.empty((n, HIDDEN)) for name in names}
    buffers["jacobian"] = np.empty((n, 2 * HIDDEN))
    return buffers


def _inputs(positions: Array, circles: Array) -> Array:
    positions = np.asarray(positions, dtype=float)
    circles = np.asarray(circles, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions must have shape (n, 2), got {positions.shape}")
    if circles.shape != (len(positions), 3):
        raise ValueError(
            f"circles must have shape ({len(positions)}, 3) to match positions, got {circles.shape}"
        )
    return np.concatenate([positions, circles], axis=1)


__all__ = [
    "DEFAULT_WEIGHTS",
    "FORMAT",
    "FORMAT_VERSION",
    "TENSOR_SHAPES",
    "NeuralBarrier",
    "WeightsError",
    "read_safetensors",
    "read_sidecar",
    "sha256_file",
    "silu_derivatives",
    "write_safetensors",
]
