"""Time the run-time neural barrier (value, gradient, Hessian) against torch autograd.

Run on demand (not a test)::

    python benchmarks/bench_barrier.py                  # 9 robots x 20 obstacles
    python benchmarks/bench_barrier.py --pairs 1 16 180 256 --repeats 3000

Each size evaluates the shipped default weights on random (robot, circle) pairs in one
batched call: ``numpy`` is :meth:`formula_mpc.barriers.neural.NeuralBarrier.evaluate`
(hand-written forward, gradient and Hessian, float64); ``torch`` is the same network in
float64 with autograd (forward, ``autograd.grad`` with ``create_graph=True``, then one
backward pass per gradient component for the Hessian), the in-run reference. The two run
in alternating blocks of 100 calls, so both see the same machine load; the table gives
medians and the ratio. ``guarded`` is what the safety filter calls: the certified
:class:`~formula_mpc.barriers.certified.LearnedBarrier` (domain check, the run's shift,
the analytic barrier outside the domain) on the same pairs, timed in the same blocks.
Target (issue 4): numpy <= 0.4 ms for 180 pairs, for both.

numpy's BLAS threads (``OPENBLAS_NUM_THREADS``) matter on a shared 2-core machine: with
another busy process, a multi-threaded (180 x 64) @ (64 x 64) product can wait for a core
for milliseconds. The header prints the setting; compare
``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_barrier.py``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from formula_mpc.barriers.certified import certified_barrier
from formula_mpc.barriers.neural import DEFAULT_WEIGHTS, NeuralBarrier, read_safetensors

BLOCK = 100
TARGET_MS = 0.4
TARGET_PAIRS = 180


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, nargs="+", default=[TARGET_PAIRS])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import torch

    from formula_mpc.config import TrainConfig
    from formula_mpc.training.loss import barrier_derivatives
    from formula_mpc.training.model import NeuralCBF

    torch.set_num_threads(1)
    barrier = NeuralBarrier.load()
    guarded = certified_barrier(None, barrier.robot_radius, 0.07)
    tensors, _ = read_safetensors(DEFAULT_WEIGHTS)
    model = NeuralCBF(TrainConfig(), torch.Generator().manual_seed(0), dtype=torch.float64)
    model.load_state_dict({k: torch.tensor(v) for k, v in tensors.items()})
    rng = np.random.default_rng(args.seed)
    blas = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load "
        f"{os.getloadavg()[0]:.2f}, numpy {np.__version__} (OPENBLAS_NUM_THREADS={blas}), "
        f"torch {torch.__version__} (1 thread), {args.repeats} repeats"
    )
    print(
        f"{'pairs':>6} {'numpy ms':>9} {'guarded ms':>10} {'torch ms':>9} {'ratio':>6}  max |diff|"
    )
    failed = False
    for n in args.pairs:
        centres = rng.uniform((0.0, 0.0), (10.0, 4.5), size=(n, 2))
        circles = np.column_stack([centres, rng.uniform(0.1, 0.35, size=n)])
        positions = centres + rng.normal(0.0, 0.7, size=(n, 2))
        p_t, c_t = torch.tensor(positions), torch.tensor(circles)
        numpy_times, guarded_times, torch_times = [], [], []
        for _ in range(max(1, args.repeats // BLOCK)):
            for _ in range(BLOCK):
                tic = time.perf_counter()
                values = barrier.evaluate(positions, circles)
                numpy_times.append(time.perf_counter() - tic)
            for _ in range(BLOCK):
                tic = time.perf_counter()
                guarded.evaluate(positions, circles)
                guarded_times.append(time.perf_counter() - tic)
            for _ in range(BLOCK):
                tic = time.perf_counter()
                h, grad, hess = barrier_derivatives(model, p_t, c_t)
                torch_times.append(time.perf_counter() - tic)
        diff = max(
            np.abs(values.h - h.detach().numpy()).max(),
            np.abs(values.grad - grad.detach().numpy()).max(),
            np.abs(values.hess - hess.detach().numpy()).max(),
        )
        t_np = 1e3 * statistics.median(numpy_times)
        t_guarded = 1e3 * statistics.median(guarded_times)
        t_torch = 1e3 * statistics.median(torch_times)
        print(
            f"{n:>6} {t_np:>9.3f} {t_guarded:>10.3f} {t_torch:>9.3f} {t_torch / t_np:>6.1f}  "
            f"{diff:.1e}"
        )
        if n == TARGET_PAIRS and max(t_np, t_guarded) > TARGET_MS:
            failed = True
    if TARGET_PAIRS in args.pairs:
        print(
            f"target: numpy and guarded <= {TARGET_MS} ms for {TARGET_PAIRS} pairs: "
            f"{'missed' if failed else 'met'}"
        )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
