//! The learner: Polyak arithmetic, the temperature, reproducibility, kernel paths, NaN guards,
//! bit-exact checkpoint round trips and resume, malformed files, actor export.
use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use cspr::replay::ReplayBuffer;
use cspr::config::Activation;
use cspr::nn::{Dense, Kernels, Mlp};
use cspr::sac::{Actor, Batch, Learner, SacConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const O: usize = 4;
const A: usize = 2;

/// Small networks; on the CPU the losses run in blocks of 16 rows (the batches here are 16-64).
fn small_cfg() -> SacConfig {
    SacConfig {
        actor_hidden: vec![16, 16],
        critic_hidden: vec![16, 12],
        lr_actor: 1e-3,
        lr_critic: 1e-3,
        lr_alpha: 1e-3,
        cpu_chunk_rows: 16,
        ..Default::default()
    }
}

fn random_batch(rng: &mut ChaCha8Rng, b: usize) -> Batch {
    let dev = Device::Cpu;
    let mut u = |n: usize, lo: f32, hi: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(lo..hi)).collect() };
    let obs = u(b * O, -1.0, 1.0);
    let action = u(b * A, -1.0, 1.0);
    let reward = u(b, -1.0, 1.0);
    let next_obs = u(b * O, -1.0, 1.0);
    let terminated: Vec<f32> = u(b, 0.0, 1.0).iter().map(|&x| if x < 0.2 { 1.0 } else { 0.0 }).collect();
    Batch {
        obs: Tensor::from_vec(obs, (b, O), &dev).unwrap(),
        action: Tensor::from_vec(action, (b, A), &dev).unwrap(),
        reward: Tensor::from_vec(reward, b, &dev).unwrap(),
        next_obs: Tensor::from_vec(next_obs, (b, O), &dev).unwrap(),
        terminated: Tensor::from_vec(terminated, b, &dev).unwrap(),
    }
}

/// Every state tensor as raw bits.
fn state_bits(l: &Learner) -> Vec<(String, Vec<u32>)> {
    l.state_tensors()
        .into_iter()
        .map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()))
        .collect()
}

fn assert_same_state(a: &Learner, b: &Learner) {
    let (sa, sb) = (state_bits(a), state_bits(b));
    assert_eq!(sa.len(), sb.len());
    for ((na, va), (nb, vb)) in sa.iter().zip(&sb) {
        assert_eq!(na, nb);
        assert!(va == vb, "tensor {na} differs");
    }
    assert_eq!(a.updates(), b.updates());
    let (oa, ob) = (a.optimizers(), b.optimizers());
    assert_eq!((oa.0.step, oa.1.step, oa.2.step), (ob.0.step, ob.1.step, ob.2.step));
}

fn mlp(values: &[(Vec<f32>, Vec<f32>)], shapes: &[(usize, usize)], k: Kernels) -> Mlp {
    let layers = values
        .iter()
        .zip(shapes)
        .map(|((w, b), &(i, o))| Dense {
            weight: Tensor::from_vec(w.clone(), (1, i, o), &Device::Cpu).unwrap(),
            bias: Tensor::from_vec(b.clone(), (1, 1, o), &Device::Cpu).unwrap(),
        })
        .collect();
    Mlp::from_layers(layers, Activation::Relu, k).unwrap()
}

