#![allow(clippy::needless_range_loop)]
//! The tanh-Gaussian (paper's eq. 9) log-density against the change of variables in f64 and
//! against a histogram of its own samples.
use candle_core::{Device, Tensor};
use cspr::sac::distribution::SquashedGaussian;
use cspr::nn::Kernels;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_7;

const KERNELS: [Kernels; 2] = [Kernels::CpuFused, Kernels::Generic];

fn dist_k(mean: &[f32], log_std: &[f32], k: Kernels) -> SquashedGaussian {
    let b = mean.len();
    let head: Vec<f32> = mean.iter().zip(log_std).flat_map(|(&m, &s)| [m, s]).collect();
    let head = Tensor::from_vec(head, (b, 2), &Device::Cpu).unwrap();
    SquashedGaussian::with_kernels(&head, 1, -20.0, 2.0, k).unwrap()
}

fn dist(mean: &[f32], log_std: &[f32]) -> SquashedGaussian {
    dist_k(mean, log_std, Kernels::CpuFused)
}

/// `log p_A(a)` for `a = tanh(u)`, `u ~ N(mean, std)`, by the change of variables
/// `p_A(a) = p_U(atanh a) |d atanh(a) / da| = p_U(u) / (1 - a^2)`, in f64.
fn log_density_f64(a: f64, mean: f64, log_std: f64) -> f64 {
    let u = a.atanh();
    let z = (u - mean) / log_std.exp();
    -0.5 * z * z - log_std - LN_SQRT_2PI - (1.0 - a * a).ln()
}

#[test]
fn log_density_matches_change_of_variables_in_f64() {
    for &(mean, log_std) in &[(0.0f64, 0.0f64), (0.3, -0.5), (-1.2, 0.8), (2.0, -2.0), (0.5, 1.5)] {
        let a: Vec<f64> = (-99..=99).map(|i| i as f64 / 100.0).chain([-0.9999, 0.99999, 0.999999]).collect();
        let u: Vec<f32> = a.iter().map(|&a| a.atanh() as f32).collect();
        let n = u.len();
        let d = dist(&vec![mean as f32; n], &vec![log_std as f32; n]);
        let got = d.log_prob_pre_tanh(&Tensor::from_vec(u.clone(), (n, 1), &Device::Cpu).unwrap()).unwrap();
        let got = got.to_vec1::<f32>().unwrap();
        for ((&a, &ui), &g) in a.iter().zip(&u).zip(&got) {
            // Compare at the f32 point actually evaluated.
            let want = log_density_f64((ui as f64).tanh(), mean, log_std);
            let tol = 2e-5 * (1.0 + want.abs());
            assert!((g as f64 - want).abs() < tol, "mean {mean} log_std {log_std} a {a}: {g} vs {want}");
        }
    }
}

#[test]
fn log_density_stays_finite_where_tanh_saturates() {
    // In f32, tanh(u) == 1 for |u| > ~9, so log(1 - tanh(u)^2) would be -inf; the stable form
    // gives the asymptote log(4) - 2|u|.
    let u = [10.0f32, -15.0, 30.0, -60.0];
    let d = dist(&[0.0; 4], &[1.0; 4]);
    let got = d.log_prob_pre_tanh(&Tensor::from_vec(u.to_vec(), (4, 1), &Device::Cpu).unwrap()).unwrap();
    for (&ui, g) in u.iter().zip(got.to_vec1::<f32>().unwrap()) {
        let u = ui as f64;
        let z = u / 1f64.exp();
        let log_jac = 4f64.ln() - 2.0 * u.abs() - 2.0 * (-2.0 * u.abs()).exp().ln_1p();
        let want = -0.5 * z * z - 1.0 - LN_SQRT_2PI - log_jac;
        assert!(g.is_finite(), "u {u}: {g}");
        assert!((g as f64 - want).abs() < 1e-4 * want.abs().max(1.0), "u {u}: {g} vs {want}");
    }
}

