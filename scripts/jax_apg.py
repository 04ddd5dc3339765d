"""cspr's APG update (train.algorithm = "apg" on the paper's robot) written in JAX, as a user would:
the physics in f64 (RK4, the walls, the `pd_residual` action with its speed fade, the reward with
the tension-rate penalty), the actor in f32, reverse mode through a `lax.scan` over the horizon,
`vmap` over the pairs, the gradient clip and Adam in one jit-compiled step.

Nothing is copied from cspr by hand: the robot, task, PD gains and protocol (pairs, horizon, lr and
its schedule, clip, Adam's betas, the actor's shape) come from the config as the binary resolves it
(`cspr config --print`, through scripts/cspr_env.py), and the pairs of update k from cspr's counter
RNG (train.seed, env i, episode k), as src/trainer/apg.rs draws them.

  python scripts/jax_apg.py --config configs/apg-pd.toml --check OUT_DIR [--check-updates 5]
      trains cspr for 1 and for N updates (every update logged) into OUT_DIR/first and OUT_DIR/updates-N. The 1-update
      policy's hidden layers are cspr's initial ones (a zero output layer gives them no
      gradient), so JAX starts from the same actor; the objective and gradient norm of every
      update, and the parameters after the last, are compared.
  python scripts/jax_apg.py --config configs/apg-pd.toml --time 10 --rounds 3 [--cspr-threads 2]
      updates per second of the jit-compiled step (compilation apart), interleaved with
      `cspr bench apg` on the same config and cores (the comparison of issue 30), JSON lines.

The CPU cores are the caller's: run both under the same `taskset`.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import cspr_env  # noqa: E402

import numpy as np  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

F32, F64 = jnp.float32, jnp.float64


class Task:
    """The resolved config's numbers the update needs (the paper's robot only, as cspr_env)."""

    def __init__(self, cfg):
        self.cfg = cfg
        P = cspr_env.Params(cfg)
        self.P = P
        t, a, tr, c = cfg["task"], cfg["apg"], cfg["train"], cfg["control"]
        if cfg["train"]["algorithm"] != "apg" or t["action"] != "pd_residual" or t["workspace"] != "walls":
            sys.exit("jax_apg.py implements APG with the pd_residual action inside walls (apg-pd.toml's task)")
        if t["reference"] != "point" or c["reference"] != "step" or a["tail_envs"] != 0 or a["grad_discount"] != 1.0:
            sys.exit("jax_apg.py: point targets, the step reference, no tail pairs, the exact gradient only")
        if P.reward not in ("r1", "r2", "r3") or t["observation"] != "relative":
            sys.exit("jax_apg.py: the relative observation only")
        self.kp = c["omega_n"] ** 2
        self.kd = 2.0 * c["zeta"] * c["omega_n"]
        self.residual_scale = t["residual_scale"]
        self.fade = t["residual_fade"]
        self.fade_speed = t["residual_fade_speed"]
        self.horizon = a["horizon"]
        self.terminal_steps = a["terminal_steps"]
        self.lr = a["lr"]
        self.clip = a["grad_clip"]
        self.b1, self.b2, self.eps = a["adam_beta1"], a["adam_beta2"], a["adam_eps"]
        self.hidden = list(a["actor_hidden"])
        self.activation = a["activation"]
        self.out_init_scale = a["actor_out_init_scale"]
        self.n = tr["num_envs"]
        self.seed = tr["seed"]
        self.total = tr["total_env_steps"]
        self.schedule = tr["lr_schedule"]
        self.final_fraction = tr["lr_final_fraction"]

    def lr_at(self, env_steps):
        """src/trainer/mod.rs lr_scale, times apg.lr."""
        if self.schedule == "constant":
            return self.lr
        progress = min(max(env_steps / max(self.total, 1), 0.0), 1.0)
        return self.lr * (1.0 - (1.0 - self.final_fraction) * progress)

    def starts(self, k):
        """The pairs of update k (rng::reset_state(train.seed, i, k)): p (walls applied), target."""
        P = self.P
        ps, ts = [], []
        for i in range(self.n):
            s, t = cspr_env.sample_pair(self.seed, i, k, P)
            ps.append(s)
            ts.append(t)
        b = cspr_env.Batch(self.n)
        for i in range(self.n):
            b.place(i, ps[i], ts[i], P)
        return np.stack([b.px, b.py], 1), np.stack([b.tx, b.ty], 1)


# cspr's kinks (docs/apg.md): a dual number takes the derivative of the branch its value takes, and a
# value exactly at a clamp's bound counts as inside; jnp.clip and jnp.maximum give half of it at a
# tie instead. Ties are exact at the first update (a zero output layer: every action is 0, and the
# PD's tension sits on a limit for some pairs), so they are written as cspr decides them.
def clamp(x, lo, hi):
    return jnp.where(x < lo, lo, jnp.where(x > hi, hi, x))


def cspr_abs(x):
    """|x| with derivative +1 at 0 (`Dual::abs`)."""
    return jnp.where(x < 0.0, -x, x)


def safe_norm(x):
    """|x| with derivative 0 at 0 (cspr's dual numbers; sqrt' is infinite there)."""
    s = jnp.sum(x * x, axis=-1)
    pos = s > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def make_update(task):
    P = task.P
    anchors = jnp.array(P.anchors, dtype=F64)
    g = jnp.array([P.gx, P.gy], dtype=F64)
    m, dt, t_hi, t_scale = P.mass, P.dt, P.t_hi, P.t_scale
    g_norm = max(math.sqrt(P.gx ** 2 + P.gy ** 2), 1e-12)
    walls = P.walls

    def units(p):
        d = anchors - p[None, :]
        ln = safe_norm(d)
        ok = ln > cspr_env.MIN_CABLE_LENGTH
        return jnp.where(ok[:, None], d / jnp.where(ok, ln, 1.0)[:, None], 0.0)  # [2 cables, 2]

    def accel(p, t):
        e = units(p)
        return (e[0] * t[0] + e[1] * t[1]) / m + g

    def box_lsq(e, f):
        """control.rs box_lsq_tensions: interior, then the four edges, first strictly smaller wins."""
        e1, e2 = e[0], e[1]

        def residual(t0, t1):
            r = e1 * t0 + e2 * t1 - f
            return jnp.dot(r, r)

        def edge(ef, tf, efree):
            n2 = jnp.dot(efree, efree)
            ok = n2 > 0.0
            r = f - ef * tf
            return jnp.where(ok, clamp(jnp.dot(efree, r) / jnp.where(ok, n2, 1.0), 0.0, t_hi), 0.0)

        det = e1[0] * e2[1] - e2[0] * e1[1]
        scale = safe_norm(e1) * safe_norm(e2)
        ok = jnp.abs(det) > cspr_env.SINGULAR_DET * scale
        d = jnp.where(ok, det, 1.0)
        i0, i1 = (f[0] * e2[1] - e2[0] * f[1]) / d, (e1[0] * f[1] - f[0] * e1[1]) / d
        inside = ok & (i0 >= 0.0) & (i0 <= t_hi) & (i1 >= 0.0) & (i1 <= t_hi)
        best0, best1 = jnp.where(inside, i0, 0.0), jnp.where(inside, i1, 0.0)
        best_r = jnp.where(inside, residual(i0, i1), jnp.inf)
        z, h = jnp.zeros((), F64), jnp.full((), t_hi, F64)
        for c0, c1 in ((z, edge(e1, z, e2)), (h, edge(e1, h, e2)), (edge(e2, z, e1), z), (edge(e2, h, e1), h)):
            r = residual(c0, c1)
            better = r < best_r
            best0, best1, best_r = jnp.where(better, c0, best0), jnp.where(better, c1, best1), jnp.where(better, r, best_r)
        fin = jnp.isfinite(best0) & jnp.isfinite(best1)
        return jnp.stack([jnp.where(fin, best0, 0.0), jnp.where(fin, best1, 0.0)])

    def solve_prev(p, f):
        e = units(p)
        e1, e2 = e[0], e[1]
        det = e1[0] * e2[1] - e2[0] * e1[1]
        ok = jnp.abs(det) >= 1e-12
        sd = jnp.where(ok, det, 1.0)
        return jnp.where(ok, jnp.stack([(f[0] * e2[1] - e2[0] * f[1]) / sd, (e1[0] * f[1] - f[0] * e1[1]) / sd]), 0.0)

    def rk4(p, v, t):
        hh = 0.5 * dt
        k1v, k1p = accel(p, t), v
        k2v, k2p = accel(p + k1p * hh, t), v + k1v * hh
        k3v, k3p = accel(p + k2p * hh, t), v + k2v * hh
        k4v, k4p = accel(p + k3p * dt, t), v + k3v * dt
        s = dt / 6.0
        return p + (k1p + k2p * 2.0 + k3p * 2.0 + k4p) * s, v + (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * s

    def euler(p, v, t):
        a = accel(p, t)
        return p + v * dt + a * (0.5 * dt * dt), v + a * dt

    integrate = rk4 if P.integrator == "rk4" else euler
    lo = jnp.array([walls["x"][0], walls["y"][0]], F64)
    hi = jnp.array([walls["x"][1], walls["y"][1]], F64)

    def apply_walls(p, v):
        q = jnp.where(p < lo, lo, jnp.where(p > hi, hi, p))
        w = jnp.where(p < lo, jnp.where(v < 0.0, 0.0, v), jnp.where(p > hi, jnp.where(v > 0.0, 0.0, v), v))
        return q, w

    def fade(x, scale):
        return x / (x + scale) if scale > 0.0 else 1.0

    def env_step(state, u, target):
        """action::step with pd_residual: the PD's tensions plus the faded residual, clipped."""
        p, v, a = state
        u = clamp(jnp.where(jnp.isnan(u), 0.0, u), -1.0, 1.0)
        a_d = (target - p) * task.kp + (-v) * task.kd
        base = box_lsq(units(p), (a_d - g) * m)
        k = fade(safe_norm(target - p), task.fade) * fade(safe_norm(v), task.fade_speed) * (task.residual_scale * t_scale)
        t = clamp(base + k * u, 0.0, t_hi)
        rate = P.k_rate * jnp.sum(cspr_abs(t - solve_prev(p, (a - g) * m))) if P.k_rate != 0.0 else 0.0
        p2, v2 = apply_walls(*integrate(p, v, t))
        a2 = accel(p2, t)
        eps = safe_norm(target - p2)
        return (p2, v2, a2), cspr_env.reward_of(eps, P) - rate, eps

    def observe(state, target):
        p, v, a = state
        s = P.obs_error_scale
        return jnp.concatenate([s * (target - p), v, a / g_norm, target]).astype(F32)

    act = jax.nn.relu if task.activation == "relu" else jnp.tanh

    def actor_mean(params, obs):
        h = obs
        for w, b in params[:-1]:
            h = act(h @ w + b)
        w, b = params[-1]
        return (h @ w + b)[..., :2]

    H = task.horizon
    weights = np.ones(H)
    weights[-1] += task.terminal_steps
    weights = jnp.array(weights, F64)
    total_weight = float(weights.sum()) * task.n

    def objective(params, p0, targets):
        def one(p, target):
            state = (p, jnp.zeros(2, F64), g)

            def body(s, w):
                u = jnp.tanh(actor_mean(params, observe(s, target)).astype(F64))
                s2, r, eps = env_step(s, u, target)
                return s2, (w * r, w * eps)

            _, (r, eps) = jax.lax.scan(body, state, weights)
            return jnp.sum(r), jnp.sum(eps)

        r, eps = jax.vmap(one)(p0, targets)
        return jnp.sum(r) / total_weight, jnp.sum(eps) / total_weight

    def update(params, opt, p0, targets, lr):
        (j, err), grad = jax.value_and_grad(objective, has_aux=True)(params, p0, targets)
        leaves = jax.tree_util.tree_leaves(grad)
        norm = jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(F64))) for x in leaves))
        scale = jnp.where((task.clip > 0.0) & (norm > task.clip), task.clip / norm, 1.0)
        step, m1, v1 = opt
        step = step + 1
        # Adam minimises: it gets the negated, clipped ascent direction (apg/mod.rs ApgLearner::update).
        gr = jax.tree_util.tree_map(lambda x: (-scale * x).astype(F32), grad)
        m1 = jax.tree_util.tree_map(lambda mm, x: task.b1 * mm + (1.0 - task.b1) * x, m1, gr)
        v1 = jax.tree_util.tree_map(lambda vv, x: task.b2 * vv + (1.0 - task.b2) * x * x, v1, gr)
        t = step.astype(F64)
        step_size = (lr / (1.0 - task.b1 ** t)).astype(F32)
        inv_bc2 = (1.0 / jnp.sqrt(1.0 - task.b2 ** t)).astype(F32)
        params = jax.tree_util.tree_map(lambda p, mm, vv: p - step_size * mm / (jnp.sqrt(vv) * inv_bc2 + task.eps), params, m1, v1)
        return params, (step, m1, v1), j, err, norm

    return jax.jit(update), objective


