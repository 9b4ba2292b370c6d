#!/usr/bin/env python3
"""Prints Gymnasium's CartPole-v1 state trajectory for a fixed start state and
action sequence, as the Rust test `cartpole_matches_gymnasium` embeds it.

    pip install gymnasium && python3 scripts/reference/cartpole.py
"""
import gymnasium as gym
import numpy as np

START = [0.01, -0.02, 0.03, 0.04]
# A mixed prefix, then push right until the pole falls (termination).
ACTIONS = [1, 1, 0, 1, 0, 0, 0, 1, 1, 1, 0, 1, 0, 0] + [1] * 30

env = gym.make("CartPole-v1").unwrapped
env.reset(seed=0)
env.state = np.array(START, dtype=np.float64)
print(f"// gymnasium {gym.__version__}: start {START}")
for a in ACTIONS:
    obs, r, term, trunc, _ = env.step(a)
    s = ", ".join(repr(float(v)) for v in env.state)  # shortest round-trip form
    print(f"([{s}], {str(term).lower()}),")
    if term:
        break
