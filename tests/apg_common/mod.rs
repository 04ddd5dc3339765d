//! The check the APG tests make of a rollout gradient: its directional derivative along a fixed
//! pseudo-random direction over every parameter, against the central difference of the
//! rollout's mean reward along the same direction.
use candle_core::{Device, Tensor};
use cspr::apg::{rollout_gradient, Model};
use cspr::config::ApgConfig;
use cspr::sac::Actor;

/// `(analytic, numeric, grad_norm)`: the gradient's directional derivative along the direction
/// drawn from `seed` (entries uniform in [-1, 1], an LCG), the central difference of the mean
/// reward at half-width `h` along it, and the gradient's norm. The log-std head is in the
/// direction too; its gradient is zero (the rollout uses the mean).
#[allow(clippy::too_many_arguments)]
pub fn directional_derivatives<M: Model>(
    actor: &Actor,
    starts: &[M::State],
    pair_weights: &[f64],
    model: &M,
    apg: &ApgConfig,
    pool: &rayon::ThreadPool,
    seed: u64,
    h: f64,
) -> (f64, f64, f64) {
    let (stats, grads) = rollout_gradient(actor, starts, pair_weights, model, apg, pool).unwrap();
    let params = actor.mlp().params();
    let mut state = seed;
    let dirs: Vec<Tensor> = params
        .iter()
        .map(|p| {
            let v: Vec<f32> = (0..p.elem_count())
                .map(|_| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    ((state >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
                })
                .collect();
            Tensor::from_vec(v, p.dims(), &Device::Cpu).unwrap()
        })
        .collect();
    let analytic: f64 = grads
        .flat()
        .iter()
        .zip(&dirs)
        .map(|(g, d)| f64::from((g * d).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()))
        .sum();
    let shifted = |sign: f64| {
        let p: Vec<Tensor> = params.iter().zip(&dirs).map(|(p, d)| (p + d.affine(sign * h, 0.0).unwrap()).unwrap()).collect();
        let mut mlp = actor.mlp().clone();
        mlp.set_params(p).unwrap();
        let a = Actor::from_mlp(mlp, model.act_dim(), -20.0, 2.0).unwrap();
        rollout_gradient(&a, starts, pair_weights, model, apg, pool).unwrap().0.reward_mean
    };
    let numeric = (shifted(1.0) - shifted(-1.0)) / (2.0 * h);
    (analytic, numeric, stats.grad_norm)
}

/// The assertions every directional check makes: a finite, nonzero gradient, a direction along
/// which the derivative is not degenerate (`|analytic| > min_analytic`), and agreement with the
/// central difference within 2%.
pub fn assert_agrees(name: &str, (analytic, numeric, grad_norm): (f64, f64, f64), min_analytic: f64) {
    assert!(grad_norm > 0.0 && grad_norm.is_finite(), "{name}");
    assert!(analytic.abs() > min_analytic, "{name}: a degenerate direction: {analytic}");
    let rel = (analytic - numeric).abs() / numeric.abs();
    println!("{name}: directional derivative {analytic:.6e}, finite differences {numeric:.6e} (relative {rel:.2e})");
    assert!(rel < 0.02, "{name}: directional derivative {analytic} against finite differences {numeric} (relative error {rel})");
}
