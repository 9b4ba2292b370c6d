#!/usr/bin/env python3
"""The PyTorch twin of `common/benches/nn.rs`: one training step (forward,
actor-critic loss, backward, Adam) of an MLP 64->256->256->(4 logits + 1
value) on one CPU thread, at batch 32, 256 and 1024.

Prints `batch=B us_per_step=X variant=V` for Adam's default implementation
and, where this torch has it, the fused CPU kernel.
"""
import sys
import time

import torch

torch.set_num_threads(1)
torch.manual_seed(0)
OBS, ACTIONS = 64, 4


def bench(batch, fused):
    net = torch.nn.Sequential(
        torch.nn.Linear(OBS, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, ACTIONS + 1),
    )
    kw = {"fused": True} if fused else {}
    opt = torch.optim.Adam(net.parameters(), lr=1e-7, betas=(0.5, 0.999), eps=1e-8, **kw)
    x = torch.rand(batch, OBS) * 2 - 1
    actions = torch.randint(0, ACTIONS, (batch,))
    adv = torch.rand(batch) * 2 - 1
    ret = torch.rand(batch) * 2 - 1

    def step():
        out = net(x)
        logp = torch.log_softmax(out[:, :ACTIONS], dim=1)
        lp = logp.gather(1, actions[:, None]).squeeze(1)
        ent = -(logp.exp() * logp).sum(1)
        v = out[:, ACTIONS]
        loss = -(lp * adv).mean() + 0.5 * ((v - ret) ** 2).mean() - 0.001 * ent.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t0, iters = time.perf_counter(), 0
    while time.perf_counter() - t0 < 0.3:
        step()
        iters += 1
    runs = []
    for _ in range(7):
        t = time.perf_counter()
        for _ in range(iters):
            step()
        runs.append((time.perf_counter() - t) / iters)
    runs.sort()
    return runs[3]


only = int(sys.argv[1]) if len(sys.argv) > 1 else None
for batch in (32, 256, 1024):
    if only and only != batch:
        continue
    for fused in (False, True):
        try:
            us = bench(batch, fused) * 1e6
        except (RuntimeError, TypeError) as e:  # no fused CPU Adam in this torch
            print(f"# fused Adam unavailable: {e}", file=sys.stderr)
            continue
        print(f"batch={batch} us_per_step={us:.2f} variant={'fused' if fused else 'default'}")
