#!/usr/bin/env python3
"""The measures docs/REPRODUCTION.md's verdicts rest on that `cspr report` does not print, from the
committed files alone (plain Python, no numpy):

  1. C1's variance of the training reward, the same four measures under both workspace models:
     the band (the between-seed standard deviation of the smoothed curve, as Fig. 4 draws it,
     averaged over the run, and the step until which r3's band is the narrowest), the between-seed
     spread of the mean reward over the run, the between-seed spread of the smoothed reward at the
     end, and the within-run spread over the last 50k steps (mean over seeds);
  2. C3's reward at the end per seed, RK4 against Euler;
  3. every final evaluation's mean and median final error and the share of its episodes that left
     the workspace (cspr's paper runs and SB3's peer runs);
  4. walls r3 cspr against SB3 over seeds 0-2, 0-4 and 0-6, in the order the seeds were added.

    python3 scripts/research/repro-measures.py [ROOT=.]

Smoothing and spreads as `cspr report` computes them (configs/report/paper.toml: a 5-row trailing
mean; population standard deviation), so the numbers it shares with docs/figures/repro/summary.md
agree with it to the printed digit.
"""
import csv
import json
import math
import pathlib
import sys

ROOT = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else ".")
RUNS = ROOT / "results/repro/runs"
SB3 = ROOT / "results/vs-sb3"
SMOOTH = 5
TAIL = 50_000


def mean_std(v):
    m = sum(v) / len(v)
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / len(v))


def reward_curve(run):
    with open(run / "metrics.csv") as f:
        return [(float(r["env_steps"]), float(r["reward_mean"])) for r in csv.DictReader(f)]


def smooth(c, w=SMOOTH):
    out = []
    for i in range(len(c)):
        win = c[max(0, i + 1 - w): i + 1]
        out.append((c[i][0], sum(p[1] for p in win) / len(win)))
    return out


def seeds(group_dir):
    return sorted(p for p in group_dir.glob("seed-*") if (p / "metrics.csv").exists())


def c1():
    print("## C1: variance of the training reward, same measures for both models\n")
    print("| model | reward | band: between-seed std of the smoothed curve, mean over the run | "
          "between-seed std of the mean reward over the run | between-seed std of the smoothed reward at the end | "
          "within-run std over the last 50k steps (mean ± std over seeds) |")
    print("|---|---|---|---|---|---|")
    bands = {}
    for model, cfgs in (("free", ["paper-free-r1", "paper-free-r2", "paper-free-r3"]),
                        ("walls", ["paper-r1", "paper-r2", "paper-r3"])):
        for cfg in cfgs:
            runs = seeds(RUNS / model / cfg)
            raw = [reward_curve(r) for r in runs]
            sm = [smooth(c) for c in raw]
            n = min(len(c) for c in sm)
            band = [(sm[0][i][0], mean_std([c[i][1] for c in sm])[1]) for i in range(n)]
            bands[(model, cfg)] = band
            over_run = mean_std([mean_std([p[1] for p in c])[0] for c in raw])[1]
            at_end = mean_std([c[-1][1] for c in sm])[1]
            tails = [mean_std([p[1] for p in c if p[0] > c[-1][0] - TAIL])[1] for c in raw]
            tm, ts = mean_std(tails)
            print(f"| {model} | {cfg.split('-')[-1]} | {mean_std([b[1] for b in band])[0]:.3f} | {over_run:.3f} | "
                  f"{at_end:.3f} | {tm:.3f} ± {ts:.3f} |")
    for model, cfgs in (("free", ["paper-free-r1", "paper-free-r2", "paper-free-r3"]),
                        ("walls", ["paper-r1", "paper-r2", "paper-r3"])):
        b = [bands[(model, c)] for c in cfgs]
        n = min(len(x) for x in b)
        narrowest = [i for i in range(n) if b[2][i][1] <= min(b[0][i][1], b[1][i][1])]
        share = len(narrowest) / n
        # the last step of the first stretch from the start on which r3's band is the narrowest
        first_run_end = None
        for i in range(n):
            if i in narrowest:
                first_run_end = b[2][i][0]
            elif first_run_end is not None and b[2][i][0] > 20_000:
                break
        print(f"\n{model}: r3's band is the narrowest of the three at {share:.0%} of the logged steps; "
              f"first stretch ends at {first_run_end:.0f} steps" if first_run_end else
              f"\n{model}: r3's band is the narrowest at {share:.0%} of the logged steps")
    print()


def c3():
    print("## C3: reward at the end (smoothed), per seed\n")
    for cfg in ("paper-euler-dt0.01", "paper-rk4-dt0.01"):
        ends = [smooth(reward_curve(r))[-1][1] for r in seeds(RUNS / "walls" / cfg)]
        print(f"- {cfg}: " + ", ".join(f"seed {i} {e:.3f}" for i, e in enumerate(ends)))
    print()


