#![allow(clippy::needless_range_loop)]
//! The losses against independent f64 arithmetic on tiny networks with fixed weights, and their
//! gradients against finite differences of that arithmetic; for both kernel paths (fused CPU,
//! generic candle ops) and both activations.
use candle_core::{Device, Tensor};
use cspr::sac::losses::{actor_loss, alpha_loss, critic_loss, critic_target};
use cspr::config::Activation;
use cspr::nn::{Dense, Kernels, Mlp, MlpGrads};
use cspr::sac::{Actor, Batch, Critic};

const KERNELS: [Kernels; 2] = [Kernels::CpuFused, Kernels::Generic];
const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_7;

/// One member of an MLP in f64: `layers[l] = (w[in][out], b[out])`.
#[derive(Clone)]
struct RefNet {
    layers: Vec<(Vec<Vec<f64>>, Vec<f64>)>,
    act: Activation,
}

impl RefNet {
    fn forward(&self, x: &[f64]) -> Vec<f64> {
        let mut h = x.to_vec();
        for (l, (w, b)) in self.layers.iter().enumerate() {
            let mut z = b.clone();
            for (i, &hi) in h.iter().enumerate() {
                for (j, zj) in z.iter_mut().enumerate() {
                    *zj += hi * w[i][j];
                }
            }
            if l + 1 < self.layers.len() {
                for zj in &mut z {
                    *zj = match self.act {
                        Activation::Relu => zj.max(0.0),
                        Activation::Tanh => zj.tanh(),
                    };
                }
            }
            h = z;
        }
        h
    }

    /// All parameters as one flat list (in `[w0, b0, w1, b1, ...]`, row-major), for finite
    /// differences.
    fn flat(&self) -> Vec<f64> {
        let mut v = Vec::new();
        for (w, b) in &self.layers {
            v.extend(w.iter().flatten());
            v.extend(b);
        }
        v
    }

    fn set_flat(&mut self, v: &[f64]) {
        let mut k = 0;
        for (w, b) in &mut self.layers {
            for row in w.iter_mut() {
                for x in row.iter_mut() {
                    *x = v[k];
                    k += 1;
                }
            }
            for x in b.iter_mut() {
                *x = v[k];
                k += 1;
            }
        }
    }
}

/// Builds an `Mlp` from per-member reference nets (weights rounded to f32) and returns the
/// reference nets holding exactly those f32 values.
fn build(nets: &[RefNet], kernels: Kernels) -> (Mlp, Vec<RefNet>) {
    let dev = Device::Cpu;
    let m = nets.len();
    let mut layers = Vec::new();
    for l in 0..nets[0].layers.len() {
        let (fi, fo) = (nets[0].layers[l].0.len(), nets[0].layers[l].1.len());
        let w: Vec<f32> = nets.iter().flat_map(|n| n.layers[l].0.iter().flatten().map(|&x| x as f32)).collect();
        let b: Vec<f32> = nets.iter().flat_map(|n| n.layers[l].1.iter().map(|&x| x as f32)).collect();
        layers.push(Dense {
            weight: Tensor::from_vec(w, (m, fi, fo), &dev).unwrap(),
            bias: Tensor::from_vec(b, (m, 1, fo), &dev).unwrap(),
        });
    }
    let rounded = nets
        .iter()
        .map(|n| {
            let mut r = n.clone();
            let f: Vec<f64> = n.flat().iter().map(|&x| x as f32 as f64).collect();
            r.set_flat(&f);
            r
        })
        .collect();
    (Mlp::from_layers(layers, nets[0].act, kernels).unwrap(), rounded)
}

/// Gradients from the library in the reference nets' flat order, per member.
fn grads_flat(g: &MlpGrads, members: usize) -> Vec<Vec<f64>> {
    (0..members)
        .map(|m| {
            let mut v = Vec::new();
            for (w, b) in g.weight.iter().zip(&g.bias) {
                v.extend(w.get(m).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|&x| x as f64));
                v.extend(b.get(m).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|&x| x as f64));
            }
            v
        })
        .collect()
}

