#!/usr/bin/env python3
"""How far into the tanh a trained policy's actions sit: where SB3's log-det epsilon could matter.

SB3's squashed Gaussian uses log(1 - tanh(u)^2 + 1e-6); cspr the exact log(1 - tanh(u)^2). The two
log-dets, and their gradients in u, agree within 10% while |u| < 6.5 (1 - tanh(u)^2 > 9e-6) and
part beyond. This rolls each policy out deterministically on the config's evaluation pairs (full
episodes, cspr_env's physics, `task.action = "absolute"`) and reports the distribution of |u|, the
actor's pre-tanh mean, over every step of every episode. (Its final error: `cspr eval --policy`.)

Usage:
    python3 scripts/research/squash-stats.py --config configs/paper-r3.toml RUN/policy.safetensors runs/sb3/NAME/model.zip ...
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from cspr_env import (Batch, Params, advance, eval_pairs, load_config, read_safetensors,  # noqa: E402
                      tensions_from_actions)


def sb3_mean_fn(path):
    import torch as th
    from stable_baselines3 import SAC

    th.set_num_threads(1)
    model = SAC.load(path, device="cpu")

    def mean(obs):
        with th.no_grad():
            mu, _, _ = model.actor.get_action_dist_params(th.as_tensor(obs, dtype=th.float32))
        return mu.numpy()

    return mean


def cspr_mean_fn(path):
    """A cspr policy.safetensors (src/sac/export.rs's names) as a float32 numpy MLP: the pre-tanh mean."""
    w, meta = read_safetensors(path)
    f = (lambda x: np.maximum(x, 0)) if meta.get("cspr.actor.activation", "relu") == "relu" else np.tanh
    layers, i = [], 0
    while f"actor.fc{i}.weight" in w:
        layers.append((w[f"actor.fc{i}.weight"], w[f"actor.fc{i}.bias"]))
        i += 1
    wm, bm = w["actor.mean.weight"], w["actor.mean.bias"]

    def mean(obs):
        h = obs.astype(np.float32)
        for W, b in layers:
            h = f(h @ W.T + b).astype(np.float32)
        return (h @ wm.T + bm).astype(np.float32)

    return mean


def rollout_u(cfg, mean):
    """Every pre-tanh mean the policy outputs over full episodes from the evaluation pairs: [steps * n, 2]."""
    if cfg["task"]["action"] != "absolute":
        sys.exit(f"squash-stats: task.action = {cfg['task']['action']!r}; only 'absolute' is rolled out here")
    P = Params(cfg)
    starts, targets = eval_pairs(cfg)
    s = Batch(len(starts))
    for i in range(len(starts)):
        s.place(i, starts[i], targets[i], P)
    done = np.zeros(len(starts), dtype=bool)
    seen = []
    for _ in range(P.episode_steps):
        u = mean(s.observation(P))
        seen.append(u[~done])
        t0, t1, _ = tensions_from_actions(np.tanh(u).astype(np.float32), P)
        _, _, term, _ = advance(s, t0, t1, P)
        # an episode that left the workspace is over; put it back (its later steps are not counted)
        for i in np.nonzero(term & ~done)[0]:
            s.place(i, starts[i], targets[i], P)
        done |= term
    return np.concatenate(seen)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("policies", nargs="+", help="cspr policy.safetensors or SB3 model.zip files")
    args = ap.parse_args()
    cfg = load_config(args.config)
    print("| policy | steps | median abs(u) | p99 | max | abs(u) > 4 | > 6.5 | > 9 |")
    print("|---|---|---|---|---|---|---|---|")
    for path in args.policies:
        mean = sb3_mean_fn(path) if path.endswith(".zip") else cspr_mean_fn(path)
        u = rollout_u(cfg, mean)
        au = np.abs(u).ravel()
        print(f"| {path} | {u.shape[0]} | {np.median(au):.2f} | {np.percentile(au, 99):.2f} | {au.max():.1f} | "
              f"{np.mean(au > 4):.2%} | {np.mean(au > 6.5):.3%} | {np.mean(au > 9):.3%} |")


if __name__ == "__main__":
    main()