def eval_of(run):
    e = json.loads((run / "eval.json").read_text())
    return e["all"]["final_error"] * 1e3, e["all"]["final_error_median"] * 1e3, e["all"]["terminated_fraction"]


def finals():
    print("## Final evaluations: mean (median) final error, mm; episodes that left the workspace\n")
    print("| group | cspr seeds 0, 1, 2 | cspr mean of the means; of the medians | SB3 seeds | SB3 mean of the means; of the medians |")
    print("|---|---|---|---|---|")
    pairs = [("free", "paper-free-r1", "free-r1"), ("free", "paper-free-r2", "free-r2"), ("free", "paper-free-r3", "free-r3"),
             ("walls", "paper-r1", "walls-r1"), ("walls", "paper-r2", "walls-r2"), ("walls", "paper-r3", "walls-r3")]

    def cell(rows):
        return "; ".join(f"{m:.1f} ({md:.1f})" + (f", {t:.0%} left" if t > 0 else "") for m, md, t in rows)

    for model, cfg, sb in pairs:
        c = [eval_of(r) for r in seeds(RUNS / model / cfg)]
        s = [eval_of(p) for p in sorted((SB3 / "sb3").glob(f"{sb}-seed-*"))]
        cm, cs = mean_std([x[0] for x in c])
        cmd, cmds = mean_std([x[1] for x in c])
        sm, ss = mean_std([x[0] for x in s])
        smd, smds = mean_std([x[1] for x in s])
        print(f"| {model} {cfg.split('-')[-1]} | {cell(c)} | {cm:.1f} ± {cs:.1f}; {cmd:.1f} ± {cmds:.1f} | {cell(s)} | "
              f"{sm:.1f} ± {ss:.1f}; {smd:.1f} ± {smds:.1f} |")
    print("\n(SB3's free groups: seeds 1 and 2, the peer's; seed 0 is PEERS.md's and left no files.)\n")
    # An episode that leaves the free workspace (|x|, |y| <= 3 m) keeps its error at the step it left,
    # and every target lies in x in [0, 1], |y| <= 0.3 m: so each such episode ends at least 2 m away.
    print("Runs with episodes that left the workspace (each frozen at least 2 m from its target):\n")
    for run in sorted(list(RUNS.glob("*/*/seed-*")) + list((SB3 / "sb3").glob("*-seed-*"))):
        e = json.loads((run / "eval.json").read_text())["all"]
        if e["terminated_fraction"] > 0:
            n = e["episodes"]
            k = round(e["terminated_fraction"] * n)
            rest = (e["final_error"] * n - k * 2.0) / (n - k)
            print(f"- {run.relative_to(ROOT)}: {k} of {n} episodes; final error {e['final_error'] * 1e3:.1f} mm "
                  f"(median {e['final_error_median'] * 1e3:.1f}); they add at least {k * 2000 / n:.0f} mm to the mean, "
                  f"the other {n - k} average at most {rest * 1e3:.1f} mm")
            per = run / "eval_episodes.csv"
            if per.exists():  # the peer's runs have the per-episode rows: the exact values
                with open(per) as f:
                    rows = list(csv.DictReader(f))
                left = [float(r["final_error"]) for r in rows if r["terminated"] == "1"]
                stay = [float(r["final_error"]) for r in rows if r["terminated"] != "1"]
                print(f"  (per episode: left at {', '.join(f'{x:.2f}' for x in left)} m; "
                      f"the other {len(stay)} average {1e3 * sum(stay) / len(stay):.1f} mm)")
    print()


def walls_r3_order():
    print("## Walls r3, cspr against SB3, as the seeds were added\n")
    cspr = {int(r.name.split("-")[1]): eval_of(r)[0] for r in seeds(RUNS / "walls/paper-r3")}
    cspr.update({int(r.name.split("-")[1]): eval_of(r)[0] for r in seeds(SB3 / "extra-seeds/paper-r3")})
    sb3 = {}
    for p in list((SB3 / "sb3").glob("walls-r3-seed-*")) + list((SB3 / "extra-seeds/sb3").glob("walls-r3-seed-*")):
        sb3[int(p.name.split("-")[-1])] = eval_of(p)[0]
    for upto in (2, 4, 6):
        c = mean_std([cspr[s] for s in range(upto + 1)])
        s = mean_std([sb3[s] for s in range(upto + 1)])
        closer = sum(1 for k in range(upto + 1) if cspr[k] < sb3[k])
        print(f"- seeds 0-{upto}: cspr {c[0]:.1f} ± {c[1]:.1f} mm, SB3 {s[0]:.1f} ± {s[1]:.1f} mm "
              f"(cspr {'closer' if c[0] < s[0] else 'farther'} by {abs(c[0] - s[0]):.1f} mm; closer on {closer} of {upto + 1} seeds)")
    print()


if __name__ == "__main__":
    c1()
    c3()
    finals()
    walls_r3_order()
