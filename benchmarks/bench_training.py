"""Time training and certifying the neural CBF at the default size (target <= 15 min).

Run on demand (not a test)::

    python benchmarks/bench_training.py                  # default config, writes to a temp dir
    python benchmarks/bench_training.py --small          # the test preset
    python benchmarks/bench_training.py --out weights/   # keep the files

Prints the seconds of each phase (closed-loop data generation, stage 1, stage 2, the
certificate, validation), the steps per second of each stage, the machine, and whether the
whole of ``train`` (train, certify, validate, write) fits the 15-minute target on this
machine (issue 16), as a ratio to the target. Other processes on the machine slow the
stages down: record the load average with the numbers. Exit status 1 when the target is
missed or the certificate refuses the weights.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
from pathlib import Path

from formula_mpc.barriers.certificate import CertificateError
from formula_mpc.config import TrainConfig
from formula_mpc.training import train

TARGET_S = 900.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="use TrainConfig.small()")
    parser.add_argument("--out", type=Path, default=None, help="keep the files here")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    config = TrainConfig.small() if args.small else TrainConfig()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out if args.out is not None else Path(tmp)
        try:
            report = train(config, out, progress=not args.no_progress)
        except CertificateError as exc:
            print(f"refused: {exc}")
            return 1
    t = report.timings
    load = os.getloadavg()
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, torch threads {config.threads}"
    )
    print(f"data (closed-loop runs, samples): {t['data']:7.1f} s")
    print(
        f"stage 1 ({config.stage1_steps} steps):      {t['stage1']:7.1f} s  "
        f"({config.stage1_steps / max(t['stage1'], 1e-9):.0f} steps/s)"
    )
    print(
        f"stage 2 ({config.stage2_steps} steps):      {t['stage2']:7.1f} s  "
        f"({config.stage2_steps / max(t['stage2'], 1e-9):.0f} steps/s)"
    )
    cert = report.certificate
    print(
        f"certificate:                      {t['certificate']:7.1f} s  ({cert['boxes']} boxes, "
        f"safe clearance {cert['safe_clearance']:.4f} m, unsafe {cert['unsafe_clearance']:.4f} m)"
    )
    print(f"validation:                       {t['validation']:7.1f} s")
    met = t["total"] <= TARGET_S
    print(
        f"total:                            {t['total']:7.1f} s = {t['total'] / TARGET_S:.2f} x "
        f"the {TARGET_S:.0f} s target ({'met' if met else 'missed'}), sha256 {report.sha256[:16]}"
    )
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