/// A deterministic pseudo-random net with sizes `sizes`.
fn random_net(sizes: &[usize], act: Activation, seed: u64) -> RefNet {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut next = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((s >> 33) as f64 / (1u64 << 31) as f64) * 2.0 - 1.0
    };
    let layers = sizes
        .windows(2)
        .map(|w| {
            let scale = 1.2 / (w[0] as f64).sqrt();
            let wm = (0..w[0]).map(|_| (0..w[1]).map(|_| next() * scale).collect()).collect();
            let b = (0..w[1]).map(|_| next() * 0.3).collect();
            (wm, b)
        })
        .collect();
    RefNet { layers, act }
}

fn tensor(v: &[f64], shape: &[usize]) -> Tensor {
    let v: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn vec1(t: &Tensor) -> Vec<f64> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|&x| x as f64).collect()
}

/// The reference squashed-Gaussian sample: `(action, log_prob)` for one row.
fn ref_sample(head: &[f64], eps: &[f64], lo: f64, hi: f64) -> (Vec<f64>, f64) {
    let a_dim = eps.len();
    let mut a = vec![0.0; a_dim];
    let mut logp = 0.0;
    for j in 0..a_dim {
        let ls = head[a_dim + j].clamp(lo, hi);
        let u = head[j] + ls.exp() * eps[j];
        a[j] = u.tanh();
        // Change of variables written the naive way (fine in f64 for moderate u).
        logp += -0.5 * eps[j] * eps[j] - ls - LN_SQRT_2PI - (1.0 - u.tanh().powi(2)).ln();
    }
    (a, logp)
}

struct Tiny {
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f64>,
    action: Vec<f64>,
    reward: Vec<f64>,
    next_obs: Vec<f64>,
    terminated: Vec<f64>,
    eps: Vec<f64>,
}

impl Tiny {
    fn rows(&self) -> usize {
        self.reward.len()
    }

    fn batch(&self) -> Batch {
        let b = self.rows();
        Batch {
            obs: tensor(&self.obs, &[b, self.obs_dim]),
            action: tensor(&self.action, &[b, self.act_dim]),
            reward: tensor(&self.reward, &[b]),
            next_obs: tensor(&self.next_obs, &[b, self.obs_dim]),
            terminated: tensor(&self.terminated, &[b]),
        }
    }

    fn row<'a>(&self, v: &'a [f64], b: usize, w: usize) -> &'a [f64] {
        &v[b * w..(b + 1) * w]
    }
}

fn tiny_batch() -> Tiny {
    Tiny {
        obs_dim: 1,
        act_dim: 1,
        obs: vec![0.5, -1.0, 0.25],
        action: vec![0.3, -0.7, 0.9],
        reward: vec![1.0, -0.5, 0.25],
        next_obs: vec![0.2, 0.8, -0.6],
        // Row 1 is terminal: no bootstrap there.
        terminated: vec![0.0, 1.0, 0.0],
        eps: vec![0.4, -1.2, 2.0],
    }
}

