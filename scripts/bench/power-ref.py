"""Reference timings for scripts/bench/power, in milliseconds, `key=value`
per line, each the median of repeated runs:
- opendss_<feeder>_cold / opendss_<feeder>_resolve (ieee123, ieee8500):
  compile+solve, then Solve again
  with controls settled and nothing changed (dss-python);
- opendss_<feeder>_load_change: controls off, LoadMult moved between 0.90
  and 1.08 before each Solve, the Solve alone timed;
- observability: not an OpenDSS feature; absent;
- pypower_<case>: runpf (PYPOWER), pandapower_<case>: runpp (pandapower,
  with numba if installed), on MATPOWER cases read by matpowercaseframes.
"""

import statistics
import sys
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore")


def median_ms(reps, f):
    f()
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        t.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(t)


def opendss(name, master, settings=()):
    from dss import DSS

    def cold():
        DSS.Text.Command = "clear"
        DSS.Text.Command = f'compile "{master}"'
        for s in settings:
            DSS.Text.Command = f"set {s}"
        DSS.Text.Command = "solve"

    reps = 21 if name == "ieee123" else 7
    print(f"opendss_{name}_cold={median_ms(reps, cold):.4f}")
    cold()
    print(f"opendss_{name}_resolve={median_ms(10 * reps, lambda: DSS.ActiveCircuit.Solution.Solve()):.4f}")
    sol = DSS.ActiveCircuit.Solution
    DSS.Text.Command = "set controlmode=off"
    t = []
    for k in range(10 * reps + 1):
        sol.LoadMult = 0.90 if k % 2 == 0 else 1.08
        t0 = time.perf_counter()
        sol.Solve()
        t.append((time.perf_counter() - t0) * 1e3)
        if not sol.Converged:
            raise SystemExit(f"OpenDSS did not converge on {name} at LoadMult {sol.LoadMult}")
    print(f"opendss_{name}_load_change={statistics.median(t[1:]):.4f}")


def matpower(path, name):
    from matpowercaseframes import CaseFrames
    from pypower.api import ppoption, runpf
    import pandapower as pp
    from pandapower.converter.pypower import from_ppc

    mpc = CaseFrames(path).to_mpc()
    ppc = {k: np.asarray(mpc[k], dtype=float) for k in ("bus", "gen", "branch")}
    ppc["baseMVA"] = float(mpc["baseMVA"])
    ppc["version"] = "2"
    opt = ppoption(VERBOSE=0, OUT_ALL=0)
    reps = 11 if "2869" in name else 31
    print(f"pypower_{name}={median_ms(reps, lambda: runpf(ppc, opt)):.4f}")
    net = from_ppc(ppc, f_hz=60)
    try:
        import numba  # noqa: F401
        use_numba = True
    except ImportError:
        use_numba = False
    print(f"pandapower_{name}={median_ms(reps, lambda: pp.runpp(net, numba=use_numba, init='flat')):.4f}")
    print(f"pandapower_numba={int(use_numba)}")


if __name__ == "__main__":
    import os

    root = os.path.abspath(sys.argv[1])
    opendss("ieee123", f"{root}/opendss/123Bus/IEEE123Master.dss")
    # OpenDSS needs more than its default 15 iterations here (Run_8500Node.dss sets 20), and
    # after the 0.90 -> 1.08 load change sometimes more than 20: 100, as our own limit.
    opendss("ieee8500", f"{root}/opendss/8500-Node/Master.dss", ["maxiterations=100"])
    for case in ("case300", "case2869pegase"):
        matpower(f"{root}/matpower/{case}.m", case)
