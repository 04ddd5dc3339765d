#!/usr/bin/env python3
"""Where in the episode a controller loses to the optimal plans: the mean error over the pairs at
chosen times, and the mean over 20 s, from `ocp-bound.py`'s per-step curves (PD and plan) beside
`cspr eval --pairs ... --out DIR`'s eval_steps.csv for each policy, all on the same pairs.

    python3 scripts/research/ocp-bound.py 400 40 PAIRS.csv OCP.csv
    cspr eval --policy P.safetensors --pairs PAIRS.csv --backend cpu --out DIR
    python3 scripts/research/time-profile.py OCP.csv NAME=DIR/eval_steps.csv ...
"""
import csv
import sys

TIMES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)


def column(path, name):
    with open(path) as f:
        return [float(r[name]) for r in csv.DictReader(f)]


def main():
    curves = {'tuned PD': column(sys.argv[1], 'pd_mean_error'), 'optimal plan': column(sys.argv[1], 'plan_mean_error')}
    for arg in sys.argv[2:]:
        name, path = arg.split('=', 1)
        curves[name] = column(path, 'mean_error')
    dt = 0.005
    print('| mean error (mm) at t = | ' + ' | '.join(f'{t:.1f} s' for t in TIMES) + ' | mean over 20 s |')
    print('|---' * (len(TIMES) + 2) + '|')
    for name, c in curves.items():
        cells = [f'{1e3 * c[round(t / dt) - 1]:.1f}' for t in TIMES]
        print(f'| {name} | ' + ' | '.join(cells) + f' | {1e3 * sum(c) / len(c):.2f} |')


if __name__ == '__main__':
    main()
