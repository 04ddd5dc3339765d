"""cspr's robot in numpy: its counter-based RNG, its physics and its tension allocation, with the
parameters of a config as the cspr binary resolves it (`cspr config --print`).

The one numpy model for the Python tools beside cspr (sb3-peer.py, research/pd-headroom.py,
research/ocp-bound.py, research/squash-stats.py), so that they all run the equations of
src/env/dynamics.rs and src/env/control.rs.
`sb3-peer.py --parity-check CSPR` holds this copy to the cspr binary: the same pairs, and the same
states after each step to the last bit.
"""
import importlib.util
import json
import math
import os
import pathlib
import subprocess
import sys

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

# --------------------------------------------------------------------------------------------
# Config: as cspr resolves it (`cspr config --print`), so that no default is held here.
# --------------------------------------------------------------------------------------------

REPO = pathlib.Path(__file__).resolve().parent.parent


def cspr_bin():
    """The cspr binary the scripts call: $CSPR_BIN, else target/release/cspr of this checkout."""
    b = os.environ.get("CSPR_BIN")
    if b:
        return b
    p = REPO / "target" / "release" / "cspr"
    if p.exists():
        return str(p)
    sys.exit("cspr binary not found: build it (cargo build --release) or set CSPR_BIN")


def resolved_config_text(path=None, sets=()):
    """The fully resolved config as TOML, every field: `cspr config --print [--config F] [--set k=v ...]`
    (cspr's defaults, the file on top, then the overrides, validated as `cspr train` does)."""
    cmd = [cspr_bin(), "config", "--print"]
    if path is not None:
        cmd += ["--config", str(path)]
    for s in sets:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)}: exit {r.returncode}: {r.stderr.strip()}")
    return r.stdout


def load_config(path=None, sets=()):
    """The resolved config as a dict (see resolved_config_text)."""
    return tomllib.loads(resolved_config_text(path, sets))


# --------------------------------------------------------------------------------------------
# cspr's counter-based RNG (src/env/rng.rs), bit for bit.
# --------------------------------------------------------------------------------------------

M32 = 0xFFFFFFFF


def pcg_hash(v):
    state = (v * 747796405 + 2891336453) & M32
    word = ((((state >> ((state >> 28) + 4)) ^ state) * 277803737)) & M32
    return ((word >> 22) ^ word) & M32


def draw_u32(seed, env, episode, k):
    lo, hi = seed & M32, (seed >> 32) & M32
    h = pcg_hash(lo ^ 0x9E3779B9)
    h = pcg_hash(h ^ hi)
    h = pcg_hash(h ^ (env & M32))
    h = pcg_hash(h ^ (episode & M32))
    return pcg_hash(h ^ k)


def draw_unit(seed, env, episode, k):
    return (draw_u32(seed, env, episode, k) >> 8) * (1.0 / 16777216.0)


def in_box(u0, u1, b):
    return (b["x"][0] + u0 * (b["x"][1] - b["x"][0]), b["y"][0] + u1 * (b["y"][1] - b["y"][0]))


def sample_pair(seed, env, episode, P):
    u = [draw_unit(seed, env, episode, k) for k in range(4)]
    return in_box(u[0], u[1], P.start_box), in_box(u[2], u[3], P.target_box)


