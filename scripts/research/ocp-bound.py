#!/usr/bin/env python3
"""How much better than the tuned PD can any controller be? Issue 12's headroom, by optimal control.

For each of pd-headroom.py's 200 random start/target pairs (its seed, its numpy closed loop), the
tension sequence of the first N steps that minimises the summed distance to the target is solved
for with CasADi's IPOPT (direct multiple shooting: one state per step, the same RK4 step at 5 ms as
constraints, tensions in [0, 20] N, the walls as bounds on the position; warm start: the PD's own
trajectory). Each solution is then tracked through cspr_env's numpy physics
(configs/residual-pd.toml's robot, with its walls), the tuned PD (omega_n 12, zeta 0.8) taking over
after N steps, and scored like `cspr eval` scores: the mean distance over a 20-s episode. That
closed-loop score is what is reported, so a solver that stopped early or a model mismatch can only
make the optimum look worse.

IPOPT finds a local optimum (and where the plan scores worse than the PD, the PD is kept), so the ratio printed is an upper bound on the best any controller
(feedback or not) can reach on these pairs: the headroom is at least this large. Only ratios to
the PD on the same pairs are meaningful (cspr's evaluation set is not reproduced here).

    pip install numpy casadi
    python3 scripts/research/ocp-bound.py [N=400] [pairs=200] [PAIRS.csv] [CURVES.csv]   # 3-5 s a pair on one core
    python3 scripts/research/ocp-bound.py --cspr-eval configs/residual-pd.toml 200 200   # on cspr's evaluation set

With a third argument it also writes its pairs as a CSV that `cspr eval --pairs` reads, so the
numpy loop can be checked against cspr's f64 reference: on the 200 pairs,
`cspr eval --controller pd --set control.omega_n=12 --set control.zeta=0.8 --pairs PAIRS.csv
--backend cpu` gives the script's PD numbers (4.730 mm, 4.470 mm on the 197 holdable targets).
"""
import importlib.util
import pathlib
import sys
import time

import casadi as ca
import numpy as np

spec = importlib.util.spec_from_file_location('headroom', pathlib.Path(__file__).with_name('pd-headroom.py'))
h = importlib.util.module_from_spec(spec)
spec.loader.exec_module(h)

# --cspr-eval CONFIG: the first `pairs` pairs of cspr's evaluation set of CONFIG (eval.seed), the
# very pairs `cspr eval --episodes PAIRS` scores, instead of pd-headroom.py's own.
CSPR_EVAL = None
if '--cspr-eval' in sys.argv:
    i = sys.argv.index('--cspr-eval')
    CSPR_EVAL = sys.argv[i + 1]
    del sys.argv[i:i + 2]
N = int(sys.argv[1]) if len(sys.argv) > 1 else 400   # optimised steps (2 s); the PD after them
n = int(sys.argv[2]) if len(sys.argv) > 2 else 200
STEPS = 4000                                           # cspr eval's 20-s episode
TRACK_OMEGA = 40.0                                     # rad/s: the tracking PD around the plan
SMOOTH = 1e-6                                          # m^2: |e| ~ sqrt(|e|^2 + 1 mm^2), for IPOPT's Hessian


def closed_loop(p0, pt, plan=None):
    """The numpy loop: the planned trajectory first, then the tuned PD; the distance after every
    step (STEPS, n), the states before every step (STEPS, n, 4), [p, v], and the tensions of
    every step (STEPS, n, 2).

    `plan` = (states (N + 1, n, 4), tensions (N, n, 2)) is tracked, not replayed blindly: the
    planned force plus a stiff PD on the deviation from the planned state, allocated like the PD's
    (a cable robot under fixed tensions is not stable open loop, so a replay would drift). On the
    plan the correction is zero and the allocation returns the planned tensions exactly.
    """
    p, v = p0.copy(), np.zeros_like(p0)
    err, states, ten = np.empty((STEPS, len(p0))), np.empty((STEPS, len(p0), 4)), np.empty((STEPS, len(p0), 2))
    for k in range(STEPS):
        states[k] = np.concatenate([p, v], 1)
        if plan is not None and k < len(plan[1]):
            xs, us = plan[0][k], plan[1][k]
            E = h.units(xs[:, :2])
            force = us[:, 0:1] * E[:, 0] + us[:, 1:2] * E[:, 1]
            w, z = TRACK_OMEGA, 1.0
            force = force + h.m * (w * w * (xs[:, :2] - p) + 2 * z * w * (xs[:, 2:] - v))
            t = h.box_lsq(p, force)
        else:
            t = h.box_lsq(p, h.m * (h.pd_law(12.0, 0.8)(p, v, pt) - h.g))
        ten[k] = t
        p, v = h.walls(*h.rk4(p, v, t))
        err[k] = np.linalg.norm(pt - p, axis=1)
    return err, states, ten


