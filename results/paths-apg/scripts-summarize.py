#!/usr/bin/env python3
"""Per-run tracking figures from eval_episodes.csv (per-episode RMS after the settle time):
mean, median and max over episodes, in mm; the aim path's RMS from DIR/eval-aim."""
import csv, json, statistics, sys, os
def fam(d):
    rows = list(csv.DictReader(open(os.path.join(d, 'eval_episodes.csv'))))
    r = [float(x['track_rms_error']) * 1e3 for x in rows]
    m = [float(x['track_max_error']) * 1e3 for x in rows]
    return len(r), statistics.mean(r), statistics.median(r), max(r), max(m)
for d in sys.argv[1:]:
    n, mean, med, worst, mx = fam(d)
    line = f"{d}: family n={n} rms mean {mean:.4f} median {med:.4f} worst {worst:.3f} max {mx:.3f} mm"
    a = os.path.join(d, 'eval-aim', 'eval.json')
    if os.path.exists(a):
        t = json.load(open(a))['tracking']
        line += f" | aim rms {t['rms_error']*1e3:.4f} max {t['max_error']*1e3:.4f} mm"
    print(line)
