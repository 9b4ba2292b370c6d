"""Reference three-phase power flow: OpenDSS (through dss-python) on an
OpenDSS master file, compared node by node with the voltages our
`learner grid pf --voltages` wrote.

Usage:
  opendss_pf.py MASTER.dss OURS.csv [--tol 0.005] [--set "maxiterations=20" ...]
                [--taps "reg1=3 reg2=-1"]   (our final taps, as `grid pf` prints them)
  opendss_pf.py MASTER.dss OURS.csv --currents OURS_I.csv [--itol 1e-5]
                (also every line's conductor currents, from `grid pf --currents`)
  opendss_pf.py MASTER.dss --dump OUT.csv       (write OpenDSS's voltages)
  opendss_pf.py MASTER.dss OURS.csv --factors F.csv
                (first multiply each listed load's kW and kvar by its factor,
                 load by load: the file `grid pf --load-factors` read)
  opendss_pf.py MASTER.dss --make-factors F.csv --sigma 0.2 --seed 1
                (write a lognormal factor for every load, for both tools)
Exits non-zero, naming the worst node, when a relative magnitude difference
exceeds --tol, or when --taps differ from OpenDSS's final tap positions.
"""

import argparse
import csv
import math
import sys
import time

from dss import DSS


def read_factors(path):
    out = {}
    with open(path) as f:
        for i, line in enumerate(f):
            line = line.strip()
            if not line or (i == 0 and line.lower().startswith("load,")):
                continue
            name, value = line.split(",")
            out[name.strip().lower()] = float(value)
    return out


def apply_factors(factors):
    """kW and kvar of each listed load times its factor, set on the load
    itself (the kvar setter keeps the product exact, whatever the pf)."""
    loads = DSS.ActiveCircuit.Loads
    i = loads.First
    seen = 0
    while i > 0:
        f = factors.get(f"load.{loads.Name.lower()}")
        if f is not None:
            kw, kvar = loads.kW, loads.kvar
            loads.kW = kw * f
            loads.kvar = kvar * f
            seen += 1
        i = loads.Next
    if seen != len(factors):
        sys.exit(f"{len(factors) - seen} factors name no load of this feeder")


def solve(master, settings, factors=None):
    text = DSS.Text
    text.Command = "clear"
    start = time.perf_counter()
    text.Command = f'compile "{master}"'
    for s in settings:
        text.Command = f"set {s}"
    if factors:
        apply_factors(factors)
    text.Command = "solve"
    cold = time.perf_counter() - start
    sol = DSS.ActiveCircuit.Solution
    if not sol.Converged:
        sys.exit(f"{master}: OpenDSS did not converge")
    ckt = DSS.ActiveCircuit
    names = [n.lower() for n in ckt.AllNodeNames]
    pu = ckt.AllBusVmagPu
    volts = ckt.AllBusVolts
    angles = [math.degrees(math.atan2(volts[2 * i + 1], volts[2 * i])) for i in range(len(names))]
    taps = {}
    rc = ckt.RegControls
    i = rc.First
    while i > 0:
        taps[rc.Name] = rc.TapNumber
        i = rc.Next
    return names, pu, angles, taps, cold, sol.Iterations, sol.ControlIterations