#[test]
fn polyak_update_is_the_convex_combination() {
    let shapes = [(2, 3), (3, 1)];
    let t_vals = vec![(vec![1.0, -2.0, 3.0, 0.5, 0.25, -8.0], vec![0.1, 0.2, 0.3]), (vec![1.0, 2.0, 3.0], vec![-1.0])];
    let s_vals = vec![(vec![0.0, 2.0, -3.0, 4.5, 1.25, 8.0], vec![-0.1, 0.6, 0.3]), (vec![-1.0, 0.0, 7.0], vec![3.0])];
    for k in [Kernels::CpuFused, Kernels::Generic] {
        for tau in [0.005f64, 0.25, 1.0, 0.0] {
            let mut target = mlp(&t_vals, &shapes, k);
            let source = mlp(&s_vals, &shapes, k);
            target.polyak_from(&source, tau).unwrap();
            let (keep, take) = ((1.0 - tau) as f32, tau as f32);
            for (l, (tv, sv)) in t_vals.iter().zip(&s_vals).enumerate() {
                let got_w = target.params()[2 * l].flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let got_b = target.params()[2 * l + 1].flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let want_w: Vec<f32> = tv.0.iter().zip(&sv.0).map(|(t, s)| t * keep + s * take).collect();
                let want_b: Vec<f32> = tv.1.iter().zip(&sv.1).map(|(t, s)| t * keep + s * take).collect();
                assert_eq!(got_w, want_w, "{k:?} tau {tau}");
                assert_eq!(got_b, want_b, "{k:?} tau {tau}");
            }
            if tau == 1.0 {
                assert_eq!(target.params()[0].to_vec3::<f32>().unwrap(), source.params()[0].to_vec3::<f32>().unwrap());
            }
            // The source is untouched.
            assert_eq!(source.params()[0].flatten_all().unwrap().to_vec1::<f32>().unwrap(), s_vals[0].0);
        }
    }
}

#[test]
fn target_critics_follow_by_polyak_every_interval() {
    let cfg = SacConfig { target_update_interval: 2, tau: 0.5, ..small_cfg() };
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let target_w = |l: &Learner| l.critic_target().mlp().params()[0].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let critic_w = |l: &Learner| l.critic().mlp().params()[0].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(target_w(&l), critic_w(&l), "targets start as copies");
    for i in 0..4 {
        let before = target_w(&l);
        l.update(&random_batch(&mut rng, 32)).unwrap();
        let (after, c) = (target_w(&l), critic_w(&l));
        if i % 2 == 0 {
            let want: Vec<f32> = before.iter().zip(&c).map(|(t, s)| t * 0.5 + s * 0.5).collect();
            assert_eq!(after, want, "update {i}");
        } else {
            assert_eq!(after, before, "update {i}: no target update");
        }
    }
}

#[test]
fn alpha_moves_toward_the_target_entropy() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let batches: Vec<Batch> = (0..15).map(|_| random_batch(&mut rng, 64)).collect();
    // Default target -dim(A) = -2: the initial policy's entropy is far above, alpha falls.
    let cfg = SacConfig { lr_alpha: 1e-2, ..small_cfg() };
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 3).unwrap();
    assert_eq!(l.target_entropy(), -2.0);
    let mut last = l.alpha().unwrap();
    for b in &batches {
        let s = l.update(b).unwrap();
        assert!(s.entropy > -2.0);
        let a = l.alpha().unwrap();
        assert!(a < last, "alpha {a} did not fall from {last}");
        last = a;
    }
    // A target above any reachable entropy (max 2 ln 2 on [-1, 1]^2): alpha rises.
    let cfg = SacConfig { lr_alpha: 1e-2, target_entropy: Some(3.0), ..small_cfg() };
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 3).unwrap();
    let mut last = l.alpha().unwrap();
    for b in &batches {
        l.update(b).unwrap();
        let a = l.alpha().unwrap();
        assert!(a > last, "alpha {a} did not rise from {last}");
        last = a;
    }
    // Fixed alpha.
    let cfg = SacConfig { auto_alpha: false, alpha_init: 0.2, ..small_cfg() };
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 3).unwrap();
    for b in &batches {
        let s = l.update(b).unwrap();
        assert_eq!(s.alpha_loss, 0.0);
        assert!((s.alpha - 0.2).abs() < 1e-6);
    }
    assert!((l.alpha().unwrap() - 0.2).abs() < 1e-6);
    assert_eq!(l.optimizers().2.step, 0);
}