def eval_pairs(cfg, episodes=None, seed=None):
    """cspr's evaluation set (src/eval.rs EvalSet::from_config): starts and targets, pair i drawn
    with (eval.seed, env i, episode 0)."""
    P = Params(cfg)
    n = int(episodes if episodes is not None else cfg["eval"]["episodes"])
    sd = int(seed if seed is not None else cfg["eval"]["seed"])
    pairs = [sample_pair(sd, i, 0, P) for i in range(n)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


# --------------------------------------------------------------------------------------------
# Params and the physics (src/env/dynamics.rs), vectorized over environments (numpy f64 arrays
# of shape [n]); every expression keeps cspr's operation order so results agree bit for bit.
# --------------------------------------------------------------------------------------------

MIN_CABLE_LENGTH = 1e-9


class Params:
    def __init__(self, cfg, episode_steps=None):
        r, t = cfg["robot"], cfg["task"]
        # The paper's robot only: two planar cables (cspr's `robot.anchors`, one point per cable).
        if len(r["anchors"]) != 2 or any(len(a) != 2 for a in r["anchors"]):
            raise SystemExit("cspr_env.py models the 2-cable planar robot only; robot.anchors = %r" % (r["anchors"],))
        self.anchors = [tuple(map(float, a)) for a in r["anchors"]]
        self.mass = float(r["mass"])
        self.gx, self.gy = map(float, r["gravity"])
        self.t_max = float(r["t_max"])
        self.t_hi = 2.0 * self.t_max if r["tension_mapping"] == "paper" else self.t_max
        self.t_scale = self.t_hi / 2.0
        self.dt = float(t["dt"])
        self.episode_steps = int(episode_steps if episode_steps else t["episode_steps"])
        self.integrator = t["integrator"]
        self.reward = t["reward"]
        self.k = [float(t["k1"]), float(t["k2"]), float(t["k3"]), float(t["k4"])]
        self.k_distance = float(t["k_distance"])
        self.k_rate = float(t["k_rate"])
        self.start_box = t["start_box"]
        self.target_box = t["target_box"]
        self.workspace = t["workspace"]
        self.walls = t["free_box"] if self.workspace == "free" else t["walls"]
        self.terminate_penalty = float(t["terminate_penalty"])
        self.observation = t["observation"]
        self.obs_error_scale = float(t["obs_error_scale"])


def cable_units(px, py, P):
    out = []
    for ax, ay in P.anchors:
        dx = ax - px
        dy = ay - py
        ln = np.sqrt(dx * dx + dy * dy)
        ok = ln > MIN_CABLE_LENGTH
        safe = np.where(ok, ln, 1.0)
        out.append((np.where(ok, dx / safe, 0.0), np.where(ok, dy / safe, 0.0)))
    return out


def acceleration(px, py, t0, t1, P):
    (e1x, e1y), (e2x, e2y) = cable_units(px, py, P)
    return (e1x * t0 + e2x * t1) / P.mass + P.gx, (e1y * t0 + e2y * t1) / P.mass + P.gy


def euler_step(px, py, vx, vy, t0, t1, P):
    ax, ay = acceleration(px, py, t0, t1, P)
    dt = P.dt
    c = 0.5 * dt * dt
    return px + vx * dt + ax * c, py + vy * dt + ay * c, vx + ax * dt, vy + ay * dt


def rk4_step(px, py, vx, vy, t0, t1, P):
    h = P.dt
    hh = 0.5 * h
    k1vx, k1vy = acceleration(px, py, t0, t1, P)
    k1px, k1py = vx, vy
    k2vx, k2vy = acceleration(px + k1px * hh, py + k1py * hh, t0, t1, P)
    k2px, k2py = vx + k1vx * hh, vy + k1vy * hh
    k3vx, k3vy = acceleration(px + k2px * hh, py + k2py * hh, t0, t1, P)
    k3px, k3py = vx + k2vx * hh, vy + k2vy * hh
    k4vx, k4vy = acceleration(px + k3px * h, py + k3py * h, t0, t1, P)
    k4px, k4py = vx + k3vx * h, vy + k3vy * h
    s = h / 6.0
    return (px + (k1px + k2px * 2.0 + k3px * 2.0 + k4px) * s,
            py + (k1py + k2py * 2.0 + k3py * 2.0 + k4py) * s,
            vx + (k1vx + k2vx * 2.0 + k3vx * 2.0 + k4vx) * s,
            vy + (k1vy + k2vy * 2.0 + k3vy * 2.0 + k4vy) * s)


def outside(px, py, b):
    inside = (px >= b["x"][0]) & (px <= b["x"][1]) & (py >= b["y"][0]) & (py <= b["y"][1])
    return ~inside


def apply_walls(px, py, vx, vy, b):
    finite = np.isfinite(px) & np.isfinite(py) & np.isfinite(vx) & np.isfinite(vy)
    lo_x, hi_x, lo_y, hi_y = b["x"][0], b["x"][1], b["y"][0], b["y"][1]
    qx = np.where(px < lo_x, lo_x, np.where(px > hi_x, hi_x, px))
    wx = np.where(px < lo_x, np.maximum(vx, 0.0), np.where(px > hi_x, np.minimum(vx, 0.0), vx))
    qy = np.where(py < lo_y, lo_y, np.where(py > hi_y, hi_y, py))
    wy = np.where(py < lo_y, np.maximum(vy, 0.0), np.where(py > hi_y, np.minimum(vy, 0.0), vy))
    cx, cy = 0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y)
    return (np.where(finite, qx, cx), np.where(finite, qy, cy), np.where(finite, wx, 0.0), np.where(finite, wy, 0.0))


