#!/usr/bin/env python3
"""Stable-Baselines3 SAC on exactly cspr's environment, scored by `cspr eval` itself.

A peer harness: it trains SB3's SAC (PyTorch, CPU, one thread by default) on the environment a cspr
config (`configs/paper-*.toml`) describes, stepped by scripts/cspr_env.py (cspr's CPU reference,
src/env/dynamics.rs, action.rs, cpu.rs, rng.rs, in numpy f64 operation for operation), exports the
trained actor as a cspr policy (`policy.safetensors`: the tensor names and metadata of
src/sac/export.rs and src/policy.rs) and has `cspr eval --policy` score it on cspr's evaluation
pairs, so that a cspr run and an SB3 run with the same config and seed are compared run for run by
the same evaluator. The config is the one cspr resolves (`cspr config --print`); the binary is
$CSPR_BIN, else target/release/cspr.

Usage
    python3 scripts/sb3-peer.py --config configs/paper-free-r1.toml --seed 1 --steps 200000 \
        --out runs/sb3/free-r1-seed-1
    python3 scripts/sb3-peer.py --config configs/paper-free-r1.toml --eval-only runs/sb3/free-r1-seed-1/model.zip \
        --out runs/sb3/free-r1-seed-1/eval-again
    python3 scripts/sb3-peer.py --config configs/paper-free-r1.toml --parity-check /tmp/cspr-run/cspr --out /tmp/parity
Requirements: scripts/sb3-peer-requirements.txt (stable-baselines3, torch, gymnasium, numpy).
--set KEY=VALUE overrides a config field as `cspr --set` does (the value is parsed as TOML).

Outputs (in --out)
    config.toml         the config as cspr resolves it (`cspr config --print` with the overrides, --seed, --steps)
    run.json            {"group": "sb3-" + the config's name, "seed", "provenance"}: `cspr report` draws SB3's
                        runs beside cspr's (configs/report/sb3.toml)
    metrics.csv         one row per train.log_interval env steps, cspr's metrics.csv columns where SB3 has them
                        (env_steps, updates, wall_s, reward_mean = mean reward per env step over the
                        interval, episode_return, train_error, losses, alpha, last evaluation); the last row
                        (total steps) is written after the final evaluation and carries it, as cspr's does
                        (runs made before 2026-12-22 repeat the previous evaluation there)
    episodes.csv        one row per finished training episode: env_steps at its end, length, return,
                        reward_mean (return / length), mean training error, terminated, start, target
    evals.csv           the evaluations every train.eval_interval env steps and at the end
    model.zip           the SB3 model (SAC.save)
    policy.safetensors  the trained actor in cspr's policy format (`cspr eval --policy`, `cspr rollout --policy`)
    eval.json           `cspr eval --policy policy.safetensors --backend cpu --out` of the final actor, plus the
                        peer's counts and timings (env_steps, updates, wall_s, versions)
    eval_steps.csv, eval_episodes.csv   written by that `cspr eval` (mean error at every step; one row per pair)

What is the same as cspr (checked: see --parity-check)
  * Physics: cspr's f64 functions, same operation order: e_i = (a_i - p)/|a_i - p| (zero below 1e-9 m),
    p'' = (t1 e1 + t2 e2)/m + g, RK4 (tension held over the step) or the paper's Euler, walls /
    terminate / free workspace handling, acceleration observed under the tension just applied (g at
    a reset). Rewards r1/r2/r3 with k1..k4, k_distance, k_rate and terminate_penalty from the TOML.
  * Action: `task.action = "absolute"` (eq. 10): a clamped to [-1, 1] (NaN -> 0), t = t_hi/2 (a + 1),
    t_hi = 2 t_max (`tension_mapping = "paper"`) or t_max (`"half"`). Actions reach the env as float32,
    as cspr's do.
  * Observation: float32 of [p, v, a, p_d] (`observation = "paper"`), or cspr's `relative` layout
    [s (p_d - p), v, a/|g|, p_d] with s = obs_error_scale.
  * Reset: cspr's counter-based RNG (PCG hash of seed, env 0, episode, draw), so training episode k
    of SB3 with --seed S starts and aims where cspr's episode k with seed S does; starts outside the
    workspace box are clamped onto it; at rest; a = g.
  * Episode end: terminated (workspace free/terminate: leaving the box or a non-finite state; the last
    finite state is kept) is a terminal transition, no bootstrap; the time limit (train.episode_steps,
    else task.episode_steps) is a truncation: SB3 gets truncated=True and, through its
    TimeLimit.truncated info and handle_timeout_termination, bootstraps from the real last observation.
  * Rewards are float32 in the replay buffer in both.
  * Evaluation: `cspr eval --policy` of the exported actor (SB3's deterministic action tanh(mu) is cspr's
    tanh(mean): the same layers, [out, in] weights), on the CPU reference backend, periodically every
    train.eval_interval env steps and at the end: cspr's own metrics, no copy of them here.
  * SAC hyperparameters from [sac]/[train]: lr (per network: actor, critics, log-alpha), Adam betas/eps,
    batch_size, buffer_size, tau, gamma, learning_starts (uniform random actions before it), one
    gradient step per env step (train_freq=1, gradient_steps=1; num_envs and updates_per_iter must be 1),
    net_arch pi = sac.actor_hidden, qf = sac.critic_hidden (two critics), activation, ent_coef
    'auto_<alpha_init>' (or fixed alpha_init), target entropy sac.target_entropy or -dim(A) = -2,
    target_update_interval, log-std clamp [log_std_min, log_std_max], lr_schedule constant/linear,
    actor_out_init_scale. The first update comes, as in cspr, at the first env step where
    env_steps >= learning_starts and the buffer holds batch_size transitions (step 256 for the paper
    configs: 199,745 updates in 200k steps, the count cspr reports).

What differs (cannot be expressed in SB3, or not worth it)
  * SB3's order inside an update: temperature step first, then critics, then actor; cspr (after
    stable-baselines v2): critics, actor, temperature. Both use the temperature from before the update in
    the critic target and the actor loss, and the actor loss against the critics just updated, so the
    difference is the order of the steps only, not what they compute. Checked: scripts/sb3-update-parity.py
    runs SB3's own SAC.train on given batches and noise and tests/sac_learner.rs
    (updates_match_stable_baselines3) replays them through cspr's learner from SB3's networks: the
    same losses and networks after five updates, to f32 rounding once SB3's 1e-6 below is set to 0.
  * SB3's tanh log-det is log(1 - tanh(u)^2 + 1e-6); cspr uses the exact 2 (log 2 - u - softplus(-2u)).
    The 1e-6 shifts log pi by about 1e-6 / (1 - tanh(u)^2) per dimension (a few 1e-6 where |u| ~ 1)
    and changes its gradient by more than 10% only where |u| > 6.5; scripts/squash-stats.py measures how
    often trained policies go there.
  * Random streams (network init, exploration noise, replay sampling, warm-up actions) are SB3's/PyTorch's;
    only the episode starts/targets are cspr's. Runs are comparable in distribution, not bit for bit.
  * When learning_starts >= batch_size, SB3 makes its first update one env step later than cspr
    (SB3 trains when num_timesteps > learning_starts, cspr when env_steps >= learning_starts): one
    update fewer in the run. Not the case for the paper configs (100 < 256).
  * Not supported (the script refuses): task.action other than "absolute" (residual / PD actions),
    train.num_envs != 1, train.updates_per_iter != 1, sac.actor_delay_updates != 0, train.select_best,
    train.stop_final_error, train.max_wall_s. Ignored (no meaning here): sac.cpu_chunk_rows, matmul,
    generic_kernels, train.threads (use --threads), backend/device, checkpoints (only model.zip at the end).
  * The env's gymnasium `reset(seed=...)` argument is ignored: the pair sequence is fixed by train.seed.

Checks (--parity-check CSPR; results on paper-free-r1 and paper-r3, cspr release binary)
  * `cspr rollout --backend cpu --actions` (400 steps each: random and smooth actions, RK4 and Euler, r1/r2/r3
    with k_rate and k_distance, the relative observation, free fall to termination, walls, one cable):
    every row identical to ours as cspr prints it (positions etc. from its f32 observation, 9 decimals).
  * `cspr train` with 600 random-action steps (no update), short training episodes, checkpointed: every
    replay row (obs, action, reward, next_obs, terminated) equal to our env's, through 2 truncations /
    14 terminations and the auto-resets, and the final f64 state bitwise equal (deviation 0).
  * `cspr eval --controller pd` on its seeded set and on our pairs (--pairs): identical reports, so the
    100 evaluation pairs are cspr's.
  * The export: a 2000-step SB3 run (paper-r3, [32, 32] networks) scored by `cspr eval --policy` on its
    policy.safetensors gives the final error SB3's own actor gets in the numpy evaluator this script had
    before (to 7e-11 relative; mean error 2e-10); the file writer reproduces a cspr-written policy byte
    for byte.

Timing: torch.set_num_threads(--threads, default 1); OMP/MKL/OpenBLAS threads are set to the same
count before torch is imported. The numpy env step costs about 0.2 ms (about 40 s per 200k steps,
some 2 % of a run); an evaluation is one `cspr eval` call.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import time


def _early_threads():
    n = "1"
    for i, a in enumerate(sys.argv):
        if a == "--threads" and i + 1 < len(sys.argv):
            n = sys.argv[i + 1]
        elif a.startswith("--threads="):
            n = a.split("=", 1)[1]
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(k, n)


_early_threads()

import numpy as np  # noqa: E402

try:
    import tomllib
except ModuleNotFoundError:  # python < 3.11
    import tomli as tomllib

from cspr_env import (  # noqa: E402  (cspr's config, RNG and physics)
    load_config, resolved_config_text, cspr_bin, eval_pairs, sample_pair, Params, Batch,
    tensions_from_actions, advance, read_safetensors)


def check_supported(cfg, training):
    t, s, tr = cfg["task"], cfg["sac"], cfg["train"]
    bad = []
    if t["action"] != "absolute":
        bad.append(f"task.action = {t['action']!r} (only 'absolute' is implemented here)")
    if t["observation"] not in ("paper", "relative"):
        bad.append(f"task.observation = {t['observation']!r}")
    if t["workspace"] not in ("walls", "terminate", "free"):
        bad.append(f"task.workspace = {t['workspace']!r}")
    if t["integrator"] not in ("rk4", "euler"):
        bad.append(f"task.integrator = {t['integrator']!r}")
    if t["reward"] not in ("r1", "r2", "r3"):
        bad.append(f"task.reward = {t['reward']!r}")
    if cfg["robot"]["tension_mapping"] not in ("paper", "half"):
        bad.append(f"robot.tension_mapping = {cfg['robot']['tension_mapping']!r}")
    if training:
        if tr["num_envs"] != 1:
            bad.append(f"train.num_envs = {tr['num_envs']} (SB3 peer: one environment)")
        if tr["updates_per_iter"] != 1:
            bad.append(f"train.updates_per_iter = {tr['updates_per_iter']} (SB3 peer: gradient_steps = 1)")
        if s["actor_delay_updates"] != 0:
            bad.append("sac.actor_delay_updates != 0 (no SB3 counterpart)")
        if tr["select_best"]:
            bad.append("train.select_best (not implemented here)")
        if tr["stop_final_error"] > 0 or tr["max_wall_s"] > 0:
            bad.append("train.stop_final_error / train.max_wall_s (not implemented here)")
        if tr["lr_schedule"] not in ("constant", "linear"):
            bad.append(f"train.lr_schedule = {tr['lr_schedule']!r}")
        if s["activation"] not in ("relu", "tanh"):
            bad.append(f"sac.activation = {s['activation']!r}")
    if bad:
        sys.exit("sb3-peer: unsupported config: " + "; ".join(bad))


# --------------------------------------------------------------------------------------------
# The gymnasium env for SB3 (one cspr environment, env id 0, cspr's reset stream).
# --------------------------------------------------------------------------------------------


def make_gym_env(cfg, seed):
    import gymnasium as gym
    from gymnasium import spaces

    class CsprEnv(gym.Env):
        metadata = {"render_modes": []}

        def __init__(self):
            super().__init__()
            ep = cfg["train"]["episode_steps"]
            self.P = Params(cfg, episode_steps=ep if ep > 0 else None)
            self.seed_ = int(seed)
            self.episode = -1
            self.s = Batch(1)
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float32)
            self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
            self.start = self.target = None

        def reset(self, *, seed=None, options=None):
            # `seed` is ignored on purpose: the pair sequence is cspr's for train.seed.
            super().reset(seed=None)
            self.episode += 1
            self.start, self.target = sample_pair(self.seed_, 0, self.episode, self.P)
            self.s.place(0, self.start, self.target, self.P)
            return self.s.observation(self.P)[0], {"episode_index": self.episode}

        def step(self, action):
            t0, t1, invalid = tensions_from_actions(np.reshape(action, (1, 2)), self.P)
            r, err, term, trunc = advance(self.s, t0, t1, self.P)
            obs = self.s.observation(self.P)[0]
            info = {"error": float(np.float32(err[0])), "invalid_action": bool(invalid[0])}
            return obs, float(np.float32(r[0])), bool(term[0]), bool(trunc[0]), info

    return CsprEnv()


# --------------------------------------------------------------------------------------------
# The trained actor as a cspr policy, scored by `cspr eval --policy`.
# --------------------------------------------------------------------------------------------


def rust_f64(x):
    """A float as Rust's `{:?}` writes it (cspr's metadata values): shortest digits, exponent
    without '+' or leading zeros."""
    s = repr(float(x))
    if "e" in s:
        m, ex = s.split("e")
        return f"{m}e{int(ex)}"
    return s


def policy_metadata(cfg, cfg_text):
    """src/policy.rs `metadata(cfg)` for the resolved config (`cspr config --print`'s TOML and its
    parse) plus src/sac/export.rs's reserved `cspr.*` keys: what cspr writes beside an actor."""
    r, t, s, c = cfg["robot"], cfg["task"], cfg["sac"], cfg["control"]
    arr = lambda v: f"[{rust_f64(v[0])}, {rust_f64(v[1])}]"  # noqa: E731
    box = t["free_box"] if t["workspace"] == "free" else t["walls"]
    t_hi = 2.0 * float(r["t_max"]) if r["tension_mapping"] == "paper" else float(r["t_max"])
    wn, z = float(c["omega_n"]), float(c["zeta"])
    return {
        "format": "cspr-policy-v2", "robot": "planar_point_mass_2_cables",
        "obs_dim": "8", "act_dim": "2",
        "observation": t["observation"], "obs_error_scale": rust_f64(t["obs_error_scale"]),
        "action": t["action"], "tension_mapping": r["tension_mapping"],
        "t_max": rust_f64(r["t_max"]), "t_hi": rust_f64(t_hi),
        "residual_scale": rust_f64(t["residual_scale"]), "residual_fade": rust_f64(t["residual_fade"]),
        "residual_fade_speed": rust_f64(t["residual_fade_speed"]),
        "pd_kp": rust_f64(wn * wn), "pd_kd": rust_f64(2.0 * z * wn),
        "anchor1": arr(r["anchors"][0]), "anchor2": arr(r["anchors"][1]), "mass": rust_f64(r["mass"]),
        "gravity": arr(r["gravity"]), "dt": rust_f64(t["dt"]), "integrator": t["integrator"],
        "workspace": t["workspace"], "workspace_box": f"[{arr(box['x'])}, {arr(box['y'])}]",
        "episode_steps": str(int(t["episode_steps"])), "activation": s["activation"],
        "actor_hidden": "[" + ", ".join(str(int(h)) for h in s["actor_hidden"]) + "]",
        "log_std_bounds": f"[{rust_f64(s['log_std_min'])}, {rust_f64(s['log_std_max'])}]",
        "config": cfg_text,
        "cspr.format": "cspr-sac-actor-v1", "cspr.actor.activation": s["activation"],
        "cspr.actor.log_std_min": rust_f64(s["log_std_min"]), "cspr.actor.log_std_max": rust_f64(s["log_std_max"]),
    }