def main():
    p = argparse.ArgumentParser()
    p.add_argument("master")
    p.add_argument("ours", nargs="?")
    p.add_argument("--dump")
    p.add_argument("--tol", type=float, default=0.005)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--taps")
    p.add_argument("--currents")
    p.add_argument("--itol", type=float, default=1e-5)
    p.add_argument("--factors")
    p.add_argument("--make-factors")
    p.add_argument("--sigma", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    if a.make_factors:
        import random

        rng = random.Random(a.seed)
        DSS.Text.Command = "clear"
        DSS.Text.Command = f'compile "{a.master}"'
        with open(a.make_factors, "w") as f:
            f.write("load,factor\n")
            for n in DSS.ActiveCircuit.Loads.AllNames:
                # Lognormal with median 1, as the environment draws them.
                f.write(f"load.{n.lower()},{math.exp(a.sigma * rng.gauss(0, 1)):.12f}\n")
        return
    factors = read_factors(a.factors) if a.factors else None
    names, pu, angles, taps, cold, iters, ctrl = solve(a.master, a.set, factors)
    print(f"{a.master}: OpenDSS {len(set(n.split('.')[0] for n in names))} buses, {len(names)} nodes, "
          f"{iters} iterations, {ctrl} control iterations, compile+solve {cold*1e3:.1f} ms, taps {taps}")
    if a.dump:
        with open(a.dump, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["node", "vmag_pu", "vang_deg"])
            for n, v, ang in zip(names, pu, angles):
                w.writerow([n, f"{v:.9f}", f"{ang:.6f}"])
    if not a.ours:
        return
    ref = dict(zip(names, pu))
    with open(a.ours, newline="") as f:
        ours = {r["node"]: float(r["vmag_pu"]) for r in csv.DictReader(f)}
    missing = sorted(set(ref) - set(ours))
    extra = sorted(set(ours) - set(ref))
    if missing or extra:
        sys.exit(f"node sets differ: missing {missing[:10]}, extra {extra[:10]}")
    # Relative, except at dead (islanded) nodes, where 0 V is compared absolutely.
    def rel(n):
        return abs(ours[n] - ref[n]) / max(ref[n], 1e-3)

    worst = max(ref, key=rel)
    dev = rel(worst)
    print(f"max |dV|/V {dev:.2e} at node {worst} (ours {ours[worst]:.6f}, OpenDSS {ref[worst]:.6f})")
    if dev > a.tol:
        sys.exit(f"{a.master}: differs from OpenDSS beyond {a.tol}")
    if a.taps is not None:
        mine = {k.lower(): int(v) for k, v in (t.split("=") for t in a.taps.split())}
        theirs = {k.lower(): v for k, v in taps.items()}
        if mine != theirs:
            sys.exit(f"{a.master}: taps differ: ours {mine}, OpenDSS {theirs}")
        print(f"taps identical to OpenDSS's ({len(mine)} regulators)")
    if a.currents:
        compare_currents(a.master, a.currents, a.itol)


def compare_currents(master, path, tol):
    """Every line's conductor currents against OpenDSS's CktElement.Currents.
    The error is relative to the line's largest current, or to a thousandth
    of the feeder's largest line current where a line carries almost nothing."""
    ours = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            if r["element"].startswith("line."):
                ours.setdefault(r["element"], []).append(complex(float(r["i_re"]), float(r["i_im"])))
    ckt = DSS.ActiveCircuit
    theirs = {}
    for name in ckt.Lines.AllNames:
        ckt.SetActiveElement(f"Line.{name}")
        el = ckt.ActiveCktElement
        if not el.Enabled:
            continue
        c = el.Currents
        theirs[f"line.{name.lower()}"] = [complex(c[2 * k], c[2 * k + 1]) for k in range(len(c) // 2)]
    if set(ours) != set(theirs):
        sys.exit(f"{master}: line sets differ: {sorted(set(ours) ^ set(theirs))[:10]}")
    floor = 1e-3 * max(abs(i) for cs in theirs.values() for i in cs)
    worst, dev = None, 0.0
    for name, ref in theirs.items():
        mine = ours[name]
        if len(mine) != len(ref):
            sys.exit(f"{master}: {name} has {len(mine)} conductors, OpenDSS {len(ref)}")
        scale = max(max(abs(i) for i in ref), floor)
        d = max(abs(x - y) for x, y in zip(mine, ref)) / scale
        if d > dev:
            worst, dev = name, d
    print(f"max line current |dI|/I {dev:.2e} at {worst} ({len(theirs)} lines)")
    if dev > tol:
        sys.exit(f"{master}: line currents differ from OpenDSS beyond {tol}")


if __name__ == "__main__":
    main()
