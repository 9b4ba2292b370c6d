"""A feeder's own yearly load shapes, as the power environment applies them,
against OpenDSS's reading of the same script.

`learner eval --env power:CASE --dump-readings DIR --set load_sigma=0` (with
`profile` empty, so each load follows its `yearly=` shape) writes
`DIR/loads.csv`: the drawn 15-minute `time` and each load's multiplier. With
no per-load factor, each multiplier must be the value OpenDSS's LoadShape
named by that load's `Yearly` gives at that time (`Pmult`, after its
`action=normalize`), at the shape's own interval. OpenDSS parses the script
itself, so this checks our LoadShape reading and each load's shape.

Usage: opendss_shapes.py MASTER.dss DIR/loads.csv
"""

import csv
import math
import sys

from dss import DSS


def main():
    master, path = sys.argv[1], sys.argv[2]
    step, factors = None, {}
    with open(path) as f:
        for r in csv.DictReader(f):
            if r["load"] == "time":
                step = int(r["factor"])
            elif r["load"] == "loadmult":
                if float(r["factor"]) != 1.0:
                    sys.exit(f"{path}: loadmult {r['factor']}: the loads do not follow their own shapes")
            elif r["load"] == "start_level":
                continue
            else:
                factors[r["load"].lower()] = float(r["factor"])
    if step is None:
        sys.exit(f"{path}: no `time` row")
    DSS.Text.Command = "clear"
    DSS.Text.Command = f'compile "{master}"'
    ckt = DSS.ActiveCircuit
    shapes, mults = ckt.LoadShapes, {}
    i = shapes.First
    while i > 0:
        hours = shapes.HrInterval if shapes.HrInterval > 0 else shapes.SInterval / 3600.0
        mults[shapes.Name.lower()] = (hours, list(shapes.Pmult))
        i = shapes.Next
    loads, worst, count = ckt.Loads, (0.0, ""), 0
    i = loads.First
    while i > 0:
        name = f"load.{loads.Name.lower()}"
        shape = loads.Yearly.lower()
        if name in factors:
            if shape not in mults:
                sys.exit(f"{name}: OpenDSS gives it no yearly shape (`{shape}`)")
            hours, pmult = mults[shape]
            want = pmult[math.floor(step * 0.25 / hours) % len(pmult)]
            d = abs(factors[name] - want) / max(abs(want), 1e-12)
            worst = max(worst, (d, name))
            count += 1
        i = loads.Next
    if count != len(factors):
        sys.exit(f"{len(factors) - count} loads of {path} are not in {master}")
    print(f"{path}: {count} loads at step {step}, max relative difference {worst[0]:.2e} at {worst[1]}")
    if worst[0] > 1e-12:
        sys.exit(1)


if __name__ == "__main__":
    main()
