//! The exported policy runs from its documented format alone: a forward pass written here from
//! the README's description (raw safetensors, f64) gives the trainer's deterministic actions.
use candle_core::{Device, Tensor};
use cspr::config::Config;
use cspr::env::{ACT_DIM, OBS_DIM};
use cspr::sac::{Actor, Learner};
use rand::{Rng, SeedableRng};

/// README "Policy export": h = relu(W h + b) for actor.fc0, actor.fc1, ...; mean = actor.mean;
/// action = tanh(mean).
fn documented_forward(bytes: &[u8], obs: &[f64]) -> Vec<f64> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let get = |name: &str| {
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
        let v: Vec<f64> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect();
        (t.shape().to_vec(), v)
    };
    let dense = |name: &str, x: &[f64]| -> Vec<f64> {
        let (ws, w) = get(&format!("{name}.weight"));
        let (_, b) = get(&format!("{name}.bias"));
        assert_eq!(ws[1], x.len(), "{name}: [out, in]");
        (0..ws[0]).map(|o| b[o] + (0..ws[1]).map(|i| w[o * ws[1] + i] * x[i]).sum::<f64>()).collect()
    };
    let mut h = obs.to_vec();
    let mut l = 0;
    while st.tensor(&format!("actor.fc{l}.weight")).is_ok() {
        h = dense(&format!("actor.fc{l}"), &h).into_iter().map(|v| v.max(0.0)).collect();
        l += 1;
    }
    assert!(l >= 1, "no hidden layers found under the documented names");
    dense("actor.mean", &h).into_iter().map(f64::tanh).collect()
}