/// Fixed tiny networks: actor 1 -> 2 -> (mean, log_std); twin critics 2 -> 2 -> 1.
fn tiny_nets(act: Activation) -> (RefNet, [RefNet; 2], [RefNet; 2]) {
    let actor = RefNet {
        layers: vec![
            (vec![vec![0.5, -1.0]], vec![0.1, 0.2]),
            (vec![vec![0.3, 0.2], vec![-0.4, 0.1]], vec![0.05, -0.3]),
        ],
        act,
    };
    let q0 = RefNet {
        layers: vec![(vec![vec![0.2, -0.5], vec![0.7, 0.3]], vec![0.0, 0.1]), (vec![vec![1.0], vec![-0.6]], vec![0.2])],
        act,
    };
    let q1 = RefNet {
        layers: vec![(vec![vec![-0.3, 0.4], vec![0.5, -0.2]], vec![0.05, -0.05]), (vec![vec![0.8], vec![0.9]], vec![-0.1])],
        act,
    };
    let t0 = RefNet {
        layers: vec![(vec![vec![0.25, -0.4], vec![0.6, 0.35]], vec![0.02, 0.08]), (vec![vec![0.9], vec![-0.5]], vec![0.15])],
        act,
    };
    let t1 = RefNet {
        layers: vec![(vec![vec![-0.2, 0.45], vec![0.55, -0.25]], vec![0.04, -0.02]), (vec![vec![0.7], vec![1.0]], vec![-0.05])],
        act,
    };
    (actor, [q0, q1], [t0, t1])
}

const LO: f64 = -5.0;
const HI: f64 = 2.0;

#[test]
fn critic_target_and_losses_match_hand_computed_values() {
    for act in [Activation::Relu, Activation::Tanh] {
        for k in KERNELS {
            let d = tiny_batch();
            let (actor_ref, critic_ref, target_ref) = tiny_nets(act);
            let (amlp, actor_r) = build(&[actor_ref], k);
            let (cmlp, critic_r) = build(&critic_ref, k);
            let (tmlp, target_r) = build(&target_ref, k);
            let actor = Actor::from_mlp(amlp, 1, LO, HI).unwrap();
            let critic = Critic::from_mlp(cmlp, 1, 1).unwrap();
            let target = Critic::from_mlp(tmlp, 1, 1).unwrap();
            let batch = d.batch();
            let eps = tensor(&d.eps, &[d.rows(), 1]);
            let (alpha, gamma) = (0.3, 0.9);

            // y = r + gamma (1 - d) (min_i Qbar_i(s', a') - alpha log pi(a'|s'))
            let mut y_ref = vec![];
            for b in 0..d.rows() {
                let s2 = d.row(&d.next_obs, b, 1);
                let (a2, logp2) = ref_sample(&actor_r[0].forward(s2), d.row(&d.eps, b, 1), LO, HI);
                let inp = [s2[0], a2[0]];
                let qmin = target_r[0].forward(&inp)[0].min(target_r[1].forward(&inp)[0]);
                y_ref.push(d.reward[b] + gamma * (1.0 - d.terminated[b]) * (qmin - alpha * logp2));
            }
            assert_eq!(y_ref[1], d.reward[1], "terminal row bootstraps nothing");
            let y = critic_target(&actor, &target, &batch, &eps, alpha, gamma).unwrap();
            for (g, e) in vec1(&y).iter().zip(&y_ref) {
                assert!((g - e).abs() < 1e-5, "{act:?} {k:?}: target {g} vs {e}");
            }

            // J_Q = 1/2 sum_i mean_b (Q_i(s, a) - y)^2
            let (mut jq, mut qsum) = (0.0, 0.0);
            for b in 0..d.rows() {
                let inp = [d.obs[b], d.action[b]];
                for q in &critic_r {
                    let v = q.forward(&inp)[0];
                    jq += 0.5 * (v - y_ref[b]).powi(2) / d.rows() as f64;
                    qsum += v;
                }
            }
            let c = critic_loss(&critic, &batch, &tensor(&y_ref, &[d.rows()])).unwrap();
            assert!((c.loss as f64 - jq).abs() < 1e-5, "{act:?} {k:?}: critic loss {} vs {jq}", c.loss);
            let q_mean = qsum / (2 * d.rows()) as f64;
            assert!((c.q_mean as f64 - q_mean).abs() < 1e-5);

            // J_pi = mean_b (alpha log pi(a|s) - min_i Q_i(s, a)), a = tanh(mean + std eps)
            let (mut jpi, mut lp_mean) = (0.0, 0.0);
            for b in 0..d.rows() {
                let s = d.row(&d.obs, b, 1);
                let (a, logp) = ref_sample(&actor_r[0].forward(s), d.row(&d.eps, b, 1), LO, HI);
                let inp = [s[0], a[0]];
                let qmin = critic_r[0].forward(&inp)[0].min(critic_r[1].forward(&inp)[0]);
                jpi += (alpha * logp - qmin) / d.rows() as f64;
                lp_mean += logp / d.rows() as f64;
            }
            let a = actor_loss(&actor, &critic, &batch.obs, &eps, alpha).unwrap();
            assert!((a.loss as f64 - jpi).abs() < 1e-5, "{act:?} {k:?}: actor loss {} vs {jpi}", a.loss);
            assert!((a.log_prob_mean as f64 - lp_mean).abs() < 1e-5);
        }
    }
}