#[test]
fn the_same_seed_gives_identical_results_and_another_seed_does_not() {
    let cfg = small_cfg();
    let run = |seed: u64| {
        let mut l = Learner::new(O, A, &cfg, &Device::Cpu, seed).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut stats = vec![];
        for _ in 0..5 {
            stats.push(l.update(&random_batch(&mut rng, 48)).unwrap());
        }
        let obs = random_batch(&mut rng, 5).obs;
        let a = l.act(&obs, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        (l, stats, a)
    };
    let (a, sa, aa) = run(17);
    let (b, sb, ab) = run(17);
    assert_same_state(&a, &b);
    assert_eq!(sa, sb);
    assert_eq!(aa, ab);
    let (c, _, ac) = run(18);
    assert_ne!(state_bits(&a)[0].1, state_bits(&c)[0].1);
    assert_ne!(aa, ac);
}

#[test]
fn fused_and_generic_kernels_agree() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let batches: Vec<Batch> = (0..5).map(|_| random_batch(&mut rng, 40)).collect();
    for act in [Activation::Relu, Activation::Tanh] {
        let mut ls: Vec<Learner> = [false, true]
            .iter()
            .map(|&g| Learner::new(O, A, &SacConfig { generic_kernels: g, activation: act, ..small_cfg() }, &Device::Cpu, 8).unwrap())
            .collect();
        assert_eq!(ls[0].kernels(), Kernels::CpuFused);
        assert_eq!(ls[1].kernels(), Kernels::Generic);
        for b in &batches {
            let s0 = ls[0].update(b).unwrap();
            let s1 = ls[1].update(b).unwrap();
            assert!((s0.critic_loss - s1.critic_loss).abs() < 1e-4 * (1.0 + s1.critic_loss.abs()), "{s0:?} {s1:?}");
            assert!((s0.actor_loss - s1.actor_loss).abs() < 1e-4 * (1.0 + s1.actor_loss.abs()), "{s0:?} {s1:?}");
        }
        for ((n, a), (_, b)) in ls[0].state_tensors().iter().zip(ls[1].state_tensors()) {
            let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-3 * scale, "{act:?} {n}: {x} vs {y}");
            }
        }
    }
}

#[test]
fn a_nan_in_the_batch_is_an_error_and_changes_nothing() {
    let cfg = small_cfg();
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 1).unwrap();
    let mut twin = Learner::new(O, A, &cfg, &Device::Cpu, 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let good = random_batch(&mut rng, 16);
    l.update(&good).unwrap();
    twin.update(&good).unwrap();
    let poison = |f: &dyn Fn(&mut Batch)| {
        let mut b = random_batch(&mut ChaCha8Rng::seed_from_u64(7), 16);
        f(&mut b);
        b
    };
    let nan_at = |t: &Tensor, i: usize, v: f32| {
        let mut x = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        x[i] = v;
        Tensor::from_vec(x, t.shape(), t.device()).unwrap()
    };
    let bad = [
        poison(&|b| b.reward = nan_at(&b.reward, 3, f32::NAN)),
        poison(&|b| b.obs = nan_at(&b.obs, 5, f32::INFINITY)),
        poison(&|b| b.next_obs = nan_at(&b.next_obs, 0, f32::NAN)),
        poison(&|b| b.action = nan_at(&b.action, 1, f32::NEG_INFINITY)),
        poison(&|b| b.terminated = nan_at(&b.terminated, 2, f32::NAN)),
    ];
    for b in &bad {
        let e = l.update(b).unwrap_err();
        assert!(format!("{e:#}").contains("non-finite"), "{e:#}");
        assert_same_state(&l, &twin);
    }
    // The failed updates consumed no randomness: both continue identically.
    let next = random_batch(&mut rng, 16);
    assert_eq!(l.update(&next).unwrap(), twin.update(&next).unwrap());
    assert_same_state(&l, &twin);
}

#[test]
fn malformed_given_noise_is_an_error_and_changes_nothing() {
    let cfg = small_cfg();
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 1).unwrap();
    let twin = Learner::new(O, A, &cfg, &Device::Cpu, 1).unwrap();
    let b = random_batch(&mut ChaCha8Rng::seed_from_u64(8), 16);
    let ok = Tensor::zeros((16, A), candle_core::DType::F32, &Device::Cpu).unwrap();
    let mut nan = vec![0f32; 16 * A];
    nan[7] = f32::NAN;
    let bad = [
        (Tensor::zeros((15, A), candle_core::DType::F32, &Device::Cpu).unwrap(), "shape"),
        (Tensor::zeros((16, A + 1), candle_core::DType::F32, &Device::Cpu).unwrap(), "shape"),
        (Tensor::zeros((16, A), candle_core::DType::F64, &Device::Cpu).unwrap(), "f32"),
        (Tensor::from_vec(nan, (16, A), &Device::Cpu).unwrap(), "non-finite"),
    ];
    for (eps, what) in &bad {
        for (pi, next) in [(eps, &ok), (&ok, eps)] {
            let e = l.update_with_noise(&b, pi, next).unwrap_err();
            assert!(format!("{e:#}").contains(what), "{e:#}");
            assert_same_state(&l, &twin);
        }
    }
    l.update_with_noise(&b, &ok, &ok).unwrap();
}

