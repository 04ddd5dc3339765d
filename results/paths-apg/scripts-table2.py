#!/usr/bin/env python3
"""docs/paths.md's APG tracking tables from results/paths-apg (micrometres, RMS after the settle time):
`python3 results/paths-apg/scripts-table2.py`."""
import csv, json, os, statistics, sys
R = os.path.dirname(os.path.abspath(__file__)) if len(sys.argv) < 2 else sys.argv[1]   # results/paths-apg
def fam(d):
    p = os.path.join(d, 'eval_episodes.csv')
    if not os.path.exists(p): return None
    r = [float(x['track_rms_error']) * 1e6 for x in csv.DictReader(open(p))]
    return statistics.mean(r), statistics.median(r), max(r)
def aim(d):
    p = os.path.join(d, 'eval.json')
    if not os.path.exists(p): return None
    t = json.load(open(p))['tracking']; return t['rms_error'] * 1e6, t['max_error'] * 1e6
def g(x): return f'{x:.0f}' if x >= 100 else f'{x:.1f}' if x >= 10 else f'{x:.2f}'
def f(v, fmt): return ' / '.join(g(x) for x in v) if v else 'not run'
rows = [('4-cable', 'circle', 'circles r 0.15-0.34 m, 0.2-0.6 m/s; aim: 0.3 m, 0.5 m/s', 's4', 'circle', 10, 96, 0.8),
        ('4-cable', 'figure-eight', 'half-width 0.15-0.34 m, peak 0.2-0.64 m/s; aim: 0.3 m, peak 0.5 m/s', 's4', 'fig8', 10, 96, 0.8),
        ('4-cable', 'large circle', 'tilted circles r 0.4-0.5 m, 0.2-0.6 m/s; aim: 0.5 m, 0.5 m/s', 's4', 'large', 10, 64, 0.8),
        ('8-cable', 'circle', 'as the 4-cable robot\'s', 's8', 'circle', 32, 192, 1.0),
        ('8-cable', 'figure-eight', 'as the 4-cable robot\'s', 's8', 'fig8', 32, 192, 1.0),
        ('8-cable', 'large circle', 'tilted circles r 0.35-0.45 m; aim: 0.45 m, 0.5 m/s', 's8', 'large', 32, 192, 0.8)]
fmt = '{:.4f}'
print('| robot, paths | controller | family (100 paths): mean / median / worst RMS, um | aim path: RMS / max, um |')
print('|---|---|---|---|')
for robot, pname, desc, r, p, wpt, wtr, ztr in rows:
    lab = f'{robot} {pname}'
    for s in (0, 1, 2):
        d = f'{R}/tuned-base/{r}-{p}/seed-{s}'
        print(f'| {lab} | APG seed {s} | {f(fam(d), fmt)} | {f(aim(d + "/eval-aim"), fmt)} |')
    print(f'| {lab} | PD+FF tuned on these paths: omega_n {wtr}, zeta {ztr} | {f(fam(f"{R}/pd/{r}-{p}-tw{wtr}-family"), fmt)} | {f(aim(f"{R}/pd/{r}-{p}-tw{wtr}-aim"), fmt)} |')
    print(f'| {lab} | PD+FF tuned on points: omega_n {wpt}, zeta 0.8 | {f(fam(f"{R}/pd/{r}-{p}-w{wpt}-family"), fmt)} | {f(aim(f"{R}/pd/{r}-{p}-w{wpt}-aim"), fmt)} |')
    if wpt != 12:
        print(f'| {lab} | PD+FF omega_n 12, zeta 0.8 | {f(fam(f"{R}/pd/{r}-{p}-w12-family"), fmt)} | {f(aim(f"{R}/pd/{r}-{p}-w12-aim"), fmt)} |')
print()
print('| robot, paths | APG on the PD at omega_n 12 (seeds run) | family: mean / median / worst RMS, um | aim path: RMS / max, um |')
print('|---|---|---|---|')
for robot, pname, desc, r, p, *_ in rows:
    for s in (0, 1, 2):
        d = f'{R}/omega12-base/{r}-{p}/seed-{s}'
        if os.path.exists(d + '/eval_episodes.csv'):
            print(f'| {robot} {pname} | seed {s} | {f(fam(d), fmt)} | {f(aim(d + "/eval-aim"), fmt)} |')