def init_params(task, obs_dim=8, act_dim=2, seed=0):
    """PyTorch-like uniform init (cspr's own draws differ: --check starts from cspr's actor)."""
    rng = np.random.default_rng(seed)
    sizes = [obs_dim] + task.hidden + [2 * act_dim]
    params = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        bound = (task.out_init_scale if i == len(sizes) - 2 else 1.0) / math.sqrt(a)
        params.append((jnp.array(rng.uniform(-bound, bound, (a, b)), F32), jnp.array(rng.uniform(-bound, bound, (b,)), F32)))
    return params


def params_from_policy(path):
    """A cspr policy file (PyTorch layout) as [(W [in, out], b)], the head as [mean | log_std]."""
    t, _ = cspr_env.read_safetensors(path)
    layers = []
    i = 0
    while f"actor.fc{i}.weight" in t:
        layers.append((jnp.array(t[f"actor.fc{i}.weight"].T, F32), jnp.array(t[f"actor.fc{i}.bias"], F32)))
        i += 1
    w = np.concatenate([t["actor.mean.weight"], t["actor.log_std.weight"]], 0).T
    b = np.concatenate([t["actor.mean.bias"], t["actor.log_std.bias"]])
    layers.append((jnp.array(w, F32), jnp.array(b, F32)))
    return layers