#[test]
fn alpha_loss_matches_hand_computed_values_and_points_toward_the_target() {
    // J = -log_alpha (mean log pi + Hbar); dJ/dlog_alpha = -(mean log pi + Hbar)
    let l = alpha_loss(0.5, -1.5, -2.0);
    assert!((l.grad - 3.5).abs() < 1e-6, "{l:?}");
    assert!((l.loss - 1.75).abs() < 1e-6, "{l:?}");
    // Entropy 1.5 above the target -2: the gradient is positive, so descent lowers alpha.
    assert!(alpha_loss(0.0, -1.5, -2.0).grad > 0.0);
    // Entropy below the target 3: alpha goes up.
    assert!(alpha_loss(0.0, -1.5, 3.0).grad < 0.0);
}

/// Central finite differences of `f` at `x`.
fn fd(x: &[f64], h: f64, mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
    let mut g = vec![0.0; x.len()];
    let mut xp = x.to_vec();
    for i in 0..x.len() {
        xp[i] = x[i] + h;
        let fp = f(&xp);
        xp[i] = x[i] - h;
        let fm = f(&xp);
        xp[i] = x[i];
        g[i] = (fp - fm) / (2.0 * h);
    }
    g
}

fn assert_close(got: &[f64], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-3);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 2e-4 * scale + 1e-3 * w.abs(),
            "{what}: element {i}: analytic {g} vs finite difference {w} (scale {scale})"
        );
    }
}

/// A small random problem: obs 3, act 2, batch 6, hidden [5, 4] or, with `wide`, batch 19 and
/// hidden [70, 5] (the CPU kernels work in blocks of 64 columns plus a remainder).
fn problem(act: Activation, seed: u64, wide: bool) -> (RefNet, [RefNet; 2], Tiny) {
    // Wide also takes 19 rows: the weight-gradient kernel goes 8 rows at a time.
    let (o, a, b) = (3, 2, if wide { 19 } else { 6 });
    let (h1, h2) = if wide { (70, 5) } else { (5, 4) };
    let actor = random_net(&[o, h1, h2, 2 * a], act, seed);
    let q = [random_net(&[o + a, h1, h2, 1], act, seed + 1), random_net(&[o + a, h1, h2, 1], act, seed + 2)];
    let mut r = random_net(&[1, b * 4], act, seed + 3).layers[0].1.clone();
    let mut take = |n: usize| r.drain(..n).collect::<Vec<f64>>();
    let mut d = Tiny {
        obs_dim: o,
        act_dim: a,
        obs: take(b * o).iter().map(|x| 3.0 * x).collect(),
        action: vec![],
        reward: vec![],
        next_obs: vec![],
        terminated: vec![0.0; b],
        eps: vec![],
    };
    d.action = random_net(&[1, b * a], act, seed + 4).layers[0].1.iter().map(|x| x * 2.0).collect();
    d.reward = random_net(&[1, b], act, seed + 5).layers[0].1.clone();
    d.next_obs = d.obs.iter().rev().copied().collect();
    d.eps = random_net(&[1, b * a], act, seed + 6).layers[0].1.iter().map(|x| 5.0 * x).collect();
    (actor, q, d)
}

