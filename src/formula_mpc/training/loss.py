"""The training loss: paper eq. (lcbf) for the unicycle, plus sigma ||u_check - u_hat||^2.

For a batch of ``B`` (state, circle, nominal input) samples with analytic labels
``h_true`` (safe where ``h_true >= 0``), the loss is, with each sum over a set divided by
``B`` (batch means, so that the weights do not depend on the batch size)::

    L = 1/B sum_safe   max(0, gamma - h)                          paper eq. (lcbf), term 1
      + 1/B sum_unsafe max(0, gamma + h)                          term 2
      + 1/B sum_{X_h}  max(0, gamma - psi(x, u_check) / k0)       term 3 (derivative)
      + sigma / B sum_{X_h} ||u_check - u0||_W^2                  L_u (paper III-B)
      + w_reg / B sum_near (h - h_true)^2                         regression (stage 1)

**Derivative term (relative degree two).** A position barrier has ``L_g h = 0`` for
``u = [a, omega]`` (SPEC: "Relative degree"), so the paper's ``L_f h + L_g h u + alpha(h)``
cannot involve ``u``. Term 3 uses the exponential CBF condition the run-time filter
enforces (:mod:`formula_mpc.safety_filter`), with the linear class-K functions
``alpha1(h) = alpha1 h`` and ``alpha2(psi1) = alpha2 psi1`` (rates from
:class:`~formula_mpc.config.BarrierFilterConfig`, ``k1 = alpha1 + alpha2``,
``k0 = alpha1 alpha2``)::

    psi(x, u) = h_ddot + k1 h_dot + k0 h = A u - b,
    A = [grad h . c, v grad h . c_perp],
    b = -share (q^T H q + k1 grad h . q + k0 h),

with ``c`` the heading, ``c_perp`` its left normal, ``q`` the velocity relative to the
circle, ``H`` the Hessian of ``h`` in position and ``share`` 1 for an obstacle, 1/2 for a
neighbour (each robot of a pair enforces half, as the filter does). ``grad h`` and ``H``
come from torch autograd with ``create_graph=True``, so the loss differentiates through
them. The hinge acts on ``psi / k0 = h + (k1 / k0) h_dot + h_ddot / k0``, the same
condition in the units of ``h``, so that ``gamma`` is one margin for all three terms.

``X_h`` is the set of safe samples at which *some* admissible input meets the analytic
barrier's row (``Batch.feasible``): at a state such as full speed a few centimetres in
front of an obstacle no position barrier near the analytic one can satisfy the
condition, and the only way the hinge could decrease there is by raising ``h`` (shrinking
the safe set's complement), which is exactly wrong.

**Refined input.** ``u_check`` is the filter's answer for this one row, in closed form
and differentiable in the network weights: with ``u0 = clip(u_hat)`` into the input box
and ``W = diag(1, input_weight_omega)`` the filter's metric,

    u_check = clip(u0 + max(0, b - A u0) / (A W^-1 A^T + eps) W^-1 A^T),

the minimiser of ``||u - u0||_W^2`` subject to ``A u >= b`` (exact when the row is the
only active constraint), then clipped into the box. Term 3 is therefore non-zero where
the learned row cannot be met within the input bounds, and ``L_u`` penalises how far the
learned constraint pushes the MPC input: it keeps the barrier from being needlessly
conservative. ``L_u`` is measured in the filter's metric ``W`` (the paper's Euclidean norm
is ``W = I``), so it counts the deviation the run-time filter would actually make.

The regression term covers the samples within ``regression_range`` of the circle
(``Batch.regress``), where the filter ever evaluates the barrier.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from formula_mpc.config import TrainConfig
from formula_mpc.training.model import NeuralCBF

_EPS = 1.0e-9
"""Regularises ``A W^-1 A^T`` where the row vanishes (robot at rest, facing sideways) [m^2]."""

LOSS_TERMS = ("safe", "unsafe", "cbf", "control", "regression")
"""Names of the unweighted loss terms, in the order they are reported."""


@dataclass(frozen=True)
class Batch:
    """A mini-batch of training pairs as torch tensors.

    Attributes:
        positions: Robot positions, shape ``(B, 2)`` [m].
        circles: Circles ``[x, y, r]``, shape ``(B, 3)`` [m].
        heading: Robot headings, shape ``(B,)`` [rad].
        speed: Robot speeds, shape ``(B,)`` [m/s].
        other_velocity: Circle velocities, shape ``(B, 2)`` [m/s].
        share: Fraction of the condition the robot enforces, shape ``(B,)``.
        u_hat: Nominal inputs, shape ``(B, 2)`` [m/s^2, rad/s].
        lower: Input box lower corners, shape ``(B, 2)``.
        upper: Input box upper corners, shape ``(B, 2)``.
        h_true: Analytic barrier at the training clearance, shape ``(B,)`` [m^2].
        feasible: 1 where the analytic barrier's row is feasible in the box, shape ``(B,)``.
        regress: 1 where the regression term applies, shape ``(B,)``.
    """

    positions: torch.Tensor
    circles: torch.Tensor
    heading: torch.Tensor
    speed: torch.Tensor
    other_velocity: torch.Tensor
    share: torch.Tensor
    u_hat: torch.Tensor
    lower: torch.Tensor
    upper: torch.Tensor
    h_true: torch.Tensor
    feasible: torch.Tensor
    regress: torch.Tensor


def barrier_derivatives(
    model: NeuralCBF, positions: torch.Tensor, circles: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``h (B,)``, ``grad (B, 2)`` and ``hess (B, 2, 2)`` in position, differentiable."""
    p = positions.detach().clone().requires_grad_(True)
    h = model(p, circles)
    (grad,) = torch.autograd.grad(h.sum(), p, create_graph=True)
    (row_x,) = torch.autograd.grad(grad[:, 0].sum(), p, create_graph=True)
    (row_y,) = torch.autograd.grad(grad[:, 1].sum(), p, create_graph=True)
    return h, grad, torch.stack([row_x, row_y], dim=1)


