"""Simulate a scenario with FORMULA and animate the run folder (GIF; MP4 with ffmpeg).

    python examples/make_animation.py                       # paper-4, whole run
    python examples/make_animation.py --duration 3 --out /tmp/anim

The same as ``formula run --scenario paper-4 --controller formula --out DIR`` followed by
``formula animate DIR``.
"""

from __future__ import annotations

import argparse

from PIL import Image

from formula_mpc.run import run
from formula_mpc.scenarios import load_scenario
from formula_mpc.viz import animate_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-4")
    parser.add_argument("--controller", default="formula")
    parser.add_argument("--duration", type=float, default=None, help="cut the run [s]")
    parser.add_argument("--out", default="runs/animation-example", help="run folder")
    args = parser.parse_args()

    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        scenario = scenario.model_copy(update={"duration": args.duration})
    result = run(scenario, args.controller, out=args.out, plots=False)
    gif = animate_run(args.out)
    with Image.open(gif) as image:
        frames, size = image.n_frames, image.size
    print(f"{result.metrics['steps']} steps -> {gif}: {frames} frames of {size[0]}x{size[1]} px")


if __name__ == "__main__":
    main()