#[test]
fn export_round_trips_and_matches_the_documented_forward_pass() {
    let cfg = Config::embedded_default().unwrap();
    let mut sac = cfg.sac.clone();
    sac.actor_hidden = vec![48, 32];
    let dev = Device::Cpu;
    let learner = Learner::new(OBS_DIM, ACT_DIM, &sac, &dev, 3).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    let meta = cspr::policy::metadata(&cfg);
    learner.export_actor(&path, meta.clone()).unwrap();

    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let n = 64;
    let obs: Vec<f32> = (0..n * OBS_DIM).map(|_| rng.random_range(-1.5f32..1.5)).collect();
    let x = Tensor::from_slice(&obs, (n, OBS_DIM), &dev).unwrap();
    let trained: Vec<f32> = learner.actor().deterministic(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();

    let (loaded, loaded_meta) = Actor::load_exported(&path, &dev).unwrap();
    let again: Vec<f32> = loaded.deterministic(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(trained, again, "the loaded actor must give the trainer's actions exactly");
    for (k, v) in &meta {
        assert_eq!(loaded_meta.get(k), Some(v), "metadata {k}");
    }

    let bytes = std::fs::read(&path).unwrap();
    for i in 0..n {
        let o: Vec<f64> = obs[i * OBS_DIM..(i + 1) * OBS_DIM].iter().map(|&v| v as f64).collect();
        let a = documented_forward(&bytes, &o);
        for j in 0..ACT_DIM {
            let d = (a[j] - trained[i * ACT_DIM + j] as f64).abs();
            assert!(d < 1e-5, "env {i} dim {j}: documented {} vs trainer {}", a[j], trained[i * ACT_DIM + j]);
        }
    }
}

#[test]
fn malformed_policy_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.safetensors");
    std::fs::write(&p, b"not a safetensors file").unwrap();
    assert!(Actor::load_exported(&p, &Device::Cpu).is_err());
    assert!(Actor::load_exported(&dir.path().join("missing.safetensors"), &Device::Cpu).is_err());
    // A learner checkpoint is not a policy export.
    let cfg = Config::default();
    let l = Learner::new(OBS_DIM, ACT_DIM, &cfg.sac, &Device::Cpu, 0).unwrap();
    let ck = dir.path().join("learner.safetensors");
    l.save(&ck).unwrap();
    let err = Actor::load_exported(&ck, &Device::Cpu).err().expect("a checkpoint is not an export");
    assert!(format!("{err:#}").contains(ck.to_str().unwrap()));
}

/// The closed loop of README "Policy export", written from the README and the file's metadata
/// alone: observation, network (f32), tensions, one RK4 (or Euler) step, walls. Returns the
/// positions after each step.
fn documented_closed_loop(bytes: &[u8], start: [f64; 2], target: [f64; 2], steps: usize) -> Vec<[f64; 2]> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let hdr: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let meta = hdr["__metadata__"].as_object().unwrap();
    let s = |k: &str| meta[k].as_str().unwrap_or_else(|| panic!("metadata {k}")).to_string();
    let num = |k: &str| s(k).parse::<f64>().unwrap_or_else(|_| panic!("metadata {k} is a number"));
    let arr = |k: &str| -> Vec<f64> { serde_json::from_str(&s(k)).unwrap() };
    let body = &bytes[8 + n..];
    let tensor = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let v = &hdr[name];
        let shape: Vec<usize> = v["shape"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
        let (a, b) = (v["data_offsets"][0].as_u64().unwrap() as usize, v["data_offsets"][1].as_u64().unwrap() as usize);
        (shape, body[a..b].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
    };
    let dense = |name: &str, x: &[f32]| -> Vec<f32> {
        let (ws, w) = tensor(&format!("{name}.weight"));
        let (_, b) = tensor(&format!("{name}.bias"));
        (0..ws[0]).map(|o| b[o] + (0..ws[1]).map(|i| w[o * ws[1] + i] * x[i]).sum::<f32>()).collect()
    };
    let relu = s("activation") == "relu";
    let policy = |obs: &[f32]| -> [f64; 2] {
        let mut h = obs.to_vec();
        let mut l = 0;
        while hdr.get(format!("actor.fc{l}.weight")).is_some() {
            h = dense(&format!("actor.fc{l}"), &h).into_iter().map(|v| if relu { v.max(0.0) } else { v.tanh() }).collect();
            l += 1;
        }
        let m = dense("actor.mean", &h);
        [(m[0].tanh() as f64).clamp(-1.0, 1.0), (m[1].tanh() as f64).clamp(-1.0, 1.0)]
    };
    let (a1, a2, g) = (arr("anchor1"), arr("anchor2"), arr("gravity"));
    let (mass, dt, t_hi) = (num("mass"), num("dt"), num("t_hi"));
    let bx: Vec<Vec<f64>> = serde_json::from_str(&s("workspace_box")).unwrap();
    let walls = s("workspace") == "walls";
    let units = |p: [f64; 2]| -> [[f64; 2]; 2] {
        [&a1, &a2].map(|a| {
            let d = [a[0] - p[0], a[1] - p[1]];
            let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
            if len > 1e-9 { [d[0] / len, d[1] / len] } else { [0.0, 0.0] }
        })
    };
    let accel = |p: [f64; 2], t: [f64; 2]| -> [f64; 2] {
        let e = units(p);
        [(e[0][0] * t[0] + e[1][0] * t[1]) / mass + g[0], (e[0][1] * t[0] + e[1][1] * t[1]) / mass + g[1]]
    };
    // README: min |t1 e1 + t2 e2 - f|^2 over 0 <= t_i <= t_hi: the unconstrained solution if it
    // exists (|det| > 1e-12 |e1| |e2|) and lies in the box, else the best of the four edges.
    let box_lsq = |e: [[f64; 2]; 2], f: [f64; 2]| -> [f64; 2] {
        let res = |t: [f64; 2]| (0..2).map(|i| (e[0][i] * t[0] + e[1][i] * t[1] - f[i]).powi(2)).sum::<f64>();
        let edge = |ef: [f64; 2], tf: f64, eg: [f64; 2]| -> f64 {
            let n2 = eg[0] * eg[0] + eg[1] * eg[1];
            if n2 > 0.0 { ((eg[0] * (f[0] - ef[0] * tf) + eg[1] * (f[1] - ef[1] * tf)) / n2).clamp(0.0, t_hi) } else { 0.0 }
        };
        let (mut best, mut best_r) = ([0.0, 0.0], f64::INFINITY);
        let det = e[0][0] * e[1][1] - e[1][0] * e[0][1];
        let scale = (e[0][0].hypot(e[0][1])) * (e[1][0].hypot(e[1][1]));
        if det.abs() > 1e-12 * scale {
            let t = [(f[0] * e[1][1] - e[1][0] * f[1]) / det, (e[0][0] * f[1] - f[0] * e[0][1]) / det];
            if t.iter().all(|&x| (0.0..=t_hi).contains(&x)) {
                best = t;
                best_r = res(t);
            }
        }
        for t in [
            [0.0, edge(e[0], 0.0, e[1])],
            [t_hi, edge(e[0], t_hi, e[1])],
            [edge(e[1], 0.0, e[0]), 0.0],
            [edge(e[1], t_hi, e[0]), t_hi],
        ] {
            if res(t) < best_r {
                best = t;
                best_r = res(t);
            }
        }
        best
    };
    let tensions = |act: [f64; 2], p: [f64; 2], v: [f64; 2]| -> [f64; 2] {
        if s("action") == "absolute" {
            return act.map(|a| t_hi / 2.0 * (a + 1.0));
        }
        let e = units(p);
        // The fades near the target, eps / (eps + residual_fade), and at low speed,
        // |v| / (|v| + residual_fade_speed), each 1 without its parameter.
        let eps = ((target[0] - p[0]).powi(2) + (target[1] - p[1]).powi(2)).sqrt();
        let speed = (v[0] * v[0] + v[1] * v[1]).sqrt();
        let fade = |x: f64, key: &str| if num(key) > 0.0 { x / (x + num(key)) } else { 1.0 };
        let k = num("residual_scale") * t_hi / 2.0 * fade(eps, "residual_fade") * fade(speed, "residual_fade_speed");
        if s("action") == "pd_accel_residual" {
            // The residual on the PD's acceleration, then the allocation: f = m (a_pd + k / m a - g).
            let (kp, kd) = (num("pd_kp"), num("pd_kd"));
            let f = [0, 1].map(|i| mass * (kp * (target[i] - p[i]) - kd * v[i] - g[i]) + k * act[i]);
            return box_lsq(e, f);
        }
        let base = if s("action") == "pd_residual" {
            // The PD controller's tensions: f = m (Kp (p_d - p) - Kd v - g), allocated by box_lsq.
            let (kp, kd) = (num("pd_kp"), num("pd_kd"));
            let f = [0, 1].map(|i| mass * (kp * (target[i] - p[i]) - kd * v[i] - g[i]));
            box_lsq(e, f)
        } else {
            // t_static: [e1 e2] t = -m g, each clipped to [0, t_hi] ([t_hi, t_hi] where singular).
            let det = e[0][0] * e[1][1] - e[1][0] * e[0][1];
            if det.abs() < 1e-12 {
                [t_hi, t_hi]
            } else {
                let f = [-mass * g[0], -mass * g[1]];
                [(f[0] * e[1][1] - e[1][0] * f[1]) / det, (e[0][0] * f[1] - f[0] * e[0][1]) / det].map(|t| t.clamp(0.0, t_hi))
            }
        };
        [(base[0] + k * act[0]).clamp(0.0, t_hi), (base[1] + k * act[1]).clamp(0.0, t_hi)]
    };
    let add = |a: [f64; 2], b: [f64; 2], k: f64| [a[0] + b[0] * k, a[1] + b[1] * k];
    let observe = |p: [f64; 2], v: [f64; 2], a: [f64; 2]| -> Vec<f32> {
        let o = if s("observation") == "relative" {
            let (k, gn) = (num("obs_error_scale"), (g[0] * g[0] + g[1] * g[1]).sqrt());
            [k * (target[0] - p[0]), k * (target[1] - p[1]), v[0], v[1], a[0] / gn, a[1] / gn, target[0], target[1]]
        } else {
            [p[0], p[1], v[0], v[1], a[0], a[1], target[0], target[1]]
        };
        o.iter().map(|&x| x as f32).collect()
    };
    let clamp_walls = |p: [f64; 2], v: [f64; 2]| -> ([f64; 2], [f64; 2]) {
        let (mut q, mut w) = (p, v);
        for i in 0..2 {
            if q[i] < bx[i][0] {
                q[i] = bx[i][0];
                w[i] = w[i].max(0.0);
            } else if q[i] > bx[i][1] {
                q[i] = bx[i][1];
                w[i] = w[i].min(0.0);
            }
        }
        (q, w)
    };
    let (mut p, mut v) = clamp_walls(start, [0.0, 0.0]);
    let mut a = g.clone().try_into().unwrap(); // the acceleration observed at a reset: g
    let mut out = Vec::new();
    for _ in 0..steps {
        let t = tensions(policy(&observe(p, v, a)), p, v);
        let (np, nv) = if s("integrator") == "rk4" {
            let (k1p, k1v) = (v, accel(p, t));
            let (k2p, k2v) = (add(v, k1v, dt / 2.0), accel(add(p, k1p, dt / 2.0), t));
            let (k3p, k3v) = (add(v, k2v, dt / 2.0), accel(add(p, k2p, dt / 2.0), t));
            let (k4p, k4v) = (add(v, k3v, dt), accel(add(p, k3p, dt), t));
            let comb = |a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]| [0, 1].map(|i| (a[i] + 2.0 * b[i] + 2.0 * c[i] + d[i]) * (dt / 6.0));
            (add(p, comb(k1p, k2p, k3p, k4p), 1.0), add(v, comb(k1v, k2v, k3v, k4v), 1.0))
        } else {
            let acc = accel(p, t);
            (add(add(p, v, dt), acc, 0.5 * dt * dt), add(v, acc, dt))
        };
        (p, v) = if walls { clamp_walls(np, nv) } else { (np, nv) };
        a = accel(p, t);
        out.push(p);
    }
    out
}

