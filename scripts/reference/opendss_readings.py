"""The power environment's readings against OpenDSS (through dss-python).

`learner eval --env power:CASE --dump-readings DIR --set noise_std=0 ...`
writes the first episode's loads (`DIR/loads.csv`: the drawn 15-minute
`time`, the profile's `loadmult` there, and a factor per load) and every reading of its first observation
(`DIR/readings.csv`, volts and amperes), then of the observation after
every other work-list sensor switched to voltage only
(`DIR/readings-voltage-only.csv`). This script gives OpenDSS the same
loads, solves as the environment does (the nominal solve, then the
feeder uniformly at the loads' `start_level`, whose control settings the
episode's solve starts from), and compares:
- each voltage reading with the node's voltage (`Circuit.AllBusVolts`);
- each current reading with the current into the element at that bus's
  terminal on that node (`CktElement.Currents`, its conductors on one node
  summed), relative to the element's largest current there (a thousandth
  of the largest current read, where an element carries almost nothing).

Usage: opendss_readings.py MASTER.dss DIR [--vtol 1e-6] [--itol 1e-5]
Exits non-zero, naming the worst reading, beyond a tolerance.
"""

import argparse
import csv
import sys

from dss import DSS
from opendss_pf import apply_factors


def read_loads(path):
    mult, level, factors = 1.0, None, {}
    with open(path) as f:
        for r in csv.DictReader(f):
            if r["load"] == "loadmult":
                mult = float(r["factor"])
            elif r["load"] == "start_level":
                level = float(r["factor"])
            elif r["load"] == "time":
                continue
            else:
                factors[r["load"].lower()] = float(r["factor"])
    return mult, level, factors


def solve(master, mult, level, factors):
    text = DSS.Text
    text.Command = "clear"
    text.Command = f'compile "{master}"'
    text.Command = "set maxiterations=100"
    text.Command = "set tolerance=1e-10"
    text.Command = "solve"
    if level is not None:
        # The environment's controls start where they settle at the loads'
        # level, the feeder uniformly loaded there (200 control iterations).
        sol = DSS.ActiveCircuit.Solution
        limit = sol.MaxControlIterations
        sol.MaxControlIterations = 200
        text.Command = f"set loadmult={level!r}"
        text.Command = "solve"
        sol.MaxControlIterations = limit
    apply_factors(factors)
    text.Command = f"set loadmult={mult!r}"
    text.Command = "solve"
    if not DSS.ActiveCircuit.Solution.Converged:
        sys.exit(f"{master}: OpenDSS did not converge")


def terminal_current(element, bus, phase):
    """The current into `element` at `bus`'s terminal, on node `phase`."""
    ckt = DSS.ActiveCircuit
    ckt.SetActiveElement(element)
    el = ckt.ActiveCktElement
    buses = [b.split(".")[0].lower() for b in el.BusNames]
    order = el.NodeOrder
    per = len(order) // len(buses)
    c = el.Currents
    total, scale = 0j, 0.0
    for t, name in enumerate(buses):
        if name != bus:
            continue
        for k in range(t * per, (t + 1) * per):
            i = complex(c[2 * k], c[2 * k + 1])
            scale = max(scale, abs(i))
            if order[k] == phase:
                total += i
        return total, scale
    sys.exit(f"{element} has no terminal at bus {bus}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("master")
    p.add_argument("dir")
    p.add_argument("--vtol", type=float, default=1e-6)
    p.add_argument("--itol", type=float, default=1e-5)
    a = p.parse_args()
    mult, level, factors = read_loads(f"{a.dir}/loads.csv")
    solve(a.master, mult, level, factors)
    ckt = DSS.ActiveCircuit
    names = [n.lower() for n in ckt.AllNodeNames]
    volts = ckt.AllBusVolts
    node_v = {n: complex(volts[2 * i], volts[2 * i + 1]) for i, n in enumerate(names)}
    for name in ("readings.csv", "readings-voltage-only.csv"):
        check(f"{a.dir}/{name}", node_v, a)


def check(path, node_v, a):
    rows = list(csv.DictReader(open(path)))
    if not rows:
        sys.exit(f"{path} holds no readings")
    currents = [r for r in rows if r["quantity"] == "I"]
    floor = 1e-3 * max((abs(complex(float(r["re"]), float(r["im"]))) for r in currents), default=0.0)
    worst = {"V": (0.0, None), "I": (0.0, None)}
    for r in rows:
        ours = complex(float(r["re"]), float(r["im"]))
        node = r["node"].lower()
        if r["quantity"] == "V":
            ref = node_v.get(node)
            if ref is None:
                sys.exit(f"OpenDSS has no node {node}")
            d = abs(ours - ref) / abs(ref)
        else:
            bus, phase = node.rsplit(".", 1)
            ref, scale = terminal_current(r["element"], bus, int(phase))
            d = abs(ours - ref) / max(scale, floor)
        if d > worst[r["quantity"]][0]:
            worst[r["quantity"]] = (d, r)
    nv, ni = len(rows) - len(currents), len(currents)
    for q, n, tol in (("V", nv, a.vtol), ("I", ni, a.itol)):
        d, r = worst[q]
        where = f" at {r['node']} {r['element']}".rstrip() if r else ""
        print(f"{path}: {q}: {n} readings, max relative difference {d:.2e}{where}")
        if d > tol:
            sys.exit(f"{a.master}: {q} readings differ from OpenDSS beyond {tol}")
    if ni == 0:
        sys.exit("no current readings: the check needs sensors that report currents")


if __name__ == "__main__":
    main()
