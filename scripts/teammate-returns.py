#!/usr/bin/env python3
"""How often an agent's lidar reading is not the obstacle nearest to it, by that obstacle's distance.

Reads an episode trace (docs/TRACE.md), e.g.

    relform eval --checkpoint RUN --level 3 --episodes 100 --seed 1000 --trace runs/l3.jsonl
    scripts/teammate-returns.py runs/l3.jsonl

For every step of an acting agent with an obstacle's surface within 1 m of its centre, the reading
(`lidar_min`) is "hidden" when it is shorter than that surface: something nearer, a teammate, is
what the agent observes. With `lidar.mask_teammates` the reading passes over teammates and
nothing is hidden (docs/SIM.md).
"""

import json
import math
import sys
from collections import defaultdict


def main(path):
    scenario = None
    by_distance = defaultdict(lambda: [0, 0])  # 0.1 m bin -> [steps, hidden]
    with open(path) as trace:
        for line in trace:
            record = json.loads(line)
            if record["type"] == "episode":
                scenario = record
                continue
            if not scenario["obstacles"]:
                continue
            for agent in record["agents"]:
                if agent["frozen"] or not agent["active"]:
                    continue
                surface = min(
                    math.hypot(x - agent["x"], y - agent["y"]) - r
                    for x, y, r in scenario["obstacles"]
                )
                if surface > 1.0:
                    continue
                reading = agent["lidar_min"]
                counts = by_distance[round(surface, 1)]
                counts[0] += 1
                # 2 cm of slack: the reading comes from the nearest ray, not the exact bearing.
                counts[1] += reading is not None and reading[0] < surface - 0.02
    print("obstacle surface (m) | steps | reading is something nearer")
    for distance in sorted(by_distance):
        steps, hidden = by_distance[distance]
        print(f"{distance:.1f} | {steps} | {100 * hidden / steps:.0f} %")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} TRACE.jsonl")
    main(sys.argv[1])