#[test]
fn actor_loss_gradients_match_finite_differences() {
    for (act, wide) in [(Activation::Tanh, false), (Activation::Relu, false), (Activation::Relu, true), (Activation::Tanh, true)] {
        for k in KERNELS {
            let (actor_ref, q_ref, d) = problem(act, 11, wide);
            // Tight log-std bounds so that some entries are clamped (zero gradient there).
            let (lo, hi) = (-0.2, 0.15);
            let (amlp, actor_r) = build(&[actor_ref], k);
            let (cmlp, critic_r) = build(&q_ref, k);
            let actor = Actor::from_mlp(amlp, d.act_dim, lo, hi).unwrap();
            let critic = Critic::from_mlp(cmlp, d.obs_dim, d.act_dim).unwrap();
            let alpha = 0.7;
            let batch = d.batch();
            let eps = tensor(&d.eps, &[d.rows(), d.act_dim]);
            let got = actor_loss(&actor, &critic, &batch.obs, &eps, alpha).unwrap();
            let loss = |p: &[f64]| {
                let mut net = actor_r[0].clone();
                net.set_flat(p);
                let mut j = 0.0;
                for b in 0..d.rows() {
                    let s = d.row(&d.obs, b, d.obs_dim);
                    let (a, logp) = ref_sample(&net.forward(s), d.row(&d.eps, b, d.act_dim), lo, hi);
                    let inp: Vec<f64> = s.iter().chain(&a).copied().collect();
                    let qmin = critic_r[0].forward(&inp)[0].min(critic_r[1].forward(&inp)[0]);
                    j += (alpha * logp - qmin) / d.rows() as f64;
                }
                j
            };
            let want = fd(&actor_r[0].flat(), 1e-6, loss);
            assert!((loss(&actor_r[0].flat()) - got.loss as f64).abs() < 1e-5);
            assert_close(&grads_flat(&got.grads, 1)[0], &want, &format!("actor gradient {act:?} {k:?} wide {wide}"));
        }
    }
}

#[test]
fn critic_loss_gradients_match_finite_differences() {
    for (act, wide) in [(Activation::Tanh, false), (Activation::Relu, false), (Activation::Relu, true), (Activation::Tanh, true)] {
        for k in KERNELS {
            let (_, q_ref, d) = problem(act, 23, wide);
            let (cmlp, critic_r) = build(&q_ref, k);
            let critic = Critic::from_mlp(cmlp, d.obs_dim, d.act_dim).unwrap();
            let y: Vec<f64> = d.reward.iter().map(|r| 2.0 * r + 0.3).collect();
            let got = critic_loss(&critic, &d.batch(), &tensor(&y, &[d.rows()])).unwrap();
            let got_flat = grads_flat(&got.grads, 2);
            for m in 0..2 {
                let loss = |p: &[f64]| {
                    let mut net = critic_r[m].clone();
                    net.set_flat(p);
                    let mut j = 0.0;
                    for b in 0..d.rows() {
                        let inp: Vec<f64> =
                            d.row(&d.obs, b, d.obs_dim).iter().chain(d.row(&d.action, b, d.act_dim)).copied().collect();
                        j += 0.5 * (net.forward(&inp)[0] - y[b]).powi(2) / d.rows() as f64;
                    }
                    j
                };
                let want = fd(&critic_r[m].flat(), 1e-6, loss);
                assert_close(&got_flat[m], &want, &format!("critic {m} gradient {act:?} {k:?} wide {wide}"));
            }
        }
    }
}

