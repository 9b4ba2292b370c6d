"""Reference AC power flow: PYPOWER's runpf (the Python port of MATPOWER) on a
MATPOWER case read by matpowercaseframes, compared node by node with the
voltages our `learner grid pf --voltages` wrote.

Usage: pypower_pf.py CASE.m OURS.csv [--vm-tol 1e-6] [--va-tol 1e-4]
Exits non-zero, naming the worst bus, when a difference exceeds a tolerance.
"""

import argparse
import csv
import sys

import numpy as np
from matpowercaseframes import CaseFrames
from pypower.api import ppoption, runpf


def reference(case_path):
    mpc = CaseFrames(case_path).to_mpc()
    ppc = {k: np.asarray(mpc[k], dtype=float) for k in ("bus", "gen", "branch")}
    ppc["baseMVA"] = float(mpc["baseMVA"])
    ppc["version"] = "2"
    # A tight tolerance so that the comparison measures solvers, not stopping rules.
    opt = ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-10, PF_MAX_IT=30)
    result, ok = runpf(ppc, opt)
    if not ok:
        sys.exit(f"{case_path}: PYPOWER runpf did not converge")
    bus = result["bus"]
    return {f"{int(b[0])}.1": (b[7], b[8]) for b in bus}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("case")
    p.add_argument("ours")
    p.add_argument("--vm-tol", type=float, default=1e-6)
    p.add_argument("--va-tol", type=float, default=1e-4)
    a = p.parse_args()
    ref = reference(a.case)
    with open(a.ours, newline="") as f:
        rows = list(csv.DictReader(f))
    if [r["node"] for r in rows] != list(ref):
        sys.exit(f"{a.ours}: nodes differ from {a.case}'s buses")
    dvm = max(abs(float(r["vmag_pu"]) - ref[r["node"]][0]) for r in rows)
    dva = max(abs(float(r["vang_deg"]) - ref[r["node"]][1]) for r in rows)
    worst = max(rows, key=lambda r: abs(float(r["vmag_pu"]) - ref[r["node"]][0]))
    print(f"{a.case}: {len(rows)} buses, max |dVm| {dvm:.2e} pu (node {worst['node']}), max |dVa| {dva:.2e} deg")
    if dvm > a.vm_tol or dva > a.va_tol:
        sys.exit(f"{a.case}: differs from PYPOWER beyond {a.vm_tol} pu / {a.va_tol} deg")


if __name__ == "__main__":
    main()