#[test]
fn a_non_finite_loss_is_an_error_and_changes_nothing() {
    let cfg = small_cfg();
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 1).unwrap();
    let twin = Learner::new(O, A, &cfg, &Device::Cpu, 1).unwrap();
    let mut b = random_batch(&mut ChaCha8Rng::seed_from_u64(8), 16);
    // Finite rewards whose squared Bellman error overflows f32.
    b.reward = Tensor::from_vec(vec![3e38f32; 16], 16, &Device::Cpu).unwrap();
    let e = l.update(&b).unwrap_err();
    assert!(format!("{e:#}").contains("critic loss is inf"), "{e:#}");
    assert_same_state(&l, &twin);
    // Wrong shapes are errors too.
    let mut b = random_batch(&mut ChaCha8Rng::seed_from_u64(8), 16);
    b.obs = Tensor::zeros((16, O + 1), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(l.update(&b).is_err());
    assert_same_state(&l, &twin);
}

#[test]
fn save_load_round_trip_is_bit_exact_and_resume_matches_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_cfg();
    let dev = Device::Cpu;
    let fill = |rb: &mut ReplayBuffer, rng: &mut ChaCha8Rng| {
        let b = random_batch(rng, 200);
        let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        rb.push_batch(&v(&b.obs), &v(&b.action), &v(&b.reward), &v(&b.next_obs), &v(&b.terminated)).unwrap();
    };
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    let mut rb = ReplayBuffer::new(300, O, A, &dev, 11).unwrap();
    fill(&mut rb, &mut rng);
    let mut a = Learner::new(O, A, &cfg, &dev, 12).unwrap();
    let obs = random_batch(&mut rng, 3).obs;
    for _ in 0..3 {
        a.update(&rb.sample(32).unwrap()).unwrap();
        a.act(&obs, false).unwrap();
    }
    let (lp, rp) = (dir.path().join("learner.safetensors"), dir.path().join("replay.safetensors"));
    a.save(&lp).unwrap();
    rb.save(&rp).unwrap();
    let mut b = Learner::load(&lp, &cfg, &dev).unwrap();
    let mut rb2 = ReplayBuffer::load(&rp, &dev).unwrap();
    assert_same_state(&a, &b);
    // Continue both, inserting the same new data into both buffers.
    let mut rng2 = rng.clone();
    for i in 0..4 {
        if i == 2 {
            fill(&mut rb, &mut rng);
            fill(&mut rb2, &mut rng2);
        }
        let sa = a.update(&rb.sample(32).unwrap()).unwrap();
        let sb = b.update(&rb2.sample(32).unwrap()).unwrap();
        assert_eq!(sa, sb);
        let xa = a.act(&obs, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let xb = b.act(&obs, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(xa, xb);
    }
    assert_same_state(&a, &b);
    // Saving again gives the same bytes from both.
    let (p1, p2) = (dir.path().join("a.safetensors"), dir.path().join("b.safetensors"));
    a.save(&p1).unwrap();
    b.save(&p2).unwrap();
    let (f1, f2) = (std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
    let t1 = safetensors::SafeTensors::deserialize(&f1).unwrap();
    let t2 = safetensors::SafeTensors::deserialize(&f2).unwrap();
    let mut names = t1.names();
    names.sort();
    assert_eq!(names.len(), t2.names().len());
    for n in names {
        assert_eq!(t1.tensor(n).unwrap().data(), t2.tensor(n).unwrap().data(), "{n}");
    }
}

/// Replaces a tensor (by name and shape) with zeros of another dtype or shape.
type Edit = dyn Fn(&str, &[usize]) -> Option<(safetensors::Dtype, Vec<usize>)>;

fn write_file(path: &Path, bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn malformed_or_mismatched_checkpoints_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let l = Learner::new(O, A, &cfg, &dev, 1).unwrap();
    let good = dir.path().join("good.safetensors");
    l.save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let err = |p: &Path, c: &SacConfig| -> String {
        match Learner::load(p, c, &dev) {
            Ok(_) => panic!("{} loaded", p.display()),
            Err(e) => format!("{e:#}"),
        }
    };
    // Missing file, garbage, truncations at many points.
    assert!(err(&dir.path().join("nope.safetensors"), &cfg).contains("nope.safetensors"));
    let p = dir.path().join("bad.safetensors");
    write_file(&p, b"not a safetensors file at all");
    err(&p, &cfg);
    for cut in [0, 7, 8, 20, bytes.len() / 2, bytes.len() - 1] {
        write_file(&p, &bytes[..cut]);
        err(&p, &cfg);
    }
    // A header claiming a huge length.
    let mut huge = bytes.clone();
    huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    write_file(&p, &huge);
    err(&p, &cfg);
    // Architecture mismatches.
    let e = err(&good, &SacConfig { actor_hidden: vec![16, 8], ..cfg.clone() });
    assert!(e.contains("hidden"), "{e}");
    let e = err(&good, &SacConfig { activation: Activation::Tanh, ..cfg.clone() });
    assert!(e.contains("activation"), "{e}");
    // An exported actor is not a learner checkpoint.
    let ex = dir.path().join("actor.safetensors");
    l.export_actor(&ex, HashMap::new()).unwrap();
    assert!(err(&ex, &cfg).contains("not a learner checkpoint"));
    // A tensor with the wrong shape or dtype, or missing, under a valid header.
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone();
    let rewrite = |edit: &Edit| -> Vec<u8> {
        let mut owned = vec![];
        for (n, v) in st.tensors() {
            match edit(&n, v.shape()) {
                None => owned.push((n, v.dtype(), v.shape().to_vec(), v.data().to_vec())),
                Some((dt, shape)) => {
                    let nb = shape.iter().product::<usize>() * dt.bitsize() / 8;
                    owned.push((n, dt, shape, vec![0u8; nb]));
                }
            }
        }
        let views: Vec<(String, safetensors::tensor::TensorView)> = owned
            .iter()
            .map(|(n, dt, s, d)| (n.clone(), safetensors::tensor::TensorView::new(*dt, s.clone(), d).unwrap()))
            .collect();
        safetensors::serialize(views, meta.clone()).unwrap()
    };
    let cases: [(&str, Box<Edit>); 3] = [
        ("shape", Box::new(|n, s| (n == "critic.fc1.weight").then(|| (safetensors::Dtype::F32, vec![s[0], s[1], s[2] + 1])))),
        ("dtype", Box::new(|n, s| (n == "adam.actor.v.actor.fc0.bias").then(|| (safetensors::Dtype::F64, s.to_vec())))),
        ("rng", Box::new(|n, _| (n == "rng.update.seed").then(|| (safetensors::Dtype::U8, vec![31])))),
    ];
    for (what, edit) in cases {
        write_file(&p, &rewrite(&*edit));
        let e = err(&p, &cfg);
        assert!(e.contains("expected"), "{what}: {e}");
    }
    // A missing tensor.
    let owned: Vec<_> = st.tensors().into_iter().filter(|(n, _)| n != "log_alpha").collect();
    write_file(&p, &safetensors::serialize(owned, meta.clone()).unwrap());
    assert!(err(&p, &cfg).contains("log_alpha missing"));
    // Random corruption anywhere (mostly the header): an error or a load, never a panic.
    let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    for i in 0..300 {
        let mut b = bytes.clone();
        for _ in 0..1 + i % 3 {
            let at = if i % 4 == 0 { rng.random_range(0..b.len()) } else { rng.random_range(0..header) };
            b[at] ^= 1 << rng.random_range(0..8);
        }
        write_file(&p, &b);
        let _ = Learner::load(&p, &cfg, &dev);
        let _ = ReplayBuffer::load(&p, &dev);
        let _ = Actor::load_exported(&p, &dev);
    }
}

#[test]
fn exported_actor_loads_and_acts_identically() {
    let dir = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    let mut l = Learner::new(O, A, &small_cfg(), &dev, 2).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..3 {
        l.update(&random_batch(&mut rng, 16)).unwrap();
    }
    let p = dir.path().join("policy.safetensors");
    let mut meta = HashMap::new();
    meta.insert("note".to_string(), "hello".to_string());
    l.export_actor(&p, meta.clone()).unwrap();
    let (actor, got_meta) = Actor::load_exported(&p, &dev).unwrap();
    assert_eq!(got_meta.get("note").map(String::as_str), Some("hello"));
    let obs = random_batch(&mut rng, 7).obs;
    let a = l.actor().deterministic(&obs).unwrap().to_vec2::<f32>().unwrap();
    let b = actor.deterministic(&obs).unwrap().to_vec2::<f32>().unwrap();
    assert_eq!(a, b);
    assert_eq!(l.act(&obs, true).unwrap().to_vec2::<f32>().unwrap(), a);
    // The documented names and [out, in] layouts.
    let bytes = std::fs::read(&p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let shape = |n: &str| st.tensor(n).unwrap().shape().to_vec();
    assert_eq!(shape("actor.fc0.weight"), vec![16, O]);
    assert_eq!(shape("actor.fc0.bias"), vec![16]);
    assert_eq!(shape("actor.fc1.weight"), vec![16, 16]);
    assert_eq!(shape("actor.mean.weight"), vec![A, 16]);
    assert_eq!(shape("actor.mean.bias"), vec![A]);
    assert_eq!(shape("actor.log_std.weight"), vec![A, 16]);
    assert_eq!(shape("actor.log_std.bias"), vec![A]);
    assert_eq!(st.names().len(), 8);
    // Reserved metadata keys are refused; a learner checkpoint is not an actor file.
    let mut bad = HashMap::new();
    bad.insert("cspr.format".to_string(), "x".to_string());
    assert!(l.export_actor(&p, bad).is_err());
    let ck = dir.path().join("learner.safetensors");
    l.save(&ck).unwrap();
    assert!(Actor::load_exported(&ck, &dev).is_err());
    write_file(&ck, b"garbage");
    assert!(Actor::load_exported(&ck, &dev).is_err());
}

#[test]
fn act_gives_bounded_seeded_actions() {
    let dev = Device::Cpu;
    let mut l = Learner::new(O, A, &small_cfg(), &dev, 2).unwrap();
    let obs = random_batch(&mut ChaCha8Rng::seed_from_u64(1), 50).obs;
    let a1 = l.act(&obs, false).unwrap();
    let a2 = l.act(&obs, false).unwrap();
    assert_eq!(a1.dims(), &[50, A]);
    let (v1, v2) = (a1.flatten_all().unwrap().to_vec1::<f32>().unwrap(), a2.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    assert!(v1.iter().all(|x| (-1.0..=1.0).contains(x)));
    assert_ne!(v1, v2, "fresh noise on every call");
    let d1 = l.act(&obs, true).unwrap().to_vec2::<f32>().unwrap();
    assert_eq!(d1, l.act(&obs, true).unwrap().to_vec2::<f32>().unwrap());
    assert!(l.act(&Tensor::zeros((3, O + 1), candle_core::DType::F32, &dev).unwrap(), true).is_err());
    let none = l.act(&Tensor::zeros((0, O), candle_core::DType::F32, &dev).unwrap(), false).unwrap();
    assert_eq!(none.dims(), &[0, A]);
    assert_eq!(l.updates(), 0);
}

#[test]
fn updates_split_over_threads_are_deterministic_and_agree_with_one_thread() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let batches: Vec<Batch> = (0..6).map(|_| random_batch(&mut rng, 61)).collect();
    let learner = |threads: usize| {
        let mut l = Learner::new(O, A, &small_cfg(), &Device::Cpu, 4).unwrap();
        l.set_threads(threads).unwrap();
        assert_eq!(l.threads(), threads);
        l
    };
    let (mut one, mut two, mut two_again, mut three) = (learner(1), learner(2), learner(2), learner(3));
    for b in &batches {
        let s1 = one.update(b).unwrap();
        let s2 = two.update(b).unwrap();
        let s2b = two_again.update(b).unwrap();
        three.update(b).unwrap();
        // The same thread count gives the same bits; another only changes the order of the sums.
        assert_eq!(s2, s2b);
        assert!((s1.critic_loss - s2.critic_loss).abs() < 1e-5 * (1.0 + s1.critic_loss.abs()), "{s1:?} {s2:?}");
        assert!((s1.actor_loss - s2.actor_loss).abs() < 1e-5 * (1.0 + s1.actor_loss.abs()), "{s1:?} {s2:?}");
    }
    assert_same_state(&two, &two_again);
    for other in [&two, &three] {
        let mut worst = 0f32;
        for ((n, a), (_, b)) in one.state_tensors().iter().zip(other.state_tensors()) {
            let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let scale = a.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-4 * scale, "{n}: {x} vs {y}");
                worst = worst.max((x - y).abs() / scale);
            }
        }
        // The parts really are summed in another order (not the one-thread path in disguise).
        assert!(worst > 0.0, "{} threads gave exactly the one-thread bits", other.threads());
    }
}

#[test]
fn a_zero_output_init_acts_zero_and_a_delayed_actor_waits_for_the_critics() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let obs = random_batch(&mut rng, 8).obs;
    let det = |l: &Learner| l.actor().deterministic(&obs).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let weights = |m: &Mlp| m.params().iter().map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect::<Vec<_>>();
    let cfg = SacConfig { actor_out_init_scale: 0.0, actor_delay_updates: 3, ..small_cfg() };
    let mut l = Learner::new(O, A, &cfg, &Device::Cpu, 5).unwrap();
    assert!(det(&l).iter().all(|&a| a == 0.0), "the first policy's mean action is exactly 0");
    let alpha0 = l.alpha().unwrap();
    for i in 0..3 {
        let (a, c) = (weights(l.actor().mlp()), weights(l.critic().mlp()));
        let s = l.update(&random_batch(&mut rng, 32)).unwrap();
        assert_eq!(weights(l.actor().mlp()), a, "update {i}: the actor waits");
        assert_ne!(weights(l.critic().mlp()), c, "update {i}: the critics learn");
        assert!(s.actor_loss.is_nan() && s.entropy.is_nan());
        assert_eq!(l.alpha().unwrap(), alpha0, "update {i}: the temperature waits");
    }
    let a = weights(l.actor().mlp());
    l.update(&random_batch(&mut rng, 32)).unwrap();
    assert_ne!(weights(l.actor().mlp()), a, "after the delay the actor learns");
    assert_ne!(l.alpha().unwrap(), alpha0);
    assert!(det(&l).iter().any(|&a| a != 0.0));
    // PyTorch's init (the default) does not start at zero.
    let l = Learner::new(O, A, &small_cfg(), &Device::Cpu, 5).unwrap();
    assert!(det(&l).iter().all(|&a| a != 0.0));
}