def zeros_like(params):
    return jax.tree_util.tree_map(jnp.zeros_like, params)


def cspr_train(a, out, updates, per):
    """`cspr train` of `updates` updates into `out`, every update logged, no selection."""
    cmd = [cspr_env.cspr_bin(), "train", "--config", a.config, "--out", out, "--threads", "1",
           "--set", f"train.total_env_steps={updates * per}", "--set", f"train.log_interval={per}",
           "--set", f"train.eval_interval={updates * per}", "--set", "train.select_best=false", "--set", "train.max_wall_s=0"]
    for s in a.set:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)}: exit {r.returncode}: {r.stderr.strip()}")


def check(task, a, update):
    """cspr trains 1 and `--check-updates` updates; JAX starts from cspr's initial actor (the 1-update
    policy's hidden layers, which a zero output layer leaves as drawn, and a zero head), runs as
    many updates on the same pairs, and compares the objective and gradient norm of every update
    and the parameters after the last."""
    if task.out_init_scale != 0.0:
        sys.exit("--check needs apg.actor_out_init_scale = 0 (the first update then leaves the hidden layers as drawn)")
    per = task.n * task.horizon
    u1, un = os.path.join(a.check, "first"), os.path.join(a.check, f"updates-{a.check_updates}")
    cspr_train(a, u1, 1, per)
    cspr_train(a, un, a.check_updates, per)
    first = params_from_policy(os.path.join(u1, "policy.safetensors"))
    final = params_from_policy(os.path.join(un, "policy.safetensors"))
    rows = list(__import__("csv").DictReader(open(os.path.join(un, "metrics.csv"))))
    params = first[:-1] + [(jnp.zeros_like(first[-1][0]), jnp.zeros_like(first[-1][1]))]
    opt = (jnp.zeros((), jnp.int32), zeros_like(params), zeros_like(params))
    for k, r in enumerate(rows):
        p0, tg = task.starts(k)
        params, opt, j, err, norm = update(params, opt, jnp.array(p0), jnp.array(tg), task.lr_at(k * per))
        cj, cn = -float(r["actor_loss"]), float(r["grad_norm"])
        print(json.dumps({"check": "update", "update": k + 1, "objective_jax": float(j), "objective_cspr": cj,
                          "objective_rel_diff": abs(float(j) - cj) / abs(cj), "grad_norm_jax": float(norm),
                          "grad_norm_cspr": cn, "grad_norm_rel_diff": abs(float(norm) - cn) / cn}), flush=True)
    diff = max(float(jnp.max(jnp.abs(x - y))) for (wa, ba), (wb, bb) in zip(params, final) for x, y in ((wa, wb), (ba, bb)))
    print(json.dumps({"check": "params", "updates": len(rows), "params_max_abs_diff": diff, "lr": task.lr,
                      "head_max_abs": float(jnp.max(jnp.abs(final[-1][0])))}), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(cspr_env.REPO / "configs" / "apg-pd.toml"))
    ap.add_argument("--set", action="append", default=[], help="a cspr --set override (repeatable)")
    ap.add_argument("--check", metavar="OUT_DIR", help="train cspr into OUT_DIR/u1 and OUT_DIR/uN and compare (see the top)")
    ap.add_argument("--check-updates", type=int, default=5)
    ap.add_argument("--time", type=int, default=0, metavar="N", help="timed updates per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cspr-threads", default="2", help="threads of the interleaved `cspr bench apg` rows")
    ap.add_argument("--cspr-actor", default="native", help="`cspr bench apg --actor` of the interleaved rows")
    ap.add_argument("--no-cspr", action="store_true", help="time JAX alone")
    a = ap.parse_args()
    cfg = cspr_env.load_config(a.config, a.set)
    task = Task(cfg)
    global update
    update, _ = make_update(task)
    if a.check:
        check(task, a, update)
    if a.time:
        params = init_params(task)
        opt = (jnp.zeros((), jnp.int32), zeros_like(params), zeros_like(params))
        p0, tg = (jnp.array(x) for x in task.starts(0))
        t0 = time.perf_counter()
        params, opt, j, err, norm = update(params, opt, p0, tg, task.lr)
        jax.block_until_ready(params)
        compile_s = time.perf_counter() - t0
        print(json.dumps({"bench": "jax_apg", "config": a.config, "compile_and_first_s": compile_s, "jax": jax.__version__,
                          "devices": str(jax.devices()), "envs": task.n, "horizon": task.horizon, "hidden": task.hidden}), flush=True)
        for rnd in range(a.rounds):
            starts = [tuple(jnp.array(x) for x in task.starts(k)) for k in range(1, a.time + 1)]
            c0, t0 = time.process_time(), time.perf_counter()
            for p0, tg in starts:
                params, opt, j, err, norm = update(params, opt, p0, tg, task.lr)
            jax.block_until_ready(params)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            print(json.dumps({"bench": "jax_apg", "round": rnd, "updates": a.time, "updates_per_s": a.time / wall, "s_per_update": wall / a.time,
                              "cpu_share": cpu / wall, "objective": float(j)}), flush=True)
            if not a.no_cspr:
                cmd = [cspr_env.cspr_bin(), "bench", "apg", "--config", a.config, "--threads", a.cspr_threads, "--updates", str(a.time),
                       "--derivatives", "exact", "--actor", a.cspr_actor, "--states", "10", "--json"]
                for s in a.set:
                    cmd += ["--set", s]
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    sys.exit(f"{' '.join(cmd)}: exit {r.returncode}: {r.stderr.strip()}")
                for line in r.stdout.splitlines():
                    row = json.loads(line)
                    if row.get("bench") == "apg_update":
                        row["round"] = rnd
                        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