#[test]
fn the_documented_closed_loop_matches_cspr_rollout() {
    let dir = tempfile::tempdir().unwrap();
    let paper = Config::from_file(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/paper-r3.toml"))).unwrap();
    // fast.toml: relative observation (error x30), residual action; paper-r3: eq. 10 as is; and
    // the residual around the PD controller, on its tensions and on its acceleration.
    let mut pd = Config::embedded_default().unwrap();
    pd.task.action = cspr::config::ActionMode::PdResidual;
    pd.task.residual_scale = 0.2;
    pd.task.residual_fade = 0.05;
    pd.task.residual_fade_speed = 0.1;
    pd.control.omega_n = 12.0;
    pd.control.zeta = 0.8;
    let mut accel = pd.clone();
    accel.task.action = cspr::config::ActionMode::PdAccelResidual;
    accel.task.residual_scale = 1.0;
    let configs = [("fast", Config::embedded_default().unwrap()), ("paper", paper), ("pd_residual", pd), ("pd_accel_residual", accel)];
    for (name, cfg) in configs {
        let mut sac = cfg.sac.clone();
        sac.actor_hidden = vec![32, 32];
        let mut cfg = cfg;
        cfg.sac = sac.clone();
        let learner = Learner::new(OBS_DIM, ACT_DIM, &sac, &Device::Cpu, 11).unwrap();
        let path = dir.path().join(format!("{name}.safetensors"));
        learner.export_actor(&path, cspr::policy::metadata(&cfg)).unwrap();
        let csv = dir.path().join(format!("{name}.csv"));
        let (start, target, steps) = ([0.4, 0.1], [0.7, -0.1], 400);
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_cspr"))
            .args(["rollout", "--backend", "cpu", "--start", "0.4,0.1", "--target", "0.7,-0.1", "--steps", "400", "--policy"])
            .arg(&path)
            .arg("--out")
            .arg(&csv)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let rows: Vec<[f64; 2]> = std::fs::read_to_string(&csv)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let c: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                [c[2], c[3]]
            })
            .collect();
        let mine = documented_closed_loop(&std::fs::read(&path).unwrap(), start, target, steps);
        assert_eq!(rows.len(), steps);
        let worst = rows.iter().zip(&mine).map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs())).fold(0.0, f64::max);
        if worst >= 1e-4 {
            let k = rows.iter().zip(&mine).position(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()) > 1e-6).unwrap_or(0);
            panic!("{name}: the documented loop strays {worst} m from cspr rollout; first at step {k}: {:?} vs {:?}", &rows[k.saturating_sub(1)..k + 2], &mine[k.saturating_sub(1)..k + 2]);
        }
        let moved = (rows[steps - 1][0] - start[0]).abs() + (rows[steps - 1][1] - start[1]).abs();
        assert!(moved > 1e-3, "{name}: the policy must move the mass for the test to mean anything");
    }
}
