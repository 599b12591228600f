"""Simulate a scenario, export the run as an MCAP log and read it back (needs
formula-mpc[log]); prints the number of messages per topic and the first pose.

    python examples/open_mcap_log.py                        # paper-4, whole run
    python examples/open_mcap_log.py --duration 3 --out /tmp/log

Open the ``run.mcap`` in Foxglove: the 3D panel shows ``/scene``, a plot panel the fields
of ``/robots/<name>/control`` (docs/mcap.md).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

from mcap.reader import make_reader

from formula_mpc.mcap_log import export_mcap
from formula_mpc.run import run
from formula_mpc.scenarios import load_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-4")
    parser.add_argument("--controller", default="formula")
    parser.add_argument("--duration", type=float, default=None, help="cut the run [s]")
    parser.add_argument("--out", default="runs/mcap-example", help="run folder")
    args = parser.parse_args()

    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        scenario = scenario.model_copy(update={"duration": args.duration})
    run(scenario, args.controller, out=args.out, plots=False)
    path = export_mcap(args.out)

    counts: Counter[str] = Counter()
    first_pose = None
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            counts[f"{channel.topic} ({schema.name})"] += 1
            if first_pose is None and schema.name == "foxglove.PoseInFrame":
                first_pose = (channel.topic, json.loads(message.data)["pose"]["position"])
    print(f"{path}:")
    for topic, count in sorted(counts.items()):
        print(f"  {count:6d}  {topic}")
    print(f"first pose: {first_pose}")


if __name__ == "__main__":
    main()