#[test]
fn histogram_of_samples_matches_the_density() {
    let n = 400_000;
    let bins = 40;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (&(mean, log_std), k) in [(0.3f32, -0.5f32), (1.2, 0.7), (-0.4, -1.5), (0.3, -0.5)].iter().zip([KERNELS[0], KERNELS[0], KERNELS[0], KERNELS[1]]) {
        let eps: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
        let d = dist_k(&vec![mean; n], &vec![log_std; n], k);
        let s = d.rsample(&Tensor::from_vec(eps, (n, 1), &Device::Cpu).unwrap()).unwrap();
        let actions = s.action.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut counts = vec![0usize; bins];
        for &a in &actions {
            assert!((-1.0..=1.0).contains(&a));
            let k = (((a as f64 + 1.0) / 2.0 * bins as f64) as usize).min(bins - 1);
            counts[k] += 1;
        }
        // The bin probability under the library's density, integrated with the substitution
        // a = tanh(u), da = (1 - tanh(u)^2) du (smooth in u; the last bins reach u = mean + 12 std).
        let width = 2.0 / bins as f64;
        let pts = 200;
        let (lo_u, hi_u) = (mean as f64 - 12.0 * (log_std as f64).exp(), mean as f64 + 12.0 * (log_std as f64).exp());
        let mut us = Vec::new();
        let mut dus = Vec::new();
        for k in 0..bins {
            let a0 = -1.0 + width * k as f64;
            let (u0, u1) = ((a0.atanh()).max(lo_u), ((a0 + width).atanh()).min(hi_u));
            let du = (u1 - u0).max(0.0) / pts as f64;
            for i in 0..pts {
                us.push((u0 + du * (i as f64 + 0.5)) as f32);
                dus.push(du);
            }
        }
        let m = us.len();
        let dd = dist(&vec![mean; m], &vec![log_std; m]);
        let logp = dd.log_prob_pre_tanh(&Tensor::from_vec(us.clone(), (m, 1), &Device::Cpu).unwrap()).unwrap();
        let logp = logp.to_vec1::<f32>().unwrap();
        let log_jac = |u: f64| 4f64.ln() - 2.0 * u.abs() - 2.0 * (-2.0 * u.abs()).exp().ln_1p();
        let mut total = 0.0;
        for k in 0..bins {
            let p: f64 = (k * pts..(k + 1) * pts)
                .map(|i| (logp[i] as f64 + log_jac(us[i] as f64)).exp() * dus[i])
                .sum();
            total += p;
            let expected = p * n as f64;
            let sigma = expected.sqrt().max(1.0);
            let c = counts[k] as f64;
            assert!(
                (c - expected).abs() < 5.0 * sigma + 0.01 * expected,
                "mean {mean} log_std {log_std} bin {k}: {c} samples, density predicts {expected:.1}"
            );
        }
        assert!((total - 1.0).abs() < 2e-3, "density integrates to {total}");
        // And the sample's own log-prob is the density at its action.
        let lp = s.log_prob.to_vec1::<f32>().unwrap();
        for i in (0..n).step_by(997) {
            let a = actions[i] as f64;
            if a.abs() < 0.999 {
                let want = log_density_f64(a, mean as f64, log_std as f64);
                assert!((lp[i] as f64 - want).abs() < 2e-3 * (1.0 + want.abs()), "{} vs {want}", lp[i]);
            }
        }
    }
}

#[test]
fn mode_is_tanh_of_the_mean_and_log_std_is_clamped() {
    let head = Tensor::from_vec(vec![0.5f32, 3.0, -2.0, -30.0], (2, 2), &Device::Cpu).unwrap();
    let d = SquashedGaussian::from_head(&head, 1, -20.0, 2.0).unwrap();
    let mode = d.mode().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(mode, vec![0.5f32.tanh(), (-2.0f32).tanh()]);
    let ls = d.log_std().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(ls, vec![2.0, -20.0]);
}

#[test]
fn fused_and_generic_sampling_agree() {
    // Two action dims, some log-stds beyond the bounds, large |u| included.
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let b = 500;
    let head: Vec<f32> = (0..b * 4).map(|i| { let z: f32 = StandardNormal.sample(&mut rng); z * if i % 4 >= 2 { 3.0 } else { 6.0 } }).collect();
    let head = Tensor::from_vec(head, (b, 4), &Device::Cpu).unwrap();
    let eps: Vec<f32> = (0..b * 2).map(|_| StandardNormal.sample(&mut rng)).collect();
    let eps = Tensor::from_vec(eps, (b, 2), &Device::Cpu).unwrap();
    let da: Vec<f32> = (0..b * 2).map(|_| StandardNormal.sample(&mut rng)).collect();
    let da = Tensor::from_vec(da, (b, 2), &Device::Cpu).unwrap();
    let mut out = vec![];
    for k in KERNELS {
        let d = SquashedGaussian::with_kernels(&head, 2, -2.0, 1.0, k).unwrap();
        let s = d.rsample(&eps).unwrap();
        let g = d.rsample_backward(&s, &da, 0.37).unwrap();
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        out.push((v(&s.action), v(&s.log_prob), v(&g)));
    }
    for (x, y) in [(&out[0].0, &out[1].0), (&out[0].1, &out[1].1), (&out[0].2, &out[1].2)] {
        for (a, b) in x.iter().zip(y) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }
    // Clamped entries get no log-std gradient.
    let g = &out[0].2;
    let h = head.to_vec2::<f32>().unwrap();
    for r in 0..b {
        for j in 0..2 {
            if !(-2.0..=1.0).contains(&h[r][2 + j]) {
                assert_eq!(g[r * 4 + 2 + j], 0.0);
            }
        }
    }
}
