"""Curves from `learner train --metrics` JSONL files: mean ± std over seeds.

Usage: plot-curves.py RUN_DIR "METHODS" "SEEDS" OUT.png [TITLE]; prints a Markdown table.
Episodes are binned by env steps; each bin's value is the mean over the
episodes that ended in it, per seed, then mean and std over seeds. Where
RUN_DIR holds `<method>-<seed>.eval.json` (`learner eval` of the saved policy),
the table adds its success rate, mean and 95% interval over seeds.
"""
import json
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

run_dir, methods, seeds, out = sys.argv[1], sys.argv[2].split(), sys.argv[3].split(), sys.argv[4]
title = sys.argv[5] if len(sys.argv) > 5 else "Threat field N = 30, sparse reward"
BINS = 40
# Student's t, 97.5% quantile, by degrees of freedom: the 95% interval of a mean over seeds.
T975 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26, 10: 2.23,
        11: 2.20, 12: 2.18, 13: 2.16, 14: 2.14, 15: 2.13, 16: 2.12, 17: 2.11, 18: 2.10, 19: 2.09}


def episodes(path):
    with open(path) as f:
        rows = [json.loads(line) for line in f]
    return [r for r in rows if r["kind"] == "episode"]


def binned(eps, edges, key):
    steps = np.array([e["env_steps"] for e in eps])
    vals = np.array([float(e[key]) for e in eps])
    out = np.full(len(edges) - 1, np.nan)
    for i in range(len(edges) - 1):
        m = (steps > edges[i]) & (steps <= edges[i + 1])
        if m.any():
            out[i] = vals[m].mean()
    return out


data = {m: {s: episodes(f"{run_dir}/{m}-{s}.jsonl") for s in seeds} for m in methods}
empty = [f"{m}-{s}" for m in methods for s in seeds if not data[m][s]]
if empty:
    sys.exit(f"plot-curves: no finished episode in {run_dir}/{empty[0]}.jsonl"
             f" (and {len(empty) - 1} more): STEPS / num_envs must exceed the episode length T")
max_steps = max(e["env_steps"] for m in data.values() for eps in m.values() for e in eps)
edges = np.linspace(0, max_steps, BINS + 1)
mid = (edges[:-1] + edges[1:]) / 2

fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
rows = []
for m in methods:
    for ax, key, label in [(axes[0], "return", "extrinsic return"), (axes[1], "success", "success rate")]:
        curves = np.array([binned(data[m][s], edges, key) for s in seeds])
        mean, std = np.nanmean(curves, axis=0), np.nanstd(curves, axis=0)
        ax.plot(mid, mean, label=m)
        ax.fill_between(mid, mean - std, mean + std, alpha=0.2)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
    # Final success: the last 10% of each seed's episodes. Convergence: the
    # first env step at which the running success rate over 100 episodes
    # reaches 0.5 (None if never).
    finals, conv = [], []
    for s in seeds:
        eps = data[m][s]
        tail = eps[int(0.9 * len(eps)):]
        finals.append(np.mean([e["success"] for e in tail]))
        succ = np.array([e["success"] for e in eps], dtype=float)
        run = np.convolve(succ, np.ones(100) / 100, mode="valid")
        hit = np.nonzero(run >= 0.5)[0]
        conv.append(eps[hit[0] + 99]["env_steps"] if len(hit) else None)
    reached = [c for c in conv if c is not None]
    evals = []
    for s in seeds:
        path = f"{run_dir}/{m}-{s}.eval.json"
        if os.path.exists(path):
            with open(path) as f:
                evals.append(json.load(f))
    rows.append((m, finals, len(reached), np.mean(reached) if reached else None, evals))
axes[0].set_title(f"{title}: extrinsic return (mean ± std over seeds)")
axes[1].set_title("success rate")
axes[1].legend()
fig.tight_layout()
fig.savefig(out, dpi=100)



def interval(xs):
    """Mean, sample std and the 95% t-interval's half-width of a mean over seeds."""
    n = len(xs)
    mu = float(np.mean(xs))
    sd = float(np.std(xs, ddof=1)) if n > 1 else float("nan")
    return mu, sd, T975.get(n - 1, 1.96) * sd / np.sqrt(n) if n > 1 else float("nan")


def bounds(mu, h):
    """The interval of a rate, clipped to [0, 1]: a bimodal spread over few seeds
    can put the t-interval's ends outside."""
    return f"[{max(mu - h, 0.0):.2f}, {min(mu + h, 1.0):.2f}]"


n = len(seeds)
has_eval = any(len(r[4]) == n for r in rows)
print(f"Seeds {' '.join(seeds)}; {max_steps} env steps per run.\n")
head = "| method | final success (last 10% of episodes), mean ± std | 95% interval | seeds reaching 0.5 | mean env steps to 0.5 |"
rule = "|---|---|---|---|---|"
if has_eval:
    e = rows[0][4][0]["episodes"] if rows[0][4] else "?"
    head += f" evaluation success ({e} episodes, seeds 1–{e}), mean ± std | 95% interval |"
    rule += "---|---|"
print(head)
print(rule)
for m, finals, k, c, evals in rows:
    cs = f"{c:,.0f}" if c is not None else "never"
    mu, sd, h = interval(finals)
    line = f"| {m} | {mu:.2f} ± {sd:.2f} | {bounds(mu, h)} | {k}/{n} | {cs} |"
    if has_eval:
        if len(evals) == n:
            mu, sd, h = interval([e["success_rate"] for e in evals])
            line += f" {mu:.2f} ± {sd:.2f} | {bounds(mu, h)} |"
        else:
            line += f" {len(evals)} of {n} evaluated | |"
    print(line)
b1 = f"{run_dir}/baseline1.eval.json"
if has_eval and os.path.exists(b1):
    with open(b1) as f:
        b = json.load(f)
    k, e = round(b["success_rate"] * b["episodes"]), b["episodes"]
    # Wilson's 95% interval for a rate over episodes (not seeds: the planner is deterministic).
    p, z = k / e, 1.96
    c, w = (p + z * z / (2 * e)) / (1 + z * z / e), z * np.sqrt(p * (1 - p) / e + z * z / (4 * e * e)) / (1 + z * z / e)
    print(f"| Baseline 1 (planner) | | | | | {p:.2f} ({k}/{e} episodes) | [{c - w:.2f}, {c + w:.2f}] |")