def reward_of(eps, P):
    if P.reward == "r1":
        r = -P.k[0] * eps
    elif P.reward == "r2":
        r = -P.k[1] * eps * eps
    else:
        r = P.k[2] / (1.0 + P.k[3] * eps)
    return r - P.k_distance * eps


def solve_tensions(px, py, fx, fy, P):
    """[e1 e2] t = f (2x2), zero where singular (cspr's previous_tensions)."""
    (e1x, e1y), (e2x, e2y) = cable_units(px, py, P)
    det = e1x * e2y - e2x * e1y
    ok = np.abs(det) >= 1e-12
    sd = np.where(ok, det, 1.0)
    return np.where(ok, (fx * e2y - e2x * fy) / sd, 0.0), np.where(ok, (e1x * fy - fx * e1y) / sd, 0.0)


def static_tensions(px, py, P):
    """Tensions holding the mass at rest at p; None where singular."""
    (e1x, e1y), (e2x, e2y) = cable_units(np.array([px]), np.array([py]), P)
    det = (e1x * e2y - e2x * e1y)[0]
    if abs(det) < 1e-12:
        return None
    fx, fy = -P.mass * P.gx, -P.mass * P.gy
    return ((fx * e2y[0] - e2x[0] * fy) / det, (e1x[0] * fy - fx * e1y[0]) / det)


def holdable(px, py, P, margin):
    t = static_tensions(px, py, P)
    return t is not None and all(ti >= 0.0 and ti <= (1.0 - margin) * P.t_hi for ti in t)


class Batch:
    """n environments' states, as cspr's EnvState: p, v, a (under the last tension), target, step."""

    def __init__(self, n):
        z = np.zeros(n)
        self.px, self.py, self.vx, self.vy, self.ax, self.ay, self.tx, self.ty = (z.copy() for _ in range(8))
        self.step = np.zeros(n, dtype=np.int64)

    def place(self, i, start, target, P):
        """cspr's rng::start_state: at rest at start (clamped onto the workspace box), a = g."""
        px, py, vx, vy = apply_walls(np.array([start[0]]), np.array([start[1]]), np.zeros(1), np.zeros(1), P.walls)
        self.px[i], self.py[i], self.vx[i], self.vy[i] = px[0], py[0], vx[0], vy[0]
        self.ax[i], self.ay[i] = P.gx, P.gy
        self.tx[i], self.ty[i] = target
        self.step[i] = 0

    def observation(self, P):
        """float32 [n, 8] (cspr's dynamics::observation, then the f32 cast of StepOutput)."""
        if P.observation == "paper":
            cols = [self.px, self.py, self.vx, self.vy, self.ax, self.ay, self.tx, self.ty]
        else:
            g = max(math.sqrt(P.gx * P.gx + P.gy * P.gy), 1e-12)
            s = P.obs_error_scale
            cols = [s * (self.tx - self.px), s * (self.ty - self.py), self.vx, self.vy, self.ax / g, self.ay / g,
                    self.tx, self.ty]
        return np.stack(cols, axis=1).astype(np.float32)


def tensions_from_actions(actions, P):
    """Sanitize (NaN -> 0, clamp to [-1, 1]) and map by eq. 10 (`absolute`). actions: [n, 2]."""
    a = np.asarray(actions, dtype=np.float32).astype(np.float64)
    invalid = np.isnan(a).any(axis=1)
    a = np.clip(np.where(np.isnan(a), 0.0, a), -1.0, 1.0)
    return P.t_scale * (a[:, 0] + 1.0), P.t_scale * (a[:, 1] + 1.0), invalid


SINGULAR_DET = 1e-12  # src/env/control.rs


