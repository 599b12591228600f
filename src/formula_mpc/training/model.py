"""The neural CBF of paper IV-C as a torch module, and its export to a weights file.

``h(p, c, r) = L^2 * MLP(M [q; r] + m)`` with ``q = ||p - c||^2``, the paper's MLP
(hidden layers 64 -> 64, SiLU, linear output) on the two invariant features, and the fixed
affine map of :func:`input_map`. The map and the output scale are buffers (not trained)
stored with the weights, so the run-time
:class:`formula_mpc.barriers.neural.NeuralBarrier` reproduces this module exactly.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from formula_mpc.barriers.neural import FEATURES, FORMAT, FORMAT_VERSION, HIDDEN
from formula_mpc.barriers.weights_file import write_safetensors
from formula_mpc.config import TrainConfig

Array = NDArray[np.float64]


def input_map(config: TrainConfig) -> tuple[Array, Array]:
    """Fixed affine map ``z = M [q; r] + m`` of the features.

    ``z = [2 q / q_max - 1, (r - r_mid) / r_half]`` with ``q_max`` the squared centre
    distance at the far edge of the domain (``R_rob + r_max + max_gap``)^2 and the radius
    scaled to [-1, 1] over ``obstacle_radius_range``: both features of order one where the
    barrier is used.

    Returns:
        ``M`` of shape ``(2, 2)`` and ``m`` of shape ``(2,)``.
    """
    r0, r1 = config.obstacle_radius_range
    q_max = (config.robot.radius + r1 + config.max_gap) ** 2
    M = np.diag([2.0 / q_max, 2.0 / (r1 - r0)])
    m = np.array([-1.0, -(r0 + r1) / (r1 - r0)])
    return M, m


def features(positions: torch.Tensor, circles: torch.Tensor) -> torch.Tensor:
    """``[q, r]`` per pair, shape ``(B, 2)``: squared centre distance [m^2] and radius [m]."""
    delta = positions - circles[..., :2]
    return torch.stack([(delta * delta).sum(-1), circles[..., 2]], dim=-1)


class NeuralCBF(nn.Module):
    """``h(p, c, r)`` [m^2]: the paper's MLP on ``(||p - c||^2, r)`` behind a fixed input
    map and output scale.

    Args:
        config: Supplies the input map and ``L``.
        generator: Draws the initial weights (PyTorch's default ``Linear`` ranges,
            uniform in ``+-1/sqrt(fan_in)``), so no global seed is touched.
        dtype: Parameter dtype.
    """

    def __init__(
        self,
        config: TrainConfig,
        generator: torch.Generator,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        M, m = input_map(config)
        self.register_buffer("input_weight", torch.tensor(M, dtype=dtype))
        self.register_buffer("input_bias", torch.tensor(m, dtype=dtype))
        self.register_buffer("output_scale", torch.tensor([config.position_scale**2], dtype=dtype))
        self.fc1 = nn.Linear(FEATURES, HIDDEN, dtype=dtype)
        self.fc2 = nn.Linear(HIDDEN, HIDDEN, dtype=dtype)
        self.fc3 = nn.Linear(HIDDEN, 1, dtype=dtype)
        with torch.no_grad():
            for layer in (self.fc1, self.fc2, self.fc3):
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)

    def forward(self, positions: torch.Tensor, circles: torch.Tensor) -> torch.Tensor:
        """Barrier values, shape ``(B,)``, for positions ``(B, 2)`` and circles ``(B, 3)``."""
        z = features(positions, circles) @ self.input_weight.T + self.input_bias
        y = self.fc3(nn.functional.silu(self.fc2(nn.functional.silu(self.fc1(z)))))
        return self.output_scale * y.squeeze(-1)


def export_tensors(model: NeuralCBF) -> dict[str, Array]:
    """The module's tensors as float64 numpy arrays, keyed as in the weights file."""
    return {
        name: tensor.detach().cpu().to(torch.float64).numpy().copy()
        for name, tensor in model.state_dict().items()
    }


def save_weights(model: NeuralCBF, config: TrainConfig, path: Path) -> None:
    """Write the weights as safetensors (float64, deterministic bytes) with the metadata.

    The metadata carries ``format``, ``version``, ``robot_radius`` and ``clearance``
    [m], which :class:`formula_mpc.barriers.neural.NeuralBarrier` requires.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    write_safetensors(path, export_tensors(model), weights_metadata(config))


def weights_metadata(config: TrainConfig) -> dict[str, str]:
    """The safetensors ``__metadata__`` entries (strings) of a weights file."""
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "robot_radius": repr(config.robot.radius),
        "clearance": repr(config.clearance),
    }


__all__ = [
    "NeuralCBF",
    "export_tensors",
    "features",
    "input_map",
    "save_weights",
    "weights_metadata",
]