def rk4_step():
    """cspr_env's RK4 step (src/env/dynamics.rs), symbolic for CasADi: state [p, v], tensions u;
    the cable's length is smoothed by 1e-12 m^2 where cspr_env guards it with a minimum length."""
    x, u = ca.SX.sym('x', 4), ca.SX.sym('u', 2)

    def f(s):
        a = ca.vertcat(float(h.g[0]), float(h.g[1]))
        for i in range(2):
            d = ca.vertcat(h.A[i, 0] - s[0], h.A[i, 1] - s[1])
            a = a + u[i] * d / ca.sqrt(ca.sumsqr(d) + 1e-12) / h.m
        return ca.vertcat(s[2], s[3], a)

    dt = h.dt
    k1 = f(x); k2 = f(x + dt / 2 * k1); k3 = f(x + dt / 2 * k2); k4 = f(x + dt * k3)
    return ca.Function('F', [x, u], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)]).map(N)


def straight_line(p0, pt, duration=0.4):
    """States along the straight line on a minimum-jerk profile (then at rest on the target) and
    the tensions that hold the target: a warm start that knows nothing of the PD. (N + 1, n, 4), (N, n, 2)."""
    s = np.clip(np.arange(N + 1) * h.dt / duration, 0.0, 1.0)
    pos = p0[None] + (pt - p0)[None] * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)[:, None, None]
    vel = np.gradient(pos, h.dt, axis=0)
    hold = h.box_lsq(pt, -h.m * h.g[None].repeat(len(pt), 0))
    return np.concatenate([pos, vel], 2), np.repeat(hold[None], N, 0)


def optimise(F, p0, pt, warm_x, warm_u):
    opti = ca.Opti()
    X, U = opti.variable(4, N + 1), opti.variable(2, N)
    opti.subject_to(X[:, 1:] == F(X[:, :-1], U))
    opti.subject_to(X[:, 0] == np.r_[p0, 0.0, 0.0])
    opti.subject_to(opti.bounded(0.0, U, h.t_hi))
    for j in range(2):
        opti.subject_to(opti.bounded(h.lo[j], X[j, 1:], h.hi[j]))
    e = X[0:2, 1:] - pt[:, None]
    opti.minimize(ca.sum2(ca.sqrt(ca.sum1(e * e) + SMOOTH)))
    opti.set_initial(X, warm_x)
    opti.set_initial(U, warm_u)
    opti.solver('ipopt', {'print_time': 0}, {'print_level': 0, 'sb': 'yes', 'max_iter': 500, 'tol': 1e-8})
    try:
        sol = opti.solve()
        return sol.value(X).T, sol.value(U).T, 'solved'
    except RuntimeError:
        return opti.debug.value(X).T, opti.debug.value(U).T, opti.debug.stats()['return_status']


def cspr_eval_pairs(config, count):
    """cspr's evaluation pairs of `config` (cspr_env.eval_pairs, held to `cspr eval --pairs` by
    sb3-peer.py --parity-check), the starts placed inside the walls as cspr places them."""
    from cspr_env import eval_pairs, load_config
    starts, targets = eval_pairs(load_config(config), episodes=count)
    p0 = h.walls(np.array(starts, dtype=float), np.zeros((count, 2)))[0]
    return p0, np.array(targets, dtype=float)


