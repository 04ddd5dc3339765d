#!/usr/bin/env python3
"""How far into the tanh a trained policy's actions sit: where SB3's log-det epsilon could matter.

SB3's squashed Gaussian uses log(1 - tanh(u)^2 + 1e-6); cspr the exact log(1 - tanh(u)^2). The two
log-dets, and their gradients in u, agree within 10% while |u| < 6.5 (1 - tanh(u)^2 > 9e-6) and
part beyond. This rolls each policy out deterministically on the config's evaluation pairs (the
evaluator of scripts/sb3-peer.py) and reports the distribution of |u|, the actor's pre-tanh mean,
over every step of every episode.

Usage:
    python3 scripts/squash-stats.py --config configs/paper-r3.toml RUN/policy.safetensors runs/sb3/NAME/model.zip ...
"""
import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from cspr_env import eval_pairs, load_config, load_sb3_peer  # noqa: E402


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


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("policies", nargs="+", help="cspr policy.safetensors or SB3 model.zip files")
    args = ap.parse_args()
    peer = load_sb3_peer()
    cfg = load_config(args.config)
    starts, targets = eval_pairs(cfg)
    print("| policy | steps | median abs(u) | p99 | max | abs(u) > 4 | > 6.5 | > 9 | final error (mm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for path in args.policies:
        mean = sb3_mean_fn(path) if path.endswith(".zip") else peer.cspr_policy_mean_fn(path)
        seen = []

        def act(obs):
            u = mean(obs)
            seen.append(u)
            return np.tanh(u).astype(np.float32)

        rep, _, _ = peer.evaluate(cfg, act, starts, targets)
        u = np.concatenate(seen)
        au = np.abs(u).ravel()
        final = 1000 * rep["all"]["final_error"]
        print(f"| {path} | {u.shape[0]} | {np.median(au):.2f} | {np.percentile(au, 99):.2f} | {au.max():.1f} | "
              f"{np.mean(au > 4):.2%} | {np.mean(au > 6.5):.3%} | {np.mean(au > 9):.3%} | {final:.1f} |")


if __name__ == "__main__":
    main()