def box_lsq_tensions(px, py, fx, fy, P):
    """src/env/control.rs box_lsq_tensions, vectorized: the exact min |t1 e1 + t2 e2 - f|^2 over
    0 <= t_i <= t_hi at positions (px, py) for the forces (fx, fy). The interior solution where it
    exists and lies in the box, else the best of the four edges (first strictly smaller residual
    wins, in cspr's order); non-finite results give 0. Returns (t1, t2)."""
    (e1x, e1y), (e2x, e2y) = cable_units(px, py, P)
    t_hi = P.t_hi

    def residual(t0, t1):
        rx = e1x * t0 + e2x * t1 - fx
        ry = e1y * t0 + e2y * t1 - fy
        return rx * rx + ry * ry

    def edge(ex_fixed, ey_fixed, t_fixed, ex_free, ey_free):
        n2 = ex_free * ex_free + ey_free * ey_free
        rx, ry = fx - ex_fixed * t_fixed, fy - ey_fixed * t_fixed
        ok = n2 > 0.0
        return np.where(ok, np.clip((ex_free * rx + ey_free * ry) / np.where(ok, n2, 1.0), 0.0, t_hi), 0.0)

    with np.errstate(all="ignore"):
        det = e1x * e2y - e2x * e1y
        scale = np.sqrt(e1x * e1x + e1y * e1y) * np.sqrt(e2x * e2x + e2y * e2y)
        ok = np.abs(det) > SINGULAR_DET * scale
        d = np.where(ok, det, 1.0)
        i0, i1 = (fx * e2y - e2x * fy) / d, (e1x * fy - fx * e1y) / d
        inside = ok & (i0 >= 0.0) & (i0 <= t_hi) & (i1 >= 0.0) & (i1 <= t_hi)
        best0, best1 = np.where(inside, i0, 0.0), np.where(inside, i1, 0.0)
        best_r = np.where(inside, residual(i0, i1), np.inf)
        z, h = np.zeros_like(fx), np.full_like(fx, t_hi)
        for c0, c1 in ((z, edge(e1x, e1y, z, e2x, e2y)), (h, edge(e1x, e1y, h, e2x, e2y)),
                       (edge(e2x, e2y, z, e1x, e1y), z), (edge(e2x, e2y, h, e1x, e1y), h)):
            r = residual(c0, c1)
            better = r < best_r
            best0, best1, best_r = np.where(better, c0, best0), np.where(better, c1, best1), np.where(better, r, best_r)
        finite = np.isfinite(best0) & np.isfinite(best1)
        return np.where(finite, best0, 0.0), np.where(finite, best1, 0.0)


SAFETENSORS_DTYPES = {"F32": "<f4", "F64": "<f8", "U32": "<u4", "U64": "<u8", "U8": "u1"}


def read_safetensors(path):
    """The tensors of a safetensors file cspr wrote (policies, checkpoints) and its metadata."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        a, b = v["data_offsets"]
        out[k] = np.frombuffer(data[a:b], dtype=SAFETENSORS_DTYPES[v["dtype"]]).reshape(v["shape"])
    return out, header.get("__metadata__", {})


def advance(s, t0, t1, P):
    """cspr's dynamics::advance on every env: integrate -> workspace -> reward -> end flags.
    Returns (reward f64, error f64, terminated bool, truncated bool)."""
    with np.errstate(all="ignore"):
        if P.k_rate != 0.0:
            tp0, tp1 = solve_tensions(s.px, s.py, (s.ax - P.gx) * P.mass, (s.ay - P.gy) * P.mass, P)
            rate = P.k_rate * (np.abs(t0 - tp0) + np.abs(t1 - tp1))
        else:
            rate = 0.0
        step = rk4_step if P.integrator == "rk4" else euler_step
        px, py, vx, vy = step(s.px, s.py, s.vx, s.vy, t0, t1, P)
        n = len(px)
        terminated = np.zeros(n, dtype=bool)
        if P.workspace == "walls":
            px, py, vx, vy = apply_walls(px, py, vx, vy, P.walls)
        elif P.workspace == "terminate":
            out = outside(px, py, P.walls)
            terminated = out
            qx, qy, wx, wy = apply_walls(px, py, vx, vy, P.walls)
            px, py, vx, vy = (np.where(out, qx, px), np.where(out, qy, py), np.where(out, wx, vx), np.where(out, wy, vy))
        else:  # free
            finite = np.isfinite(px) & np.isfinite(py) & np.isfinite(vx) & np.isfinite(vy)
            terminated = ~finite | outside(px, py, P.walls)
            px, py = np.where(finite, px, s.px), np.where(finite, py, s.py)
            vx, vy = np.where(finite, vx, s.vx), np.where(finite, vy, s.vy)
        s.px, s.py, s.vx, s.vy = px, py, vx, vy
        s.ax, s.ay = acceleration(px, py, t0, t1, P)
        s.step = s.step + 1
        dx, dy = s.tx - px, s.ty - py
        error = np.sqrt(dx * dx + dy * dy)
        r = reward_of(error, P) - rate
        r = np.where(terminated, r - P.terminate_penalty, r)
        truncated = ~terminated & (s.step >= P.episode_steps)
        return r, error, terminated, truncated


def load_sb3_peer():
    """scripts/sb3-peer.py as a module (its name has a hyphen): its gym env and SAC builder, for the
    tools that compare against it."""
    spec = importlib.util.spec_from_file_location("sb3_peer", REPO / "scripts" / "sb3-peer.py")
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    return peer