def main():
    p0, pt = cspr_eval_pairs(CSPR_EVAL, n) if CSPR_EVAL else h.pairs(n)
    if len(sys.argv) > 3:
        with open(sys.argv[3], 'w') as f:
            f.write('start_x,start_y,target_x,target_y\n')
            for a, b in zip(p0.tolist(), pt.tolist()):
                f.write(f'{a[0]!r},{a[1]!r},{b[0]!r},{b[1]!r}\n')
    err_pd, xs, ten_pd = closed_loop(p0, pt)   # the PD's trajectory: the warm start
    F, plan_x, plan_u, status, t0 = rk4_step(), np.empty((N + 1, n, 4)), np.empty((N, n, 2)), [], time.time()
    for j in range(n):
        plan_x[:, j], plan_u[:, j], s = optimise(F, p0[j], pt[j], xs[:N + 1, j].T, ten_pd[:N, j].T)
        status.append(s)
        if j % 25 == 0:
            print(f'pair {j}: {s} ({time.time() - t0:.0f} s)', flush=True)
    err_plan, _, _ = closed_loop(p0, pt, (plan_x, plan_u))
    # Where IPOPT stopped early or its plan lost to the PD (a local optimum), a second start: the
    # straight line to the target on a minimum-jerk profile, with the tensions that hold the target.
    retry = np.flatnonzero((np.array(status) != 'solved') | (err_plan.sum(0) > err_pd.sum(0)))
    if len(retry):
        line_x, line_u = straight_line(p0[retry], pt[retry])
        for i, j in enumerate(retry):
            x2, u2, s2 = optimise(F, p0[j], pt[j], line_x[:, i].T, line_u[:, i].T)
            e2, _, _ = closed_loop(p0[j:j + 1], pt[j:j + 1], (x2[:, None], u2[:, None]))
            if e2.sum() < err_plan[:, j].sum():
                err_plan[:, j], status[j] = e2[:, 0], s2 + ' (second start)'
    # The PD's own tensions are a feasible plan too (and it may use the walls, which the solver's
    # smooth model cannot: an inelastic wall brakes for free), so the optimum is at least as good
    # as the better of the two on every pair.
    worse = err_plan.sum(0) > err_pd.sum(0)
    err_opt = np.where(worse[None], err_pd, err_plan)
    print(f'second starts: {len(retry)} pairs; the plan is still worse than the PD on {worse.sum()} (kept: the PD there)')
    hold = err_pd[-1] < 1e-3
    print('solver:', {s: status.count(s) for s in sorted(set(status))})
    for name, sel in [('all', np.ones(n, bool)), ('holdable', hold)]:
        a, b = 1e3 * err_pd[:, sel].mean(), 1e3 * err_opt[:, sel].mean()
        print(f'{name} ({sel.sum()} pairs): mean error over 20 s, tuned PD {a:.3f} mm, '
              f'best plan {b:.3f} mm: ratio {b / a:.3f}')
    if len(sys.argv) > 4:   # the mean error at every step, PD and best plan, beside `cspr eval --out`'s eval_steps.csv
        with open(sys.argv[4], 'w') as f:
            f.write('step,time,pd_mean_error,plan_mean_error\n')
            for k in range(STEPS):
                f.write(f'{k + 1},{(k + 1) * h.dt:.6f},{err_pd[k].mean():.9f},{err_opt[k].mean():.9f}\n')
    ratio = err_opt.sum(0) / err_pd.sum(0)
    print('per-pair ratio, percentiles 10/50/90:', np.percentile(ratio, [10, 50, 90]).round(3))
    dx = pt[:, 0] - p0[:, 0]
    for name, sel in [('target > 10 cm below', dx > 0.1), ('within 10 cm in height', abs(dx) <= 0.1), ('> 10 cm above', dx < -0.1)]:
        print(f'  {name} ({sel.sum()} pairs): ratio {err_opt[:, sel].sum() / err_pd[:, sel].sum():.3f}')


if __name__ == '__main__':
    main()