def write_policy(path, tensors, metadata):
    """A safetensors file as cspr writes it (src/io/tensorfile.rs canonical_header): f32 tensors in
    name order, the JSON header with sorted keys, padded with spaces to a multiple of 8 bytes."""
    header, blobs, off = {"__metadata__": dict(sorted(metadata.items()))}, [], 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name], dtype="<f4")
        b = a.tobytes()
        header[name] = {"data_offsets": [off, off + len(b)], "dtype": "F32", "shape": list(a.shape)}
        blobs.append(b)
        off += len(b)
    text = json.dumps(header, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(len(text).to_bytes(8, "little") + text + b"".join(blobs))
    os.replace(tmp, path)


def sb3_actor_tensors(model):
    """SB3's SAC actor (latent_pi: Linear/activation pairs, then mu and log_std) under cspr's names
    (src/sac/export.rs): actor.fc{i}.*, actor.mean.*, actor.log_std.*; PyTorch's [out, in] weights are
    cspr's layout already."""
    import torch as th

    actor = model.actor
    out = {}
    linears = [m for m in actor.latent_pi if isinstance(m, th.nn.Linear)]
    for i, m in enumerate(linears):
        out[f"actor.fc{i}.weight"] = m.weight.detach().cpu().numpy()
        out[f"actor.fc{i}.bias"] = m.bias.detach().cpu().numpy()
    for name, m in (("mean", actor.mu), ("log_std", actor.log_std)):
        out[f"actor.{name}.weight"] = m.weight.detach().cpu().numpy()
        out[f"actor.{name}.bias"] = m.bias.detach().cpu().numpy()
    return out


def export_policy(model, cfg, cfg_text, path):
    write_policy(path, sb3_actor_tensors(model), policy_metadata(cfg, cfg_text))


def cspr_eval(policy, eval_steps=None, out=None):
    """`cspr eval --policy POLICY --backend cpu --json [--out OUT]`: cspr's report (eval.json's layout).
    The pairs, episodes and metrics are the config's in the policy (eval.episodes pairs of eval.seed)."""
    cmd = [cspr_bin(), "eval", "--policy", str(policy), "--backend", "cpu", "--json"]
    if eval_steps:
        cmd += ["--set", f"task.episode_steps={int(eval_steps)}"]
    if out:
        cmd += ["--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"sb3-peer: {' '.join(cmd)}: exit {r.returncode}: {r.stderr.strip()}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def format_report(r):
    a = r["all"]
    return (f"final error {a['final_error'] * 1e3:.2f} mm (median {a['final_error_median'] * 1e3:.2f}), "
            f"mean error {a['mean_error'] * 1e3:.2f} mm, success {a['success_rate'] * 100:.0f}%, "
            f"{a['terminated_fraction'] * 100:.0f}% of episodes left the workspace")


# --------------------------------------------------------------------------------------------
# Training.
# --------------------------------------------------------------------------------------------


def lr_scale(cfg, env_steps):
    tr = cfg["train"]
    if tr["lr_schedule"] == "constant":
        return 1.0
    progress = min(max(env_steps / max(tr["total_env_steps"], 1), 0.0), 1.0)
    return 1.0 - (1.0 - tr["lr_final_fraction"]) * progress


def build_model(cfg, env, seed, device):
    import torch as th
    import stable_baselines3.sac.policies as sac_policies
    from stable_baselines3 import SAC

    sc, tr = cfg["sac"], cfg["train"]
    sac_policies.LOG_STD_MIN = float(sc["log_std_min"])  # read at call time by SB3's Actor
    sac_policies.LOG_STD_MAX = float(sc["log_std_max"])
    betas = (float(sc["adam_beta1"]), float(sc["adam_beta2"]))
    eps = float(sc["adam_eps"])

    class CsprSAC(SAC):
        def _setup_model(self):
            super()._setup_model()
            if getattr(self, "ent_coef_optimizer", None) is not None:
                self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=float(sc["lr_alpha"]), betas=betas, eps=eps)

        def _update_learning_rate(self, optimizers):
            k = lr_scale(cfg, self.num_timesteps)
            pairs = [(self.actor.optimizer, sc["lr_actor"]), (self.critic.optimizer, sc["lr_critic"])]
            if getattr(self, "ent_coef_optimizer", None) is not None:
                pairs.append((self.ent_coef_optimizer, sc["lr_alpha"]))
            for opt, lr in pairs:
                for g in opt.param_groups:
                    g["lr"] = float(lr) * k
            self.logger.record("train/learning_rate", float(sc["lr_actor"]) * k)

        def train(self, gradient_steps, batch_size=64):
            # cspr updates once env_steps >= learning_starts AND the buffer holds a batch.
            if self.replay_buffer.size() < batch_size:
                return
            super().train(gradient_steps, batch_size)

    if int(sc["n_step"]) != 1:
        sys.exit(f"sac.n_step = {sc['n_step']}: this peer trains SB3's one-step SAC only")
    act = {"relu": th.nn.ReLU, "tanh": th.nn.Tanh}[sc["activation"]]
    ent_coef = f"auto_{float(sc['alpha_init'])}" if sc["auto_alpha"] else float(sc["alpha_init"])
    target_entropy = float(sc["target_entropy"]) if sc.get("target_entropy") is not None else -2.0
    model = CsprSAC(
        "MlpPolicy", env,
        learning_rate=float(sc["lr_actor"]),
        buffer_size=int(tr["buffer_size"]),
        learning_starts=int(tr["learning_starts"]),
        batch_size=int(tr["batch_size"]),
        tau=float(sc["tau"]),
        gamma=float(sc["gamma"]),
        train_freq=(1, "step"),
        gradient_steps=1,
        ent_coef=ent_coef,
        target_update_interval=int(sc["target_update_interval"]),
        target_entropy=target_entropy,
        use_sde=False,
        policy_kwargs=dict(net_arch=dict(pi=list(sc["actor_hidden"]), qf=list(sc["critic_hidden"])),
                           activation_fn=act, n_critics=2,
                           optimizer_kwargs=dict(betas=betas, eps=eps)),
        seed=int(seed),
        device=device,
        verbose=0,
    )
    scale = float(sc["actor_out_init_scale"])
    if scale != 1.0:
        with th.no_grad():
            for layer in (model.actor.mu, model.actor.log_std):
                layer.weight.mul_(scale)
                layer.bias.mul_(scale)
    return model


METRICS_COLS = ["env_steps", "updates", "wall_s", "env_steps_per_s", "updates_per_s", "reward_mean", "episode_return",
                "train_error", "critic_loss", "actor_loss", "alpha", "ent_coef_loss", "eval_mean_error",
                "eval_final_error", "eval_success", "eval_holdable_final_error", "eval_holdable_success",
                "invalid_actions", "time_eval_s"]


def fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def utc_now():
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def run_info(config_path, seed, cfg, threads, started, ended=None, done=None):
    """run.json as cspr writes it (COORD.md's contract), so that `cspr report` groups SB3's runs apart
    from cspr's (group "sb3-" + the config's name) and says what made them. cspr_version is the
    binary that resolved the config and scores the policy; the learner is SB3's (PyTorch, f32)."""
    ver = subprocess.run([cspr_bin(), "--version"], capture_output=True, text=True).stdout.strip()
    ver = ver.split()[-1] if ver else None  # "cspr 0.1.0" -> "0.1.0"
    planned = int(cfg["train"]["total_env_steps"])
    return {
        "group": "sb3-" + os.path.splitext(os.path.basename(config_path))[0], "seed": seed,
        "provenance": {
            "source": "recorded", "cspr_version": ver, "git_commit": None, "git_dirty": None,
            "cpu_model": cpu_model(), "cpu_features": None,
            "matmul_requested": cfg["sac"]["matmul"], "matmul_ran": "f32", "threads": threads,
            "env_backend": "cpu", "adapter": None, "learner_device": "cpu",
            "command_line": [sys.executable] + sys.argv, "started_utc": started, "ended_utc": ended,
            "planned_env_steps": planned, "done_env_steps": done,
            "stopped_by": "steps" if done is not None and done >= planned else None,
        },
    }


def train(args, cfg):
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    th.set_num_threads(args.threads)
    try:
        th.set_num_interop_threads(args.threads)
    except RuntimeError:
        pass
    out = args.out
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.toml"), "w") as f:
        f.write(args.config_text)
    seed = int(cfg["train"]["seed"])
    started = utc_now()
    with open(os.path.join(out, "run.json"), "w") as f:
        json.dump(run_info(args.config, seed, cfg, args.threads, started), f, indent=2)
    policy = os.path.join(out, "policy.safetensors")
    total = int(cfg["train"]["total_env_steps"])
    env = make_gym_env(cfg, seed)
    model = build_model(cfg, env, seed, "cpu")
    tr = cfg["train"]
    log_interval = int(tr["log_interval"]) or total
    eval_interval = int(args.eval_interval if args.eval_interval is not None else tr["eval_interval"])

    class Log(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t0 = time.perf_counter()
            self.iv = dict(reward=0.0, error=0.0, steps=0, ret=0.0, eps=0, invalid=0)
            self.ep = dict(ret=0.0, err=0.0, n=0)
            self.pending = []  # rows waiting for the update of their step
            self.next_log = log_interval
            self.next_eval = eval_interval if eval_interval > 0 else None
            self.last_log = (0.0, 0, 0)
            self.last_eval = None
            self.eval_time = 0.0
            self.eval_cpu = 0.0
            self.mf = open(os.path.join(out, "metrics.csv"), "w")
            self.mf.write(",".join(METRICS_COLS) + "\n")
            self.ef = open(os.path.join(out, "episodes.csv"), "w")
            self.ef.write("episode,env_steps,length,return,reward_mean,train_error,terminated,start_x,start_y,target_x,target_y\n")
            self.vf = open(os.path.join(out, "evals.csv"), "w")
            self.vf.write("env_steps,updates,wall_s,mean_error,final_error,final_error_median,success,"
                          "holdable_final_error,holdable_success,terminated_fraction,eval_s\n")
            self.first = None
            self.final_row = None

        def _on_step(self):
            info = self.locals["infos"][0]
            r = float(self.locals["rewards"][0])  # float32 from the VecEnv, as cspr's
            e = float(info["error"])
            done = bool(self.locals["dones"][0])
            self.iv["reward"] += r
            self.iv["error"] += e
            self.iv["steps"] += 1
            self.iv["invalid"] += int(info.get("invalid_action", False))
            self.ep["ret"] += r
            self.ep["err"] += e
            self.ep["n"] += 1
            n = self.num_timesteps
            if self.first is None:
                self.first = (env.start, env.target)
            if done:
                term = not info.get("TimeLimit.truncated", False)
                self.iv["ret"] += self.ep["ret"]
                self.iv["eps"] += 1
                # the env has reset already: its episode counter is one ahead of the finished episode
                st, tg = sample_pair(seed, 0, env.episode - 1, env.P)
                self.ef.write(f"{env.episode - 1},{n},{self.ep['n']},{self.ep['ret']!r},{self.ep['ret'] / self.ep['n']!r},"
                              f"{self.ep['err'] / self.ep['n']!r},{int(term)},{st[0]!r},{st[1]!r},{tg[0]!r},{tg[1]!r}\n")
                self.ef.flush()
                self.ep = dict(ret=0.0, err=0.0, n=0)
            if self.next_eval is not None and n >= self.next_eval and n < total:
                while self.next_eval <= n:
                    self.next_eval += eval_interval
                self.pending.append(("eval", n))
            if n >= self.next_log or n >= total:
                while self.next_log <= n:
                    self.next_log += log_interval
                self.pending.append(("log", n, dict(self.iv)))
                self.iv = dict(reward=0.0, error=0.0, steps=0, ret=0.0, eps=0, invalid=0)
            return True

        def _on_rollout_start(self):
            self.flush()

        def _on_training_end(self):
            self.flush()

        def flush(self):
            # Called after the update of the step that queued them (as cspr logs after `iterate`).
            # The row of the last step waits for the final evaluation, which it carries (as cspr's).
            for item in self.pending:
                if item[0] == "eval":
                    self.run_eval(item[1])
                elif item[1] >= total:
                    self.final_row = item
                else:
                    self.write_row(item[1], item[2])
            self.pending = []

        def run_eval(self, n):
            t = time.perf_counter()
            c = time.process_time()
            export_policy(self.model, cfg, args.config_text, policy)
            rep = cspr_eval(policy, args.eval_steps)
            dt = time.perf_counter() - t
            self.eval_time += dt
            self.eval_cpu += time.process_time() - c
            a, h = rep["all"], rep["holdable"]
            self.last_eval = (a["mean_error"], a["final_error"], a["success_rate"], h["final_error"], h["success_rate"])
            self.vf.write(",".join(fmt(v) for v in [n, self.model._n_updates, time.perf_counter() - self.t0, a["mean_error"],
                                                    a["final_error"], a["final_error_median"], a["success_rate"],
                                                    h["final_error"], h["success_rate"], a["terminated_fraction"], dt]) + "\n")
            self.vf.flush()
            print(f"[sb3-peer] eval at {n}: {format_report(rep)}", flush=True)

        def write_row(self, n, iv):
            wall = time.perf_counter() - self.t0
            upd = int(self.model._n_updates)
            w0, s0, u0 = self.last_log
            dt = max(wall - w0, 1e-9)
            vals = self.model.logger.name_to_value
            le = self.last_eval
            row = {
                "env_steps": n, "updates": upd, "wall_s": wall, "env_steps_per_s": (n - s0) / dt,
                "updates_per_s": (upd - u0) / dt, "reward_mean": iv["reward"] / max(iv["steps"], 1),
                "episode_return": iv["ret"] / iv["eps"] if iv["eps"] else None,
                "train_error": iv["error"] / max(iv["steps"], 1),
                "critic_loss": vals.get("train/critic_loss"), "actor_loss": vals.get("train/actor_loss"),
                "alpha": vals.get("train/ent_coef"), "ent_coef_loss": vals.get("train/ent_coef_loss"),
                "eval_mean_error": le[0] if le else None, "eval_final_error": le[1] if le else None,
                "eval_success": le[2] if le else None, "eval_holdable_final_error": le[3] if le else None,
                "eval_holdable_success": le[4] if le else None, "invalid_actions": iv["invalid"],
                "time_eval_s": self.eval_time,
            }
            row = {k: (float(v) if isinstance(v, (np.floating,)) else v) for k, v in row.items()}
            self.mf.write(",".join(fmt(row[c]) for c in METRICS_COLS) + "\n")
            self.mf.flush()
            self.last_log = (wall, n, upd)
            print(f"[sb3-peer] {n}/{total} steps, {upd} updates, reward {row['reward_mean']:.4f}, "
                  f"{row['updates_per_s']:.1f} upd/s, {wall:.0f} s", flush=True)

    cb = Log()
    t0 = time.perf_counter()
    c0 = time.process_time()
    model.learn(total_timesteps=total, callback=cb, log_interval=None, progress_bar=False)
    train_wall = time.perf_counter() - t0
    train_cpu = time.process_time() - c0
    model.save(os.path.join(out, "model.zip"))
    exp0 = sample_pair(seed, 0, 0, env.P)
    if cb.first is not None and (tuple(cb.first[0]), tuple(cb.first[1])) != (tuple(exp0[0]), tuple(exp0[1])):
        print("[sb3-peer] warning: the first training episode is not cspr's episode 0 of this seed", file=sys.stderr)
    t = time.perf_counter()
    export_policy(model, cfg, args.config_text, policy)
    rep = cspr_eval(policy, args.eval_steps, out)
    ev_wall = time.perf_counter() - t
    cb.eval_time += ev_wall
    cb.last_eval = (rep["all"]["mean_error"], rep["all"]["final_error"], rep["all"]["success_rate"],
                    rep["holdable"]["final_error"], rep["holdable"]["success_rate"])
    cb.vf.write(",".join(fmt(v) for v in [total, model._n_updates, time.perf_counter() - cb.t0, rep["all"]["mean_error"],
                                          rep["all"]["final_error"], rep["all"]["final_error_median"],
                                          rep["all"]["success_rate"], rep["holdable"]["final_error"],
                                          rep["holdable"]["success_rate"], rep["all"]["terminated_fraction"], ev_wall]) + "\n")
    if cb.final_row is not None:
        cb.write_row(cb.final_row[1], cb.final_row[2])
    for fh in (cb.mf, cb.ef, cb.vf):
        fh.close()
    import stable_baselines3
    updates = int(model._n_updates)
    update_wall = train_wall - (cb.eval_time - ev_wall)
    extra = {
        "env_steps": total, "updates": updates, "seed": seed,
        "train_wall_s": train_wall, "train_wall_without_evals_s": update_wall,
        "periodic_eval_s": cb.eval_time - ev_wall, "final_eval_wall_s": ev_wall, "wall_s": train_wall + ev_wall,
        "updates_per_s": updates / update_wall if update_wall > 0 else None,
        "train_cpu_s": train_cpu, "periodic_eval_cpu_s": cb.eval_cpu,
        "updates_per_cpu_s": updates / (train_cpu - cb.eval_cpu) if train_cpu > cb.eval_cpu else None,
        "threads": args.threads, "pairs": "cspr eval set: eval.episodes pairs from eval.seed (rng.rs)",
        "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": th.__version__,
                     "numpy": np.__version__, "python": sys.version.split()[0]},
        "config": os.path.abspath(args.config),
    }
    rep.update(extra)  # cspr's report, plus the peer's counts and timings (`cspr report` reads them)
    rep["driver"] = "sb3-sac (its actor as policy.safetensors, scored by cspr eval)"
    with open(os.path.join(out, "eval.json"), "w") as f:
        json.dump(rep, f, indent=2)
    with open(os.path.join(out, "run.json"), "w") as f:
        json.dump(run_info(args.config, seed, cfg, args.threads, started, utc_now(), total), f, indent=2)
    print(f"[sb3-peer] final: {format_report(rep)}")
    upc = extra["updates_per_cpu_s"]
    print(f"[sb3-peer] {total} env steps, {updates} updates in {train_wall:.1f} s wall, {train_cpu:.1f} s CPU "
          f"({extra['updates_per_s']:.1f} updates/s wall, {upc if upc is None else round(upc, 1)} per CPU second, "
          f"evaluations excluded); final eval {ev_wall:.1f} s; wrote {out}")


def eval_only(args, cfg):
    """A saved SB3 model (model.zip) exported as a cspr policy into --out and scored by `cspr eval`."""
    import torch as th
    from stable_baselines3 import SAC

    th.set_num_threads(args.threads)
    model = SAC.load(args.eval_only, device="cpu")
    os.makedirs(args.out, exist_ok=True)
    policy = os.path.join(args.out, "policy.safetensors")
    export_policy(model, cfg, args.config_text, policy)
    rep = cspr_eval(policy, args.eval_steps, args.out)
    print(f"[sb3-peer] {args.eval_only}: {format_report(rep)}; wrote {args.out}")


# --------------------------------------------------------------------------------------------
# Cross-checks against cspr itself.
# --------------------------------------------------------------------------------------------


def parity_check(args, cfg):
    """Our dynamics vs `cspr rollout --backend cpu` on open-loop actions, and our eval pairs vs
    `cspr eval --pairs` (PD controller: the same numbers iff the pairs are the same)."""
    cspr = args.parity_check
    out = args.out
    os.makedirs(out, exist_ok=True)
    starts, targets = eval_pairs(cfg)
    rng = np.random.default_rng(0)
    steps = args.parity_steps
    cases = []
    smooth = np.stack([np.sin(np.arange(steps) * 0.013 + 0.4), np.cos(np.arange(steps) * 0.021)], 1) * 0.6 - 0.05
    cases.append(("rk4-random", [], starts[0], targets[0], rng.uniform(-1, 1, (steps, 2))))
    cases.append(("rk4-smooth", [], starts[1], targets[1], smooth))
    cases.append(("euler-random", ['task.integrator="euler"'], starts[2], targets[2], rng.uniform(-1, 1, (steps, 2))))
    cases.append(("r3-rate-distance", ['task.reward="r3"', "task.k_rate=0.01", "task.k_distance=0.5"], starts[3], targets[3],
                  rng.uniform(-1, 1, (steps, 2))))
    cases.append(("r2-relative-obs", ['task.reward="r2"', 'task.observation="relative"', "task.obs_error_scale=3.0"],
                  starts[5], targets[5], rng.uniform(-1, 1, (steps, 2))))
    cases.append(("free-fall (zero tension)", [], starts[4], targets[4], np.full((steps, 2), -1.0)))
    cases.append(("walls", ['task.workspace="walls"'], starts[6], targets[6], np.full((steps, 2), -1.0)))
    cases.append(("one-cable", [], starts[7], targets[7], np.tile([1.0, -1.0], (steps, 1))))
    report = {"steps": steps, "cases": []}
    worst = 0.0
    all_exact = True
    cols = ["x", "y", "vx", "vy", "ax", "ay", "t1", "t2", "error", "reward"]
    for name, sets, st, tg, acts in cases:
        acts = np.asarray(acts, dtype=np.float32)
        c = load_config(args.config, list(args.set) + sets)
        P = Params(c, episode_steps=steps + 1)
        apath = os.path.join(out, "actions.csv")
        with open(apath, "w") as f:
            f.write("a1,a2\n")
            for a in acts:
                f.write(f"{float(a[0])!r},{float(a[1])!r}\n")
        rpath = os.path.join(out, f"rollout-{len(report['cases'])}.csv")
        cmd = [cspr, "rollout", "--config", args.config, "--backend", "cpu", "--start", f"{st[0]!r},{st[1]!r}",
               "--target", f"{tg[0]!r},{tg[1]!r}", "--steps", str(steps), "--actions", apath, "--out", rpath]
        for s_ in list(args.set) + sets:
            cmd += ["--set", s_]
        subprocess.run(cmd, check=True)
        with open(rpath) as f:
            rows = [ln.strip().split(",") for ln in f.readlines()[1:] if ln.strip()]
        # ours
        s = Batch(1)
        s.place(0, st, tg, P)
        ours = []
        for k in range(steps):
            t0, t1, _ = tensions_from_actions(acts[k:k + 1], P)
            r, e, term, trunc = advance(s, t0, t1, P)
            o = s.observation(P)[0].astype(np.float64)
            if P.observation == "paper":
                p = (o[0], o[1])
                a = (o[4], o[5])
            else:  # decode_observation
                g = max(math.sqrt(P.gx * P.gx + P.gy * P.gy), 1e-12)
                p = (o[6] - o[0] / P.obs_error_scale, o[7] - o[1] / P.obs_error_scale)
                a = (o[4] * g, o[5] * g)
            ours.append(dict(f64=(s.px[0], s.py[0], s.vx[0], s.vy[0]),
                             vals=[p[0], p[1], o[2], o[3], a[0], a[1], float(np.float32(t0[0])), float(np.float32(t1[0])),
                                   float(np.float32(e[0])), float(np.float32(r[0]))], done=bool(term[0] or trunc[0])))
            if term[0] or trunc[0]:
                break
        n = min(len(rows), len(ours))
        max_dev = {c_: 0.0 for c_ in cols}
        max_pos_f64 = 0.0
        mismatched = 0
        for k in range(n):
            row = rows[k]
            theirs = [float(x) for x in row[2:12]]
            fmts = [".9f"] * 6 + [".6f", ".6f", ".9f", ".9f"]
            mine_str = [format(v, fm) for v, fm in zip(ours[k]["vals"], fmts)]
            if mine_str != row[2:12]:
                mismatched += 1
            for j, c_ in enumerate(cols):
                max_dev[c_] = max(max_dev[c_], abs(ours[k]["vals"][j] - theirs[j]))
            f = ours[k]["f64"]
            max_pos_f64 = max(max_pos_f64, abs(f[0] - theirs[0]), abs(f[1] - theirs[1]))
        exact = mismatched == 0 and len(rows) == len(ours)
        all_exact &= exact
        if P.observation == "paper":
            worst = max(worst, max_dev["x"], max_dev["y"])
        case = {"case": name, "sets": sets, "start": st, "target": tg, "cspr_rows": len(rows), "our_rows": len(ours),
                "ended_early": len(ours) < steps, "rows_not_identical_as_printed": mismatched,
                "max_abs_dev_printed": max_dev, "max_abs_dev_our_f64_position_vs_cspr_printed_m": max_pos_f64}
        report["cases"].append(case)
        print(f"[parity] {name:28s} rows {len(rows)}/{len(ours)}  identical-as-printed {n - mismatched}/{n}  "
              f"max |dx|,|dy| {max(max_dev['x'], max_dev['y']):.3e} m (printed f32), our f64 vs printed {max_pos_f64:.3e} m",
              flush=True)
    report["all_identical"] = bool(all_exact)
    report["max_position_dev_m"] = worst
    # pairs: cspr eval of the PD controller on its seeded set vs on our pairs
    ppath = os.path.join(out, "pairs.csv")
    with open(ppath, "w") as f:
        f.write("start_x,start_y,target_x,target_y\n")
        for st, tg in zip(starts, targets):
            f.write(f"{st[0]!r},{st[1]!r},{tg[0]!r},{tg[1]!r}\n")
    base = [cspr, "eval", "--config", args.config, "--controller", "pd", "--backend", "cpu", "--json"]
    for s_ in args.set:
        base += ["--set", s_]
    seeded = subprocess.run(base, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
    given = subprocess.run(base + ["--pairs", ppath], check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
    js, jg = json.loads(seeded), json.loads(given)
    same = js["all"] == jg["all"] and js["holdable"] == jg["holdable"]
    report["pairs_identical_pd_eval"] = same
    report["pd_eval_seeded"] = js["all"]
    print(f"[parity] eval pairs: cspr PD eval on its seeded set vs on our {len(starts)} pairs: "
          f"{'identical' if same else 'DIFFERENT'} (final error {js['all']['final_error'] * 1e3:.4f} mm vs "
          f"{jg['all']['final_error'] * 1e3:.4f} mm)")
    report["train_stream"] = train_stream_check(args, cspr, out)
    # the same with a small free box, so that episodes also end by termination
    report["train_stream_terminating"] = train_stream_check(
        args, cspr, out, extra=['task.workspace="free"', "task.free_box={ x = [0.05, 0.9], y = [-0.25, 0.25] }"])
    with open(os.path.join(out, "parity.json"), "w") as f:
        json.dump(report, f, indent=2)
    st_ok = all(r_["final_state_bitwise_equal"] and not any(r_["row_mismatches_f32"].values())
                for r_ in (report["train_stream"], report["train_stream_terminating"]))
    print(f"[parity] rollouts identical as cspr prints them (f32, 9 decimals): {all_exact} (max |dx|,|dy| {worst:.1e} m, "
          f"the printing resolution); training streams bitwise identical in f64: {st_ok}; wrote {out}/parity.json")


def train_stream_check(args, cspr, out, seed=7, steps=600, episode_steps=250, extra=()):
    """The SB3 training env vs cspr's own training stream, in f64: a `cspr train` of `steps` env
    steps with no update (learning_starts above them: uniform random actions), short training
    episodes (train.episode_steps, so truncations and auto-resets happen), checkpointed at the end.
    Its replay buffer holds every (obs, action, reward, next_obs, terminated) and its env snapshot the
    exact f64 state; our gymnasium env, fed the same actions, must reproduce all of them."""
    import shutil

    d = os.path.join(out, "cspr-train-stream")
    shutil.rmtree(d, ignore_errors=True)
    sets = list(args.set) + list(extra) + [f"train.total_env_steps={steps}", f"train.learning_starts={steps + 1000}", "eval.episodes=1",
                             "train.eval_interval=0", "train.checkpoint_interval=0", f"train.episode_steps={episode_steps}",
                             "train.num_envs=1"]
    cmd = [cspr, "train", "--config", args.config, "--seed", str(seed), "--threads", "1", "--out", d]
    for s_ in sets:
        cmd += ["--set", s_]
    subprocess.run(cmd, check=True, capture_output=True)
    ck = os.path.join(d, f"ckpt-{steps:012d}")
    rb, _ = read_safetensors(os.path.join(ck, "replay.safetensors"))
    es, _ = read_safetensors(os.path.join(ck, "env.safetensors"))
    cfg = load_config(args.config, sets + [f"train.seed={seed}"])
    env = make_gym_env(cfg, seed)
    obs, _ = env.reset()
    mism = {"obs": 0, "reward": 0, "next_obs": 0, "terminated": 0}
    ends = {"terminated": 0, "truncated": 0}
    ret = 0.0
    n = int(rb["pos_len"][1])
    for k in range(n):
        a = rb["action"][k]
        mism["obs"] += int(not np.array_equal(obs, rb["obs"][k]))
        nobs, r, term, trunc, _ = env.step(a)
        mism["reward"] += int(np.float32(r) != rb["reward"][k][0])
        mism["next_obs"] += int(not np.array_equal(nobs, rb["next_obs"][k]))
        mism["terminated"] += int(float(term) != float(rb["terminated"][k][0]))
        ret += float(np.float32(r))
        if term or trunc:
            ends["terminated" if term else "truncated"] += 1
            obs, _ = env.reset()
            ret = 0.0
        else:
            obs = nobs
    s = env.s
    ours = np.array([s.px[0], s.py[0], s.vx[0], s.vy[0], s.ax[0], s.ay[0], s.tx[0], s.ty[0]])
    theirs = es["state"][0].astype(np.float64)
    res = {
        "steps": n, "seed": seed, "sets": list(extra), "train_episode_steps": episode_steps, "episode_ends": ends,
        "row_mismatches_f32": mism,
        "final_state_bitwise_equal": bool(np.array_equal(ours, theirs)),
        "final_state_max_abs_dev": float(np.max(np.abs(ours - theirs))),
        "episode_counter_equal": int(es["episode"][0]) == env.episode,
        "step_counter_equal": int(es["step"][0]) == int(s.step[0]),
        "episode_return_equal": float(es["episode_return"][0]) == ret,
        "final_obs_equal": bool(np.array_equal(obs, es["obs"][0])),
    }
    print(f"[parity] training stream ({n} random-action steps, seed {seed}, {ends['truncated']} truncations, "
          f"{ends['terminated']} terminations): row mismatches {mism}; final f64 state bitwise equal: "
          f"{res['final_state_bitwise_equal']} (max dev {res['final_state_max_abs_dev']:.3e}); counters, return, obs equal: "
          f"{res['episode_counter_equal'] and res['step_counter_equal'] and res['episode_return_equal'] and res['final_obs_equal']}",
          flush=True)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="a cspr TOML config (configs/paper-*.toml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field (repeatable)")
    ap.add_argument("--seed", type=int, help="train.seed (default: the config's)")
    ap.add_argument("--steps", type=int, help="train.total_env_steps (default: the config's)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--eval-interval", type=int, help="env steps between evaluations (default train.eval_interval; 0: only at the end)")
    ap.add_argument("--eval-steps", type=int, help="shorten evaluation episodes to this many steps (default: the full task.episode_steps)")
    ap.add_argument("--eval-only", metavar="MODEL", help="export a saved SB3 model (model.zip) as a cspr policy into --out, score it by cspr eval, and exit")
    ap.add_argument("--parity-check", metavar="CSPR", help="compare the dynamics and pairs with the cspr binary CSPR")
    ap.add_argument("--parity-steps", type=int, default=400)
    args = ap.parse_args()
    sets = list(args.set)
    if args.seed is not None:
        sets.append(f"train.seed={args.seed}")
    if args.steps is not None:
        sets.append(f"train.total_env_steps={args.steps}")
    args.config_text = resolved_config_text(args.config, sets)
    cfg = tomllib.loads(args.config_text)
    if args.parity_check:
        check_supported(cfg, training=False)
        parity_check(args, cfg)
    elif args.eval_only:
        check_supported(cfg, training=False)
        eval_only(args, cfg)
    else:
        check_supported(cfg, training=True)
        train(args, cfg)


if __name__ == "__main__":
    main()
