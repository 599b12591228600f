"""The header line every benchmark prints: date, CPU, core count, load and versions."""

from __future__ import annotations

import datetime
import os
import platform

import numpy as np


def machine(extra: str = "") -> str:
    """``date  CPU model, nproc N, load average a b c; Python x, numpy y[, extra]``."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return (
        f"{datetime.date.today()}  {cpu}, nproc {os.cpu_count()}, load average "
        f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; Python {platform.python_version()}, "
        f"numpy {np.__version__}" + (f", {extra}" if extra else "")
    )
