#!/usr/bin/env python3
"""The numbers docs/REPRODUCTION.md's claims are judged on, from the runs `cspr report` reads.

Per run (training reward = the mean reward per env step of each logged episode, trailing mean over
5 episodes as in Fig. 4 and 6): the reward at 50k/100k/150k steps and at the end, its mean over
the whole run (unsmoothed), the first step at which it
reaches 90% of the way from its start to its final value ("converged"), the largest fall after
that point (a "drop"), and the last 50k steps' standard deviation of the per-episode reward.
Then per group: mean and standard deviation over the runs.

    python3 scripts/repro-claims.py docs/repro/runs
"""
import csv
import json
import statistics as st
import sys
from pathlib import Path

SMOOTH = 5


def smooth(ys, w=SMOOTH):
    return [sum(ys[max(0, i + 1 - w):i + 1]) / len(ys[max(0, i + 1 - w):i + 1]) for i in range(len(ys))]


def run_stats(d):
    rows = list(csv.DictReader(open(d / "metrics.csv")))
    xs = [int(r["env_steps"]) for r in rows]
    raw = [float(r["reward_mean"]) for r in rows]
    ys = smooth(raw)
    at = lambda s: next((y for x, y in zip(xs, ys) if x >= s), float("nan"))
    first, last = ys[0], ys[-1]
    goal = first + 0.9 * (last - first)
    k = next(i for i, y in enumerate(ys) if (y >= goal if last >= first else y <= goal))
    drop = max((max(ys[k:j + 1]) - ys[j] for j in range(k, len(ys))), default=0.0)
    tail = [y for x, y in zip(xs, raw) if x > xs[-1] - 50000]
    ev = json.load(open(d / "eval.json"))
    return {
        "run": str(d), "steps": xs[-1], "r50k": at(50000), "r100k": at(100000), "r150k": at(150000),
        "final": last, "mean": st.fmean(raw), "converged_at": xs[k], "max_drop": drop, "tail_std": st.pstdev(tail),
        "final_error_mm": 1e3 * ev["all"]["final_error"], "mean_error_mm": 1e3 * ev["all"]["mean_error"],
    }


def main():
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/repro/runs")
    groups = {}
    for m in sorted(root.glob("**/metrics.csv")):
        d = m.parent
        if not (d / "eval.json").exists():
            print(f"skipping {d}: not finished", file=sys.stderr)
            continue
        groups.setdefault(d.parent.name, []).append(run_stats(d))
    keys = ["r50k", "r100k", "r150k", "final", "mean", "converged_at", "max_drop", "tail_std", "final_error_mm", "mean_error_mm"]
    print("| group | runs | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 2) + "|")
    for g, rs in groups.items():
        cells = []
        for k in keys:
            v = [r[k] for r in rs if r[k] == r[k]]  # a 100k-step run has no reward at 150k (NaN)
            if not v:
                cells.append("-")
                continue
            m, s = st.fmean(v), st.pstdev(v)
            cells.append(f"{m:.0f} ± {s:.0f}" if k == "converged_at" else f"{m:.3g} ± {s:.2g}")
        print(f"| {g} | {len(rs)} | " + " | ".join(cells) + " |")
    print()
    print("| run | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for rs in groups.values():
        for r in rs:
            print(f"| {r['run']} | " + " | ".join(f"{r[k]:.0f}" if k == "converged_at" else f"{r[k]:.3g}" for k in keys) + " |")


if __name__ == "__main__":
    main()
