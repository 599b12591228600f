"""Time both training stages of the neural CBF at the default size (target <= 10 min).

Run on demand (not a test)::

    python benchmarks/bench_training.py                  # default config, writes to a temp dir
    python benchmarks/bench_training.py --small          # the test preset
    python benchmarks/bench_training.py --out weights/   # keep the files

Prints the seconds of each phase (closed-loop data generation, stage 1, stage 2,
validation), the steps per second of each stage, the machine, and whether stage 1 plus
stage 2 plus the data they need fit the 10-minute target on this machine (issue 4). Other
processes on the machine slow the stages down: record the load average with the numbers.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
from pathlib import Path

from formula_mpc.config import TrainConfig
from formula_mpc.training import train

TARGET_S = 600.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="use TrainConfig.small()")
    parser.add_argument("--out", type=Path, default=None, help="keep the files here")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    config = TrainConfig.small() if args.small else TrainConfig()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out if args.out is not None else Path(tmp)
        report = train(config, out, progress=not args.no_progress)
    t = report.timings
    training = t["data"] + t["stage1"] + t["stage2"]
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
    print(f"validation:                       {t['validation']:7.1f} s")
    print(
        f"data + both stages:               {training:7.1f} s "
        f"(target <= {TARGET_S:.0f} s: {'met' if training <= TARGET_S else 'missed'})"
    )
    print(f"total:                            {t['total']:7.1f} s, sha256 {report.sha256[:16]}")
    return 0 if training <= TARGET_S else 1


if __name__ == "__main__":
    raise SystemExit(main())