#[test]
fn selected_and_dense_action_gradients_agree() {
    // The CPU path runs each row back through the twin it took the minimum from; the generic
    // path runs both with a zero gradient on the other. Same numbers.
    for (act, wide) in [(Activation::Relu, false), (Activation::Tanh, false), (Activation::Relu, true)] {
        let (actor_ref, q_ref, d) = problem(act, 5, wide);
        let eps = tensor(&d.eps, &[d.rows(), d.act_dim]);
        let mut out = vec![];
        for k in KERNELS {
            let (amlp, _) = build(std::slice::from_ref(&actor_ref), k);
            let (cmlp, _) = build(&q_ref, k);
            let actor = Actor::from_mlp(amlp, d.act_dim, -5.0, 2.0).unwrap();
            let critic = Critic::from_mlp(cmlp, d.obs_dim, d.act_dim).unwrap();
            let l = actor_loss(&actor, &critic, &d.batch().obs, &eps, 0.2).unwrap();
            out.push(grads_flat(&l.grads, 1).remove(0));
        }
        for (a, b) in out[0].iter().zip(&out[1]) {
            assert!((a - b).abs() < 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }
}

#[test]
fn losses_over_row_blocks_equal_the_whole_batch() {
    use cspr::sac::losses::{actor_loss_chunked, critic_loss_chunked, critic_step_split, critic_target_chunked, RowSplit};
    for k in KERNELS {
        let (actor_ref, q_ref, d) = problem(Activation::Relu, 31, true); // 19 rows
        let (amlp, _) = build(std::slice::from_ref(&actor_ref), k);
        let (cmlp, _) = build(&q_ref, k);
        let (tmlp, _) = build(&q_ref, k);
        let actor = Actor::from_mlp(amlp, d.act_dim, -3.0, 1.0).unwrap();
        let critic = Critic::from_mlp(cmlp, d.obs_dim, d.act_dim).unwrap();
        let target = Critic::from_mlp(tmlp, d.obs_dim, d.act_dim).unwrap();
        let batch = d.batch();
        let eps = tensor(&d.eps, &[d.rows(), d.act_dim]);
        let y = critic_target(&actor, &target, &batch, &eps, 0.4, 0.95).unwrap();
        let c = critic_loss(&critic, &batch, &y).unwrap();
        let a = actor_loss(&actor, &critic, &batch.obs, &eps, 0.4).unwrap();
        for chunk in [1, 7, 8, 19, 100] {
            let yc = critic_target_chunked(&actor, &target, &batch, &eps, 0.4, 0.95, chunk).unwrap();
            assert_eq!(vec1(&y), vec1(&yc), "rows are independent: identical targets");
            let cc = critic_loss_chunked(&critic, &batch, &y, chunk).unwrap();
            let ac = actor_loss_chunked(&actor, &critic, &batch.obs, &eps, 0.4, chunk).unwrap();
            // The learner's fused pass (targets and loss block by block) is the two calls exactly.
            let fused = critic_step_split(&actor, &target, &critic, &batch, &eps, 0.4, 0.95, &RowSplit::blocks(chunk)).unwrap();
            assert_eq!((fused.loss, fused.q_mean), (cc.loss, cc.q_mean), "chunk {chunk}");
            assert_eq!(grads_flat(&fused.grads, 2), grads_flat(&cc.grads, 2), "chunk {chunk}");
            assert!((c.loss - cc.loss).abs() < 1e-5 * (1.0 + c.loss.abs()));
            assert!((c.q_mean - cc.q_mean).abs() < 1e-5);
            assert!((a.loss - ac.loss).abs() < 1e-5 * (1.0 + a.loss.abs()));
            assert!((a.log_prob_mean - ac.log_prob_mean).abs() < 1e-5);
            for (g, h) in [(&c.grads, &cc.grads), (&a.grads, &ac.grads)] {
                let (x, y) = (grads_flat(g, g.weight[0].dims()[0]), grads_flat(h, h.weight[0].dims()[0]));
                for (u, v) in x.iter().flatten().zip(y.iter().flatten()) {
                    assert!((u - v).abs() < 1e-5 * (1.0 + u.abs()), "{k:?} chunk {chunk}: {u} vs {v}");
                }
            }
        }
    }
}
