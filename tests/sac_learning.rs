//! SAC learns: small continuous tasks solved to a stated return within a bounded number of
//! updates, with fixed seeds, in seconds.
use candle_core::{Device, Tensor};
use cspr::replay::ReplayBuffer;
use cspr::sac::{Learner, SacConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn cfg() -> SacConfig {
    SacConfig {
        actor_hidden: vec![64, 64],
        critic_hidden: vec![64, 64],
        lr_actor: 3e-3,
        lr_critic: 3e-3,
        lr_alpha: 3e-3,
        ..Default::default()
    }
}

fn act(l: &mut Learner, obs: &[f32], obs_dim: usize, deterministic: bool) -> Vec<f32> {
    let t = Tensor::from_slice(obs, (obs.len() / obs_dim, obs_dim), &Device::Cpu).unwrap();
    l.act(&t, deterministic).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Contextual bandit: context `s ~ U[-1, 1]^2`, best action `a*(s) = (0.5 s0 + 0.3 s1, -0.6 s0)`,
/// reward `-|a - a*|^2`; every episode is one step and terminal.
#[test]
fn sac_solves_a_contextual_bandit() {
    let best = |s: &[f32]| [0.5 * s[0] + 0.3 * s[1], -0.6 * s[0]];
    let reward = |s: &[f32], a: &[f32]| {
        let b = best(s);
        -((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2))
    };
    let (o, n_env, batch, updates) = (2, 8, 128, 1200);
    let mut l = Learner::new(o, 2, &cfg(), &Device::Cpu, 1).unwrap();
    let mut rb = ReplayBuffer::new(20_000, o, 2, &Device::Cpu, 2).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let eval = |l: &mut Learner| {
        let mut r = ChaCha8Rng::seed_from_u64(99);
        let obs: Vec<f32> = (0..2 * 500).map(|_| r.random_range(-1.0..1.0)).collect();
        let a = act(l, &obs, o, true);
        (0..500).map(|i| reward(&obs[2 * i..2 * i + 2], &a[2 * i..2 * i + 2]) as f64).sum::<f64>() / 500.0
    };
    let before = eval(&mut l);
    for it in 0..updates {
        let obs: Vec<f32> = (0..n_env * o).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a = if it < 32 {
            (0..n_env * 2).map(|_| rng.random_range(-1.0..1.0)).collect()
        } else {
            act(&mut l, &obs, o, false)
        };
        let r: Vec<f32> = (0..n_env).map(|i| reward(&obs[o * i..o * i + o], &a[2 * i..2 * i + 2])).collect();
        rb.push_batch(&obs, &a, &r, &obs, &vec![1.0; n_env]).unwrap();
        if rb.len() >= batch {
            l.update(&rb.sample(batch).unwrap()).unwrap();
        }
    }
    let after = eval(&mut l);
    eprintln!("bandit: mean reward {before:.4} -> {after:.5} after {updates} updates");
    // The untrained policy (actions near 0) scores about -0.25; the best possible is 0.
    // Stated return: above -0.01 (an RMS error under 0.07 per action component).
    assert!(after > -0.01, "mean reward {after} after {updates} updates (before: {before})");
    assert!(before < -0.1);
}

/// 1-D point mass to the origin: `x' = clamp(x + 0.25 a)`, reward `-|x'|`, 12-step episodes
/// that end by truncation (bootstrapped: never terminal), gamma 0.9. Solving it needs the
/// bootstrap: the best first step is worth little on its own.
#[test]
fn sac_solves_a_point_mass_reaching_task_with_truncation() {
    let (n_env, batch, iters, horizon) = (16, 128, 2000, 12);
    let c = SacConfig { gamma: 0.9, ..cfg() };
    let mut l = Learner::new(2, 1, &c, &Device::Cpu, 5).unwrap();
    let mut rb = ReplayBuffer::new(50_000, 2, 1, &Device::Cpu, 6).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // Observation: (x, time left / horizon) so the value is well defined under truncation.
    let step = |x: f32, a: f32| (x + 0.25 * a).clamp(-1.0, 1.0);
    let mut x: Vec<f32> = (0..n_env).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut t = vec![0usize; n_env];
    let obs_of = |x: &[f32], t: &[usize]| -> Vec<f32> {
        x.iter().zip(t).flat_map(|(&x, &t)| [x, (horizon - t) as f32 / horizon as f32]).collect()
    };
    for it in 0..iters {
        let obs = obs_of(&x, &t);
        let a = if it < 16 { (0..n_env).map(|_| rng.random_range(-1.0..1.0)).collect() } else { act(&mut l, &obs, 2, false) };
        let mut next = Vec::with_capacity(2 * n_env);
        let mut r = Vec::with_capacity(n_env);
        for i in 0..n_env {
            let x2 = step(x[i], a[i]);
            r.push(-x2.abs());
            t[i] += 1;
            next.extend([x2, (horizon - t[i]) as f32 / horizon as f32]);
            x[i] = x2;
            if t[i] == horizon {
                x[i] = rng.random_range(-1.0..1.0);
                t[i] = 0;
            }
        }
        rb.push_batch(&obs, &a, &r, &next, &vec![0.0; n_env]).unwrap();
        if rb.len() >= batch {
            l.update(&rb.sample(batch).unwrap()).unwrap();
        }
    }
    // Evaluate deterministically from fixed starts.
    let mut r = ChaCha8Rng::seed_from_u64(11);
    let starts: Vec<f32> = (0..200).map(|_| r.random_range(-1.0..1.0)).collect();
    let mut xs = starts.clone();
    let mut ret = 0.0f64;
    for k in 0..horizon {
        let obs = obs_of(&xs, &vec![k; xs.len()]);
        let a = act(&mut l, &obs, 2, true);
        for (x, a) in xs.iter_mut().zip(&a) {
            *x = step(*x, *a);
            ret += -x.abs() as f64 / starts.len() as f64;
        }
    }
    let final_err = xs.iter().map(|x| x.abs() as f64).sum::<f64>() / xs.len() as f64;
    eprintln!("point mass: return {ret:.4}, final error {final_err:.4} after {} updates", l.updates());
    // Doing nothing returns -12 E|x| = -6; the best policy (full speed to 0, then stay)
    // sum_k E max(|x| - 0.25 k, 0) = -0.44. Stated: above -0.7 and a mean final distance under 0.05.
    assert!(ret > -0.7, "return {ret}, final error {final_err}");
    assert!(final_err < 0.05, "return {ret}, final error {final_err}");
}
