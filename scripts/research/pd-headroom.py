#!/usr/bin/env python3
"""A probe of issue 12's headroom: do simple nonlinear feedback laws beat the tuned PD?

A numpy prototype on cspr's physics (scripts/cspr_env.py with configs/residual-pd.toml: RK4 at
5 ms, walls, Table 1's robot) with cspr's controller structure (a desired acceleration, the force
m (a_d - g), the exact box-constrained least-squares tensions in [0, 20] N: cspr_env's copy of
src/env/control.rs) and its own 200
random start/target pairs over 10-s episodes (cspr's evaluation set is not reproduced here; only ratios to the PD on the
same pairs are meaningful). Compared with the tuned PD (omega_n 12, zeta 0.8): a gain schedule
(omega from w_far far away to w_near close in), a square-root braking law (the desired speed
toward the target sqrt(2 a_b eps), capped by k_lin eps, tracked with gain k_v) and the same law with
a weaker braking deceleration when the target is above (only gravity pulls down).

    python3 scripts/research/pd-headroom.py        # about 30 s on one core (numpy)
"""
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))  # scripts/, for cspr_env
from cspr_env import Params, apply_walls, box_lsq_tensions, cable_units, load_config, rk4_step  # noqa: E402

# The robot, step and walls of configs/residual-pd.toml (Table 1, RK4 at 5 ms, tensions in [0, 20] N),
# stepped by cspr_env's physics (the numpy copy that sb3-peer.py --parity-check holds to cspr).
P = Params(load_config(pathlib.Path(__file__).resolve().parents[2] / 'configs' / 'residual-pd.toml'))
A = np.array(P.anchors); m = P.mass; g = np.array([P.gx, P.gy]); dt = P.dt; t_hi = P.t_hi
lo = np.array([P.walls['x'][0], P.walls['y'][0]]); hi = np.array([P.walls['x'][1], P.walls['y'][1]])


def units(p):
    """The cables' unit vectors at positions p (n, 2): (n, cable, 2)."""
    (e1x, e1y), (e2x, e2y) = cable_units(p[:, 0], p[:, 1], P)
    return np.stack([np.stack([e1x, e1y], 1), np.stack([e2x, e2y], 1)], 1)


def box_lsq(p, f):
    """cspr's allocation (cspr_env.box_lsq_tensions) at positions p (n, 2) for forces f (n, 2): (n, 2)."""
    t0, t1 = box_lsq_tensions(p[:, 0], p[:, 1], f[:, 0], f[:, 1], P)
    return np.stack([t0, t1], 1)


def rk4(p, v, t):
    px, py, vx, vy = rk4_step(p[:, 0], p[:, 1], v[:, 0], v[:, 1], t[:, 0], t[:, 1], P)
    return np.stack([px, py], 1), np.stack([vx, vy], 1)


def walls(p, v):
    px, py, vx, vy = apply_walls(p[:, 0], p[:, 1], v[:, 0], v[:, 1], P.walls)
    return np.stack([px, py], 1), np.stack([vx, vy], 1)


def pairs(n=200, seed=1):
    """The probe's start/target pairs: uniform over Table 1's box, starts placed inside the walls."""
    r = np.random.default_rng(seed)
    p = np.stack([r.uniform(0, 1, n), r.uniform(-.3, .3, n)], 1); pd = np.stack([r.uniform(0, 1, n), r.uniform(-.3, .3, n)], 1)
    return walls(p, np.zeros_like(p))[0], pd


def mean_error_mm(ctrl, n=200, seed=1, steps=2000):
    p, pd = pairs(n, seed)
    v = np.zeros_like(p); total = 0.0
    for _ in range(steps):
        t = box_lsq(p, m * (ctrl(p, v, pd) - g))
        p, v = walls(*rk4(p, v, t)); total += np.linalg.norm(pd - p, axis=1).mean()
    return 1e3 * total / steps


def pd_law(wn, z):
    return lambda p, v, pd: wn * wn * (pd - p) - 2 * z * wn * v


def scheduled(w_far, w_near, r0, z):
    def c(p, v, pd):
        e = pd - p; w = w_far + (w_near - w_far) * r0 / (r0 + np.linalg.norm(e, axis=1, keepdims=True))
        return w * w * e - 2 * z * w * v
    return c


def sqrt_braking(ab_up, ab_down, kv, k_lin):
    def c(p, v, pd):
        e = pd - p; eps = np.linalg.norm(e, axis=1, keepdims=True)
        ab = np.where(e[:, :1] < 0, ab_up, ab_down)
        return kv * (e / np.maximum(eps, 1e-12) * np.minimum(np.sqrt(2 * ab * eps), k_lin * eps) - v)
    return c


if __name__ == "__main__":
    base = mean_error_mm(pd_law(12, 0.8))
    print(f"tuned PD (omega_n 12, zeta 0.8): {base:.3f} mm")
    laws = [("gain schedule 12 -> 24 within 5 cm, zeta 0.8", scheduled(12, 24, 0.05, 0.8)),
            ("gain schedule 10 -> 30 within 3 cm, zeta 0.9", scheduled(10, 30, 0.03, 0.9)),
            ("sqrt braking a_b 10, k_v 40, k_lin 10", sqrt_braking(10, 10, 40, 10)),
            ("sqrt braking a_b 10, k_v 30, k_lin 8", sqrt_braking(10, 10, 30, 8)),
            ("sqrt braking a_b 8 up / 15 down, k_v 40, k_lin 10", sqrt_braking(8, 15, 40, 10)),
            ("sqrt braking a_b 8 up / 25 down, k_v 40, k_lin 10", sqrt_braking(8, 25, 40, 10))]
    for name, law in laws:
        e = mean_error_mm(law)
        print(f"{name}: {e:.3f} mm ({e / base:.3f} x the tuned PD)")
