"""Training of the neural CBF (paper III-B, IV-C); needs the ``train`` extra (torch).

The run-time barrier, :class:`formula_mpc.barriers.neural.NeuralBarrier`, needs numpy and
safetensors only; torch is imported only inside this package.

Example:
    >>> from formula_mpc.config import TrainConfig
    >>> from formula_mpc.training import train
    >>> report = train(TrainConfig.small(), "weights/")  # doctest: +SKIP
    >>> report.validation["grid"]["false_safe"]  # doctest: +SKIP
    0
"""

from formula_mpc.training.trainer import TrainReport, train

__all__ = ["TrainReport", "train"]
