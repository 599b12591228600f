"""Time ``formula animate`` on a ``paper-8`` FORMULA run (target: <= 30 s on 2 cores).

Run on demand (not a test)::

    python benchmarks/bench_animate.py                  # seed 0, default frame plan
    python benchmarks/bench_animate.py --rounds 3 --every 1

The run is simulated first into a temporary folder (not timed), then animated ``--rounds``
times from its files (:func:`formula_mpc.viz.animate_run`, GIF only: the MP4 is skipped
so that the number does not depend on whether ffmpeg is installed). Prints wall and
process CPU seconds per round, the frame count and the GIF's size.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from PIL import Image

from _machine import machine
from formula_mpc.run import run
from formula_mpc.viz import animate_run

TARGET_S = 30.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--every", type=int, default=None, help="frame skip (default: real time)")
    parser.add_argument("--fps", type=float, default=None)
    args = parser.parse_args()
    print(machine())
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "paper-8"
        started = time.perf_counter()
        result = run("paper-8", "formula", seed=args.seed, out=folder, plots=False)
        print(
            f"paper-8 seed {args.seed} formula: {result.metrics['steps']} steps simulated in "
            f"{time.perf_counter() - started:.1f} s (not timed below)"
        )
        walls = []
        for round_ in range(args.rounds):
            wall, cpu = time.perf_counter(), time.process_time()
            gif = animate_run(folder, Path(tmp) / "a.gif", args.fps, args.every, mp4=False)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            walls.append(wall)
            with Image.open(gif) as image:
                frames = image.n_frames
            size = gif.stat().st_size / 1e6
            print(
                f"round {round_}: {wall:.2f} s wall, {cpu:.2f} s cpu, {frames} frames, "
                f"{size:.2f} MB"
            )
    best = min(walls)
    print(
        f"best {best:.2f} s, median {sorted(walls)[len(walls) // 2]:.2f} s "
        f"(target <= {TARGET_S:g} s)"
    )
    return 0 if best <= TARGET_S else 1


if __name__ == "__main__":
    sys.exit(main())
