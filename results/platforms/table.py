#!/usr/bin/env python3
"""The SAC-against-PD tables of docs/platforms.md, from this study's files (run from anywhere):
    python3 results/platforms/table.py
One row per seed (every seed of each protocol), beside the tuned PD on the same 200 pairs."""
import json, glob, os, re

HERE = os.path.dirname(os.path.abspath(__file__))

def load(p):
    with open(os.path.join(HERE, p)) as f:
        return json.load(f)

def wall(log):
    m = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", open(log).read())
    if not m:
        return ""
    parts = [float(x) for x in m.group(1).split(":")]
    s = sum(x * 60 ** i for i, x in enumerate(reversed(parts)))
    return f"{s / 60:.1f} min"

def row(name, d, pd_mean, w=""):
    h = d["pose"]["holdable"]
    return (f"| {name} | {d['all']['mean_error'] * 1e3:.3f} mm | {d['all']['mean_error'] / pd_mean:.3f} | "
            f"{h['final_position_error_mm']:.3f} mm ({h['final_position_error_mm_max']:.2f}) | "
            f"{h['final_orientation_error_deg']:.3f} deg ({h['final_orientation_error_deg_max']:.2f}) | "
            f"{h['success_rate'] * 100:.1f}% | {d['all']['final_spread'] * 1e3:.4f} mm | "
            f"{h['final_min_tension_n']:.1f} N, {h['slack_episodes']} | {w} |")

STUDIES = [
    ("ideal cables, fade 0.02 m", "sac-ipanema2", "pd200/ipanema2-w10/eval.json", "tuned PD (omega_n 10, zeta 0.8)"),
    ("ideal cables, fade 0.2 m", "sac-ipanema2-fade0.2", "pd200/ipanema2-w10/eval.json", "tuned PD (omega_n 10, zeta 0.8)"),
    ("elastic cables, fade 0.02 m", "sac-ipanema2-elastic", "pd200/ipanema2-elastic-w14/eval.json", "tuned PD (omega_n 14, zeta 0.8)"),
    ("elastic cables, fade 0.2 m", "sac-ipanema2-elastic-fade0.2", "pd200/ipanema2-elastic-w14/eval.json", "tuned PD (omega_n 14, zeta 0.8)"),
]
for title, study, pd_file, pd_name in STUDIES:
    seeds = sorted(glob.glob(os.path.join(HERE, study, "seed-*", "eval200", "eval.json")))
    if not seeds or not os.path.exists(os.path.join(HERE, pd_file)):
        continue
    pd = load(pd_file)
    pd_mean = pd["all"]["mean_error"]
    print(f"\n{title}\n")
    print("| controller | mean position error over the episode | / tuned PD | final position error, holdable (max) | final orientation error, holdable (max) | success (< 1 mm and < 0.1 deg) | error spread over the final 10 % | lowest tension at rest, slack episodes | wall time |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(row(pd_name, pd, pd_mean))
    for f in seeds:
        seed = f.split(os.sep)[-3]
        print(row(f"SAC {seed}", json.load(open(f)), pd_mean, wall(os.path.join(os.path.dirname(os.path.dirname(f)), "train.log"))))
