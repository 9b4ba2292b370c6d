#!/usr/bin/env python3
"""Subscribes to a run's metrics topic with the Python Zenoh client
(`pip install eclipse-zenoh`) and prints each record's headline fields.

    python3 scripts/tools/metrics-client.py --connect tcp/127.0.0.1:7447 --run default

Exits 0 after --count records (each checked to be a JSON object with the
learner's fields), 1 if they do not arrive within --timeout seconds.
"""
import argparse
import json
import sys
import time

import zenoh

REQUIRED = ("version", "env_steps", "updates_per_s", "env_steps_per_s", "actors_alive",
            "lag_max", "loss", "entropy", "queue_depth", "rejected")

ap = argparse.ArgumentParser()
ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
ap.add_argument("--run", default="default")
ap.add_argument("--count", type=int, default=3)
ap.add_argument("--timeout", type=float, default=30.0)
args = ap.parse_args()

conf = zenoh.Config()
for key, value in [
    ("mode", '"peer"'),
    ("listen/endpoints", '["tcp/127.0.0.1:0"]'),
    ("connect/endpoints", json.dumps([args.connect])),
    ("scouting/multicast/enabled", "false"),
    ("scouting/gossip/enabled", "false"),
]:
    conf.insert_json5(key, value)

got = 0
with zenoh.open(conf) as session:
    sub = session.declare_subscriber(f"imsm/{args.run}/metrics")
    deadline = time.monotonic() + args.timeout
    while got < args.count and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.05)
            continue
        rec = json.loads(sample.payload.to_bytes())
        missing = [k for k in REQUIRED if k not in rec]
        if missing:
            print(f"metrics record lacks {missing}: {rec}", file=sys.stderr)
            sys.exit(1)
        got += 1
        print(f"version={rec['version']} env_steps={rec['env_steps']} actors={rec['actors_alive']} "
              f"updates/s={rec['updates_per_s']:.0f} entropy={rec['entropy']:.3f} mean_return_20={rec.get('mean_return_20')}")
print(f"{got} passed, {args.count - got} failed")
sys.exit(0 if got >= args.count else 1)