/// A tensor of the stable-baselines3 fixture: `{"shape": [...], "data": [...]}`.
fn fixture_tensor(v: &serde_json::Value) -> Tensor {
    let shape: Vec<usize> = v["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
    let data: Vec<f32> = v["data"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
}

fn fixture_tensors(v: &serde_json::Value) -> HashMap<String, Tensor> {
    v.as_object().unwrap().iter().map(|(k, t)| (k.clone(), fixture_tensor(t))).collect()
}

/// Fidelity to the reference implementation: stable-baselines3's `SAC.train`, run by
/// scripts/sb3-update-parity.py on given batches and given policy noise from SB3's own initial
/// networks (the peer's hyperparameters, small networks), and cspr's learner started from the
/// same networks on the same inputs take the same five updates: the same losses and temperature
/// at every update, and the same actor, critics, target critics and log-alpha after the last, on
/// every kernel path. Against SB3 with its log-det's 1e-6 set to 0 (cspr's exact form) they agree
/// to f32 rounding; against SB3 as it is the losses differ by that 1e-6 alone, which shifts
/// log pi by about 1e-6 / (1 - tanh(u)^2) per action dimension (a few 1e-6 here).
#[test]
fn updates_match_stable_baselines3() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("tests/data/sb3_sac_updates.json")).unwrap()).unwrap();
    let sets: Vec<String> = doc["sets"].as_array().unwrap().iter().map(|s| s.as_str().unwrap().to_string()).collect();
    let config = cspr::config::Config::from_file(&root.join(doc["config"].as_str().unwrap()))
        .unwrap()
        .with_overrides(&sets, "the fixture's sets")
        .unwrap();
    let (obs_dim, act_dim) = (doc["obs_dim"].as_u64().unwrap() as usize, doc["act_dim"].as_u64().unwrap() as usize);
    let initial = fixture_tensors(&doc["initial"]);
    let inputs = doc["inputs"].as_array().unwrap();
    let (lr, tau) = (config.sac.lr_actor.max(config.sac.lr_critic) as f32, config.sac.tau as f32);
    // (run, relative tolerance of the losses, of the parameters in units of lr); measured worst:
    // 2.6e-7 and 1.5e-4 against the exact run, 8.0e-6 and 6.0e-4 against SB3 as it is.
    let runs = [("sb3_exact_log_det", 1e-6f32, 1e-3f32), ("sb3", 2e-5, 2e-3)];
    let paths = [("fused", false, 1, 0), ("fused, 2 threads, blocks of 8 rows", false, 2, 8), ("generic", true, 1, 0)];
    for (run, loss_tol, param_tol) in runs {
        let want = fixture_tensors(&doc["runs"][run]["final"]);
        let losses = doc["runs"][run]["losses"].as_array().unwrap();
        for (path_name, generic, threads, chunk) in paths {
            let cfg = SacConfig { generic_kernels: generic, cpu_chunk_rows: chunk, ..config.sac.clone() };
            let mut l = Learner::from_tensors(obs_dim, act_dim, &cfg, &Device::Cpu, &initial, 0).unwrap();
            l.set_threads(threads).unwrap();
            for (k, (u, sb3)) in inputs.iter().zip(losses).enumerate() {
                let batch = Batch {
                    obs: fixture_tensor(&u["obs"]),
                    action: fixture_tensor(&u["action"]),
                    reward: fixture_tensor(&u["reward"]),
                    next_obs: fixture_tensor(&u["next_obs"]),
                    terminated: fixture_tensor(&u["terminated"]),
                };
                let s = l.update_with_noise(&batch, &fixture_tensor(&u["eps_pi"]), &fixture_tensor(&u["eps_next"])).unwrap();
                let got = [("critic_loss", s.critic_loss), ("actor_loss", s.actor_loss), ("alpha", s.alpha), ("alpha_loss", s.alpha_loss)];
                for (name, got) in got {
                    let sb3 = sb3[name].as_f64().unwrap() as f32;
                    let rel = (got - sb3).abs() / sb3.abs().max(1.0);
                    assert!(rel <= loss_tol, "{run}, {path_name}, update {k}: {name} {got} against SB3's {sb3} ({rel:e})");
                }
            }
            let state: HashMap<String, Tensor> = l.state_tensors().into_iter().collect();
            let max_abs = |t: Tensor| t.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            for (name, sb3) in &want {
                let got = state.get(name).unwrap_or_else(|| panic!("no {name} in the learner's state"));
                assert_eq!(got.dims(), sb3.dims(), "{name}");
                let diff = max_abs((got - sb3).unwrap());
                let moved = max_abs((sb3 - &initial[name]).unwrap());
                assert!(diff <= param_tol * lr, "{run}, {path_name}: {name} differs from SB3's by up to {diff:e} (moved by up to {moved:e})");
                // Adam moves a parameter by about lr a step, the targets by tau of the critics' move:
                // each tensor moved far more than the tolerance, so the comparison has teeth.
                let scale = if name.starts_with("critic_target") { tau * lr } else { lr };
                assert!(moved > scale, "{run}: SB3's {name} moved by only {moved:e}");
            }
        }
    }
}
