//! The native MLP (`nn::native`) against the candle MLP it copies: outputs, input gradients and
//! parameter gradients summed over several passes, within f32 tolerance, on several shapes
//! (narrow and wide first layers and heads, one to three layers, relu and tanh), passes run
//! back out of order; and a pass recomputed alone gives the same bits (a pure function).
use candle_core::{Device, Tensor};
use cspr::config::Activation;
use cspr::nn::native::{NativeMlp, NativeTape};
use cspr::nn::{Kernels, Mlp, MlpGrads, StateSource};
use rand::{Rng, SeedableRng};

fn mlp(sizes: &[usize], act: Activation, seed: u64) -> Mlp {
    let src = StateSource::Fresh { seed, aliases: Vec::new() };
    let vb = src.var_builder(&Device::Cpu);
    let net = Mlp::new(&vb.pp("net"), sizes, 1, act, Kernels::CpuFused).unwrap();
    net
}

fn uniform(n: usize, scale: f32, rng: &mut rand_chacha::ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

/// Largest |a - b| over 1 + largest |b|.
fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())) as f64;
    a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).fold(0.0, f64::max) / (1.0 + scale)
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// `passes` forward passes of `rows` rows, backward in reverse order with random output
/// gradients on the first `out_cols` outputs: native against candle.
fn compare(sizes: &[usize], act: Activation, rows: usize, out_cols: usize, passes: usize, seed: u64) {
    let net = mlp(sizes, act, seed);
    let native = NativeMlp::from_mlp(&net).unwrap();
    let (n_in, n_out) = (sizes[0], *sizes.last().unwrap());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 1000);
    let xs: Vec<Vec<f32>> = (0..passes).map(|_| uniform(rows * n_in, 2.0, &mut rng)).collect();
    let gs: Vec<Vec<f32>> = (0..passes).map(|_| uniform(rows * out_cols, 1.0, &mut rng)).collect();
    let mut tape = NativeTape::default();
    tape.reset(&native, rows, out_cols, passes);
    let mut candle_grads: Option<MlpGrads> = None;
    let mut candle_tapes = Vec::new();
    for (p, x) in xs.iter().enumerate() {
        let mut out = vec![0f32; rows * out_cols];
        native.forward(x, rows, out_cols, &mut tape, &mut out);
        let xt = Tensor::from_vec(x.clone(), (rows, n_in), &Device::Cpu).unwrap();
        let (y, t) = net.forward_taped(&xt).unwrap();
        let y = flat(&y);
        let want: Vec<f32> = (0..rows).flat_map(|r| y[r * n_out..r * n_out + out_cols].to_vec()).collect();
        let e = rel_err(&out, &want);
        assert!(e < 1e-5, "{sizes:?} pass {p}: output error {e:.2e}");
        candle_tapes.push(t);
    }
    assert_eq!(tape.passes(), passes);
    for p in (0..passes).rev() {
        let mut d_in = vec![0f32; rows * n_in];
        native.backward(&mut tape, p, &gs[p], &mut d_in);
        let mut d_full = vec![0f32; rows * n_out];
        for r in 0..rows {
            d_full[r * n_out..r * n_out + out_cols].copy_from_slice(&gs[p][r * out_cols..(r + 1) * out_cols]);
        }
        let d = Tensor::from_vec(d_full, (1, rows, n_out), &Device::Cpu).unwrap();
        let (g, dx) = net.backward(&candle_tapes[p], &d, true, Some(0..n_in)).unwrap();
        let e = rel_err(&d_in, &flat(&dx.unwrap()));
        assert!(e < 1e-5, "{sizes:?} pass {p}: input gradient error {e:.2e}");
        candle_grads = Some(match candle_grads {
            None => g.unwrap(),
            Some(acc) => acc.add(&g.unwrap(), Kernels::CpuFused).unwrap(),
        });
    }
    let got = native.param_grads(&tape);
    let want = candle_grads.unwrap().flat();
    assert_eq!(got.len(), want.len());
    for (i, (a, b)) in got.iter().zip(&want).enumerate() {
        let e = rel_err(a, &flat(b));
        assert!(e < 1e-5, "{sizes:?}: parameter gradient {i} error {e:.2e}");
    }
    // Columns past out_cols have no gradient at all.
    let last = got.len() - 2;
    let fan_in = sizes[sizes.len() - 2];
    for i in 0..fan_in {
        assert!(got[last][i * n_out + out_cols..(i + 1) * n_out].iter().all(|&v| v == 0.0));
    }
    assert!(got[last + 1][out_cols..].iter().all(|&v| v == 0.0));
}

#[test]
fn apg_actor_shape_relu() {
    // The paper robot's APG actor: 8 observations, [128, 128], mean and log-std of 2 actions.
    compare(&[8, 128, 128, 4], Activation::Relu, 16, 2, 5, 1);
    compare(&[8, 128, 128, 4], Activation::Relu, 64, 2, 3, 2);
}

#[test]
fn narrow_and_wide_layers_tanh() {
    compare(&[12, 64, 64, 16], Activation::Tanh, 7, 8, 4, 3);
    // A first layer too wide for the narrow loop, a head wider than it too.
    compare(&[40, 48, 80], Activation::Tanh, 9, 70, 3, 4);
    compare(&[6, 33, 17, 5, 10], Activation::Relu, 5, 10, 3, 5);
}

#[test]
fn one_layer() {
    compare(&[8, 6], Activation::Relu, 4, 3, 2, 6);
}

/// The same rows give the same bits whatever else the tape holds (a pure function of the
/// parameters and the inputs).
#[test]
fn a_pass_is_a_pure_function_of_its_rows() {
    let net = mlp(&[8, 128, 128, 4], Activation::Relu, 7);
    let native = NativeMlp::from_mlp(&net).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let x = uniform(16 * 8, 1.0, &mut rng);
    let other = uniform(16 * 8, 1.0, &mut rng);
    let g = uniform(16 * 2, 1.0, &mut rng);
    let run = |passes: &[&[f32]]| {
        let mut tape = NativeTape::default();
        tape.reset(&native, 16, 2, passes.len());
        let mut out = vec![0f32; 32];
        for p in passes {
            native.forward(p, 16, 2, &mut tape, &mut out);
        }
        let mut d_in = vec![0f32; 16 * 8];
        native.backward(&mut tape, passes.len() - 1, &g, &mut d_in);
        (out, d_in)
    };
    let alone = run(&[&x]);
    let after = run(&[&other, &x]);
    assert_eq!(alone, after);
}
