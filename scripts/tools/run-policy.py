#!/usr/bin/env python3
"""Runs a policy that `learner export` wrote, with numpy alone.

    run-policy.py policy.npz              # what it reads and outputs
    run-policy.py policy.npz --check      # its check rows against the Rust policy's outputs
    run-policy.py policy.npz --obs x.npy  # logits and the most likely valid action for each row

As a library: `p = Policy("policy.npz"); p.logits(obs); p.values(obs); p.act(obs, mask)`.
The file's `meta.json` names every layer's tensors and activation, so the
forward pass below reads the structure from it rather than assuming one.
"""
import argparse
import json
import sys

import numpy as np

ACTIVATIONS = {"relu": lambda x: np.maximum(x, 0), "tanh": np.tanh, "identity": lambda x: x}


class Policy:
    def __init__(self, path, dtype=np.float32):
        z = np.load(path)
        self.meta = json.loads(z["meta.json"])
        if self.meta.get("format") != "imsm-policy" or self.meta.get("version") != 1:
            raise ValueError(f"{path}: not an imsm-policy version 1 file: {self.meta.get('format')!r} "
                             f"version {self.meta.get('version')!r}")
        self.tensors = {k: z[k].astype(dtype) for k in z.files if not k.startswith("check.") and k != "meta.json"}
        self.check = {k[len("check."):]: z[k] for k in z.files if k.startswith("check.")}
        self.dtype = dtype

    def _mlp(self, spec, x):
        last = len(spec["layers"]) - 1
        for i, (w, b) in enumerate(spec["layers"]):
            x = x @ self.tensors[w].T + self.tensors[b]
            x = ACTIVATIONS[spec["output"] if i == last else spec["hidden"]](x)
        return x

    def _net(self, spec, obs):
        if spec["kind"] == "mlp":
            return self._mlp(spec, obs)
        s = spec["shape"]
        n, slots, block = obs.shape[0], s["slots"], s["block"]
        codes = self._mlp(spec["encoder"], obs[:, : slots * block].reshape(n * slots, block))
        codes = codes.reshape(n, slots, -1)
        summary = self._mlp(spec["summary"], np.concatenate([codes.mean(axis=1), obs[:, slots * block :]], axis=1))
        out = self._mlp(spec["out"], summary)
        if spec["head"] is None:
            return out
        pairs = np.concatenate([codes, np.repeat(summary[:, None, :], slots, axis=1)], axis=2)
        scores = self._mlp(spec["head"], pairs.reshape(n * slots, -1)).reshape(n, -1)
        return np.concatenate([scores, out], axis=1)

    def _rows(self, obs):
        obs = np.asarray(obs, dtype=self.dtype)
        obs = obs[None, :] if obs.ndim == 1 else obs
        if obs.shape[1] != self.meta["obs_dim"]:
            raise ValueError(f"observations have {obs.shape[1]} features, the policy reads {self.meta['obs_dim']}")
        return obs

    def logits(self, obs):
        return self._net(self.meta["actor"], self._rows(obs))

    def values(self, obs):
        return self._net(self.meta["critic"], self._rows(obs))[:, 0]

    def act(self, obs, mask=None):
        """The most likely action of each row among those `mask` allows (all, without one)."""
        logits = self.logits(obs)
        if mask is not None:
            logits = np.where(np.asarray(mask, dtype=bool).reshape(logits.shape), logits, -np.inf)
        return logits.argmax(axis=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("policy")
    ap.add_argument("--check", action="store_true", help="compare with the Rust outputs stored in the file")
    ap.add_argument("--tol", type=float, default=1e-5, help="largest |difference| --check accepts")
    ap.add_argument("--obs", help="a .npy of observations (rows × obs_dim)")
    a = ap.parse_args()
    p = Policy(a.policy)
    m = p.meta
    if a.check:
        obs = p.check["obs"]
        dl = np.abs(p.logits(obs) - p.check["logits"]).max()
        dv = np.abs(p.values(obs) - p.check["values"]).max()
        print(f"{len(obs)} rows: max |logit - Rust's| {dl:.2e}, max |value - Rust's| {dv:.2e} (tolerance {a.tol:g})")
        return 0 if max(dl, dv) <= a.tol else 1
    if a.obs:
        obs = np.load(a.obs)
        for row, (logits, action) in enumerate(zip(p.logits(obs), p.act(obs))):
            print(row, action, " ".join(f"{v:.4f}" for v in logits))
        return 0
    slots = m["slots"]
    print(f"{m['env']}: {m['obs_dim']} inputs, {m['n_actions']} actions{' (masked)' if m['masked'] else ''}, "
          f"{m['actor']['kind']} actor, {sum(t.size for t in p.tensors.values())} parameters")
    if slots:
        print(f"observation: {slots['slots']} slots of {slots['block']}, then a tail of {slots['tail']}; "
              f"each slot's {slots['verbs']} verbs, then `finish`")
    block = slots["block"] if slots else 0
    for part in m["observation"]:
        at, n, times = part["offset"], part["len"], part["repeats"]
        where = f"  (+ {block}·k for slot k < {times})" if times > 1 else ""
        print(f"  [{at}:{at + n}] {part['name']}{where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