def cbf_rows(
    batch: Batch,
    h: torch.Tensor,
    grad: torch.Tensor,
    hess: torch.Tensor,
    alpha1: float,
    alpha2: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exponential-CBF rows ``A u >= b`` with the fixed rates ``alpha1, alpha2`` (torch twin
    of ``safety_filter.cbf_rows`` wherever ``psi1 = h_dot + alpha1 h >= 0``).

    Returns:
        ``A`` of shape ``(B, 2)`` and ``b`` of shape ``(B,)``.
    """
    cos, sin = torch.cos(batch.heading), torch.sin(batch.heading)
    heading = torch.stack([cos, sin], dim=-1)
    normal = torch.stack([-sin, cos], dim=-1)
    q = batch.speed[:, None] * heading - batch.other_velocity
    h_dot = (grad * q).sum(-1)
    curvature = torch.einsum("bi,bij,bj->b", q, hess, q)
    A = torch.stack([(grad * heading).sum(-1), batch.speed * (grad * normal).sum(-1)], dim=-1)
    # The fixed rates of the paper's condition. The run-time filter raises alpha1 to
    # -h_dot / h where psi1 < 0; in the loss that term, -h_dot^2 / h, rewards raising h
    # without bound near the boundary and drives the zero level set into the obstacle.
    b = -batch.share * (curvature + (alpha1 + alpha2) * h_dot + alpha1 * alpha2 * h)
    return A, b


def project_one_row(
    u_hat: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    weights: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable ``u_check`` of the module docstring.

    Args:
        u_hat: Nominal inputs, shape ``(B, 2)``.
        A: Rows, shape ``(B, 2)``.
        b: Bounds, shape ``(B,)``.
        lower: Box lower corners, shape ``(B, 2)``.
        upper: Box upper corners, shape ``(B, 2)``.
        weights: Diagonal of ``W``, shape ``(2,)``.

    Returns:
        ``(u_check, u0)``: the refined input and the box-clipped nominal input, ``(B, 2)``.
    """
    u0 = torch.clamp(u_hat, lower, upper)
    w_inv_a = A / weights
    deficit = torch.relu(b - (A * u0).sum(-1))
    step = deficit / ((A * w_inv_a).sum(-1) + _EPS)
    return torch.clamp(u0 + step[:, None] * w_inv_a, lower, upper), u0


def loss_terms(model: NeuralCBF, batch: Batch, config: TrainConfig) -> dict[str, torch.Tensor]:
    """The unweighted terms of the module docstring, each a scalar tensor."""
    h, grad, hess = barrier_derivatives(model, batch.positions, batch.circles)
    gamma = config.gamma
    n = h.shape[0]
    safe = (batch.h_true >= 0).to(h.dtype)
    A, b = cbf_rows(batch, h, grad, hess, config.filter.alpha1, config.filter.alpha2)
    weights = torch.tensor([1.0, config.filter.input_weight_omega], dtype=h.dtype)
    u_check, u0 = project_one_row(batch.u_hat, A, b, batch.lower, batch.upper, weights)
    # psi / (alpha1 alpha2) = h + (1/alpha1 + 1/alpha2) h_dot + h_ddot / (alpha1 alpha2):
    # the same condition in the units of h, so that gamma is one margin for all terms.
    psi = ((A * u_check).sum(-1) - b) / (config.filter.alpha1 * config.filter.alpha2)
    deviation = (weights * (u_check - u0) ** 2).sum(-1)
    in_xh = safe * batch.feasible
    return {
        "safe": (safe * torch.relu(gamma - h)).sum() / n,
        "unsafe": ((1.0 - safe) * torch.relu(gamma + h)).sum() / n,
        "cbf": (in_xh * torch.relu(gamma - psi)).sum() / n,
        "control": (in_xh * deviation).sum() / n,
        "regression": (batch.regress * (h - batch.h_true) ** 2).sum() / n,
    }


def total_loss(
    terms: dict[str, torch.Tensor], config: TrainConfig, regression_weight: float
) -> torch.Tensor:
    """``safe + unsafe + cbf + sigma control + regression_weight regression``."""
    return (
        terms["safe"]
        + terms["unsafe"]
        + terms["cbf"]
        + config.sigma * terms["control"]
        + regression_weight * terms["regression"]
    )


__all__ = [
    "LOSS_TERMS",
    "Batch",
    "barrier_derivatives",
    "cbf_rows",
    "loss_terms",
    "project_one_row",
    "total_loss",
]
