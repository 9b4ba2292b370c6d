#!/usr/bin/env python3
"""Reads a run's TensorBoard event file back with the `tensorboard` package's own reader and
checks that it holds exactly the JSONL's fields: for every tag (`update/loss`,
`episode/return`, `update/rejected_by_reason/<reason>`, ...), the same values at the same
steps (env steps), in the same order, to float32 precision.

    check-tensorboard.py RUN.jsonl TB_DIR
"""
import json
import math
import sys
from collections import defaultdict

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def flatten(prefix, value, out):
    """The JSON record's numbers and flags by `/`-joined key, as the writer should tag them."""
    if isinstance(value, dict):
        for k, v in value.items():
            flatten(f"{prefix}/{k}", v, out)
    elif isinstance(value, bool):
        out[prefix] = float(value)
    elif isinstance(value, (int, float)):
        out[prefix] = float(value)


def main(jsonl, tb_dir):
    expected = defaultdict(list)
    lines = 0
    for line in open(jsonl):
        rec = json.loads(line)
        kind = rec.pop("kind")
        flat = {}
        flatten(kind, rec, flat)
        for tag, v in flat.items():
            expected[tag].append((rec["env_steps"], v))
        lines += 1
    acc = EventAccumulator(tb_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    bad = []
    if tags != set(expected):
        bad.append(f"tags differ: only in TensorBoard {sorted(tags - set(expected))[:5]}, "
                   f"only in JSONL {sorted(set(expected) - tags)[:5]}")
    for tag in sorted(tags & set(expected)):
        got = [(e.step, e.value) for e in acc.Scalars(tag)]
        want = expected[tag]
        if len(got) != len(want):
            bad.append(f"{tag}: {len(got)} points, JSONL has {len(want)}")
            continue
        for (gs, gv), (ws, wv) in zip(got, want):
            w32 = float(np.float32(wv))
            same = (math.isnan(gv) and math.isnan(w32)) or gv == w32
            if gs != ws or not same:
                bad.append(f"{tag}: (step {gs}, {gv}) against JSONL (step {ws}, {wv})")
                break
    if lines == 0 or not tags:
        bad.append(f"nothing to compare: {lines} JSONL lines, {len(tags)} TensorBoard tags")
    for b in bad:
        print(b, file=sys.stderr)
    points = sum(len(v) for v in expected.values())
    print(f"check-tensorboard: {len(tags)} tags, {points} points from {lines} records; {len(bad)} mismatch(es)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
