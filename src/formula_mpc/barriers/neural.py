"""Run-time neural barrier: the paper's MLP in numpy, invariant by construction (SPEC part 4).

The barrier keeps the paper's interface: a robot position ``p`` and one circle ``(c, r)``
give ``h`` [m^2]. What the network sees is only what the analytic barrier
``||p - c||^2 - (R_rob + r + s')^2`` depends on: the squared centre distance
``q = ||p - c||^2`` and the radius ``r``::

    z  = M [q; r] + m                      fixed input map (see below)
    y  = w3 . silu(W2 silu(W1 z + b1) + b2) + b3
    h  = L^2 y

so ``h`` is unchanged when the robot and the circle are translated or rotated together
(docs/neural_cbf.md, "Invariance", says why the absolute centre had to go). The fixed
affine map ``(M, m)`` scales ``q`` and ``r`` to about [-1, 1] over the training domain;
``L^2`` rescales the output to m^2. :mod:`formula_mpc.training` trains the network and
stores ``M``, ``m`` and ``L^2`` with the weights; here ``M`` and ``m`` are folded into
the first layer (``a1 = w_q q + w_r r + b1``) and ``L^2`` into the last.

Derivatives with respect to ``p`` follow from the scalar derivatives in ``q``
(``Delta = p - c``)::

    grad h = 2 h_q Delta
    hess h = 4 h_qq Delta Delta^T + 2 h_q I

with ``g1 = silu'(a1) w_q``, ``g2 = W2 g1`` (``da2/dq``), ``k2 = W2 (silu''(a1) w_q^2)``::

    h_q  = w3 . (silu'(a2) g2)
    h_qq = w3 . (silu''(a2) g2^2 + silu'(a2) k2)

and ``silu(a) = a s(a)``, ``silu' = s (1 + a (1 - s))``,
``silu'' = s (1 - s) (2 + a (1 - 2 s))``, ``s`` the logistic function. ``q`` is smooth in
``p`` (also at ``p = c``), so the Hessian exists everywhere.

Weights file: safetensors, read and written by the ``safetensors`` package behind the
size caps and checks of :mod:`formula_mpc.barriers.weights_file` (deterministic bytes);
a JSON sidecar with the same stem records the training configuration, the data seeds,
the validation figures, the certificate (:mod:`formula_mpc.barriers.certificate`) and the
file's sha256, which :meth:`NeuralBarrier.load` checks. Version 1 files (whose network
saw the absolute obstacle centre) are refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from formula_mpc.barriers.base import BarrierValues
from formula_mpc.barriers.weights_file import (
    WeightsError,
    read_safetensors,
    read_sidecar,
    sha256_file,
    write_safetensors,
)

Array = NDArray[np.float64]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
"""Folder of the shipped weights."""
DEFAULT_WEIGHTS = WEIGHTS_DIR / "default.safetensors"
"""The shipped default weights, trained by ``formula_mpc.training.train`` (default config)."""

FORMAT = "formula-mpc-neural-cbf"
"""Value of the ``format`` metadata entry of a weights file."""
FORMAT_VERSION = "2"
"""Value of the ``version`` metadata entry this reader understands (features ``q, r``)."""
HIDDEN = 64
"""Width of both hidden layers (paper IV-C)."""
FEATURES = 2
"""Network input: the squared centre distance ``q = ||p - c||^2`` and the radius ``r``."""

TENSOR_SHAPES: dict[str, tuple[int, ...]] = {
    "input_weight": (FEATURES, FEATURES),
    "input_bias": (FEATURES,),
    "fc1.weight": (HIDDEN, FEATURES),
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
"""Row block of the hidden-layer matrix products (see :func:`_matmul_rows`)."""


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


def silu(a: Array) -> Array:
    """``silu(a) = a s(a)`` elementwise, a new array."""
    return a * (0.5 + 0.5 * np.tanh(0.5 * a))


@dataclass(frozen=True)
class NetworkOutput:
    """The network and its first two derivatives in ``q`` at ``n`` points.

    Attributes:
        h: Values, shape ``(n,)`` [m^2].
        h_q: ``dh/dq``, shape ``(n,)`` [1].
        h_qq: ``d^2h/dq^2``, shape ``(n,)`` [1/m^2].
    """

    h: Array
    h_q: Array
    h_qq: Array


@dataclass(frozen=True, eq=False)
class NeuralBarrier:
    """Learned position barrier against circles, interchangeable with ``DistanceBarrier``.

    Build it with :meth:`load` or :meth:`from_tensors`. Arrays are the folded network
    (module docstring). On its own it is *uncertified*: the filter uses it through
    :class:`formula_mpc.barriers.certified.LearnedBarrier`, which holds its certificate,
    keeps every circle inside the certified domain and the rest on the analytic barrier.

    Attributes:
        w_q: First-layer weights on ``q = ||p - c||^2`` (input map folded in), shape
            ``(64,)`` [1/m^2].
        w_r: First-layer weights on the radius ``r``, shape ``(64,)`` [1/m].
        b1: First-layer bias, shape ``(64,)``.
        w2: Second-layer weights, shape ``(64, 64)``.
        b2: Second-layer bias, shape ``(64,)``.
        w3: Output weights times ``L^2``, shape ``(64,)`` [m^2].
        b3: Output bias times ``L^2`` [m^2].
        robot_radius: Robot radius the barrier was trained for [m].
        clearance: Surface clearance of the training target's zero level set [m].
        source: Where the weights came from (a path, or ``"<arrays>"``).
        sha256: Hex sha256 of the weights file, or ``None`` for arrays.
    """

    w_q: Array
    w_r: Array
    b1: Array
    w2: Array
    b2: Array
    w3: Array
    b3: float
    robot_radius: float
    clearance: float
    source: str = "<arrays>"
    sha256: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "_w2t", np.ascontiguousarray(self.w2.T))

    @classmethod
    def from_tensors(
        cls,
        tensors: dict[str, Array],
        metadata: dict[str, str],
        source: str = "<arrays>",
        sha256: str | None = None,
    ) -> NeuralBarrier:
        """Build from the unfolded tensors of a weights file (:data:`TENSOR_SHAPES`).

        Raises:
            WeightsError: for wrong keys, shapes, non-finite values or metadata.
        """
        missing = [key for key in METADATA_KEYS if key not in metadata]
        if missing:
            raise WeightsError(f"{source}: metadata lacks {missing}")
        if metadata["format"] != FORMAT:
            raise WeightsError(f"{source}: format {metadata['format']!r}, expected {FORMAT!r}")
        if metadata["version"] == "1":
            raise WeightsError(
                f"{source}: version 1 weights see the obstacle centre in absolute coordinates "
                "and fail off their training map (docs/neural_cbf.md); retrain them with "
                "`formula train`"
            )
        if metadata["version"] != FORMAT_VERSION:
            raise WeightsError(
                f"{source}: version {metadata['version']!r}, expected {FORMAT_VERSION!r}"
            )
        check_tensors(tensors, source)
        try:
            robot_radius = float(metadata["robot_radius"])
            clearance = float(metadata["clearance"])
        except ValueError:
            raise WeightsError(f"{source}: robot_radius and clearance must be numbers") from None
        if not (math.isfinite(robot_radius) and robot_radius > 0 and math.isfinite(clearance)):
            raise WeightsError(f"{source}: robot_radius must be positive and clearance finite")
        fc1 = tensors["fc1.weight"]
        w1 = fc1 @ tensors["input_weight"]
        scale = float(tensors["output_scale"][0])
        return cls(
            w_q=np.ascontiguousarray(w1[:, 0]),
            w_r=np.ascontiguousarray(w1[:, 1]),
            b1=fc1 @ tensors["input_bias"] + tensors["fc1.bias"],
            w2=tensors["fc2.weight"].copy(),
            b2=tensors["fc2.bias"].copy(),
            w3=scale * tensors["fc3.weight"][0],
            b3=scale * float(tensors["fc3.bias"][0]),
            robot_radius=robot_radius,
            clearance=clearance,
            source=source,
            sha256=sha256,
        )

    @classmethod
    def load(cls, path: str | Path | None = None) -> NeuralBarrier:
        """Load a weights file and check it against its sidecar's sha256.

        This checks the file, not the network: :func:`formula_mpc.barriers.certified.load`
        also re-proves the sidecar's certificate.

        Args:
            path: A ``.safetensors`` file with a ``.json`` sidecar of the same stem;
                ``None`` loads the shipped default (:data:`DEFAULT_WEIGHTS`).

        Raises:
            WeightsError: (a ``ValueError``) with a one-line message for a missing, too
                large, truncated or mismatched file (wrong keys or shapes, sha256).
        """
        weights = DEFAULT_WEIGHTS if path is None else Path(path)
        tensors, metadata = read_safetensors(weights)
        info = read_sidecar(weights)
        return cls.from_tensors(tensors, metadata, source=str(weights), sha256=info["sha256"])

    def network(self, q: Array, r: Array) -> NetworkOutput:
        """``h`` and its derivatives in ``q`` at ``n`` points ``(q, r)``.

        Args:
            q: Squared centre distances ``||p - c||^2``, shape ``(n,)`` [m^2].
            r: Circle radii, shape ``(n,)`` [m].
        """
        q = np.asarray(q, dtype=float).reshape(-1)
        r = np.asarray(r, dtype=float).reshape(-1)
        n = len(q)
        a1 = np.multiply.outer(q, self.w_q)
        a1 += np.multiply.outer(r, self.w_r)
        a1 += self.b1
        s1, d1, dd1 = silu_derivatives(a1)
        # One product for a2, da2/dq and d2a2/dq2: [silu(a1); silu'(a1) w_q; silu''(a1) w_q^2].
        stacked = np.empty((3 * n, HIDDEN))
        stacked[:n] = s1
        np.multiply(d1, self.w_q, out=stacked[n : 2 * n])
        np.multiply(dd1, self.w_q * self.w_q, out=stacked[2 * n :])
        out = np.empty_like(stacked)
        _matmul_rows(stacked, self._w2t, out)  # type: ignore[attr-defined]
        a2, g2, k2 = out[:n], out[n : 2 * n], out[2 * n :]
        a2 += self.b2
        s2, d2, dd2 = silu_derivatives(a2)
        h = s2 @ self.w3 + self.b3
        h_q = (d2 * g2) @ self.w3
        k2 *= d2
        g2 *= g2
        g2 *= dd2
        g2 += k2
        return NetworkOutput(h=h, h_q=h_q, h_qq=g2 @ self.w3)

    def value_at(self, q: Array, r: Array) -> Array:
        """``h`` only at points ``(q, r)``, shape ``(n,)`` [m^2]; cheaper than :meth:`network`."""
        a1 = np.multiply.outer(np.asarray(q, dtype=float).reshape(-1), self.w_q)
        a1 += np.multiply.outer(np.asarray(r, dtype=float).reshape(-1), self.w_r)
        a1 += self.b1
        s1 = silu(a1)
        a2 = np.empty_like(s1)
        _matmul_rows(s1, self._w2t, a2)  # type: ignore[attr-defined]
        a2 += self.b2
        return silu(a2) @ self.w3 + self.b3

    def value(self, positions: Array, circles: Array) -> Array:
        """Barrier values only, shape ``(n,)`` [m^2]; cheaper than :meth:`evaluate`."""
        delta, circles = _relative(positions, circles)
        return self.value_at(np.einsum("ni,ni->n", delta, delta), circles[:, 2])

    def evaluate(self, positions: Array, circles: Array) -> BarrierValues:
        """Value, gradient and Hessian in position for ``n`` pairs in one batched pass.

        Args:
            positions: Robot positions, shape ``(n, 2)`` [m].
            circles: Circles ``[x, y, r]``, shape ``(n, 3)`` [m].

        Returns:
            ``h (n,)`` [m^2], ``grad (n, 2)`` [m], ``hess (n, 2, 2)`` [1].
        """
        delta, circles = _relative(positions, circles)
        out = self.network(np.einsum("ni,ni->n", delta, delta), circles[:, 2])
        grad = (2.0 * out.h_q)[:, None] * delta
        hess = (4.0 * out.h_qq)[:, None, None] * (delta[:, :, None] * delta[:, None, :])
        hess[:, 0, 0] += 2.0 * out.h_q
        hess[:, 1, 1] += 2.0 * out.h_q
        return BarrierValues(h=out.h, grad=grad, hess=hess)


def _matmul_rows(a: Array, b: Array, out: Array) -> None:
    """``out = a @ b`` in blocks of :data:`GEMM_ROWS` rows.

    OpenBLAS runs a matrix product on several threads above a size threshold; on a busy
    machine the helper thread waits for a core and a product of a few hundred rows takes
    milliseconds instead of tens of microseconds (docs/neural_cbf.md, "Timings"). Blocks of
    32 rows stay below the threshold and cost the same as one single-threaded product.
    """
    for start in range(0, len(a), GEMM_ROWS):
        stop = start + GEMM_ROWS
        np.matmul(a[start:stop], b, out=out[start:stop])


def _relative(positions: Array, circles: Array) -> tuple[Array, Array]:
    """``(p - c (n, 2), circles (n, 3))``, the shapes checked."""
    positions = np.asarray(positions, dtype=float)
    circles = np.asarray(circles, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise ValueError(f"positions must have shape (n, 2), got {positions.shape}")
    if circles.shape != (len(positions), 3):
        raise ValueError(
            f"circles must have shape ({len(positions)}, 3) to match positions, got {circles.shape}"
        )
    return positions - circles[:, :2], circles


__all__ = [
    "DEFAULT_WEIGHTS",
    "FEATURES",
    "FORMAT",
    "FORMAT_VERSION",
    "TENSOR_SHAPES",
    "NetworkOutput",
    "NeuralBarrier",
    "WeightsError",
    "read_safetensors",
    "read_sidecar",
    "sha256_file",
    "silu",
    "silu_derivatives",
    "write_safetensors",
]
