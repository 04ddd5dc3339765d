#![allow(clippy::needless_range_loop)]
//! The replay ring: insertion with wrap-around, uniform seeded sampling of whole transitions,
//! host and device storage agreeing, bit-exact save/load, errors.
use candle_core::Device;
use cspr::replay::{ReplayBuffer, RingStorage};

const O: usize = 3;
const A: usize = 2;

/// `n` transitions whose every value encodes its id: obs = id + 0.1 j, action = -id - 0.01 j,
/// reward = id, next_obs = id + 0.5 + 0.1 j, terminated = id odd.
fn transitions(first: usize, n: usize) -> [Vec<f32>; 5] {
    let ids = first..first + n;
    let obs = ids.clone().flat_map(|i| (0..O).map(move |j| i as f32 + 0.1 * j as f32)).collect();
    let act = ids.clone().flat_map(|i| (0..A).map(move |j| -(i as f32) - 0.01 * j as f32)).collect();
    let rew = ids.clone().map(|i| i as f32).collect();
    let next = ids.clone().flat_map(|i| (0..O).map(move |j| i as f32 + 0.5 + 0.1 * j as f32)).collect();
    let term = ids.map(|i| (i % 2) as f32).collect();
    [obs, act, rew, next, term]
}

fn push(rb: &mut ReplayBuffer, first: usize, n: usize) {
    let [o, a, r, x, t] = transitions(first, n);
    rb.push_batch(&o, &a, &r, &x, &t).unwrap();
}

/// The ids of a sampled batch, checking that every column belongs to the same transition.
fn sampled_ids(rb: &mut ReplayBuffer, b: usize) -> Vec<usize> {
    let batch = rb.sample(b).unwrap();
    assert_eq!(batch.obs.dims(), &[b, O]);
    assert_eq!(batch.action.dims(), &[b, A]);
    assert_eq!(batch.reward.dims(), &[b]);
    assert_eq!(batch.next_obs.dims(), &[b, O]);
    assert_eq!(batch.terminated.dims(), &[b]);
    let r = batch.reward.to_vec1::<f32>().unwrap();
    let o = batch.obs.to_vec2::<f32>().unwrap();
    let a = batch.action.to_vec2::<f32>().unwrap();
    let x = batch.next_obs.to_vec2::<f32>().unwrap();
    let t = batch.terminated.to_vec1::<f32>().unwrap();
    for i in 0..b {
        let id = r[i];
        for j in 0..O {
            assert_eq!(o[i][j], id + 0.1 * j as f32);
            assert_eq!(x[i][j], id + 0.5 + 0.1 * j as f32);
        }
        for j in 0..A {
            assert_eq!(a[i][j], -id - 0.01 * j as f32);
        }
        assert_eq!(t[i], (id as usize % 2) as f32);
    }
    r.iter().map(|&v| v as usize).collect()
}

#[test]
fn ring_wraps_and_keeps_the_newest() {
    for storage in [RingStorage::Host, RingStorage::Device] {
        let mut rb = ReplayBuffer::with_storage(10, O, A, &Device::Cpu, 1, storage).unwrap();
        assert!(rb.is_empty());
        push(&mut rb, 0, 4);
        assert_eq!((rb.len(), rb.position()), (4, 4));
        let ids = sampled_ids(&mut rb, 200);
        assert!(ids.iter().all(|&i| i < 4));
        push(&mut rb, 4, 9); // wraps: ids 3..13 remain
        assert_eq!((rb.len(), rb.position()), (10, 3));
        let ids = sampled_ids(&mut rb, 500);
        assert!(ids.iter().all(|&i| (3..13).contains(&i)), "{ids:?}");
        // More than the capacity at once: only the last 10 stay.
        push(&mut rb, 100, 25);
        assert_eq!((rb.len(), rb.position()), (10, 8));
        let ids = sampled_ids(&mut rb, 500);
        assert!(ids.iter().all(|&i| (115..125).contains(&i)), "{ids:?}");
        for i in 115..125 {
            assert!(ids.contains(&i));
        }
        push(&mut rb, 200, 0);
        assert_eq!(rb.len(), 10);
    }
}

#[test]
fn sampling_is_uniform_fresh_and_seeded() {
    let mut rb = ReplayBuffer::new(64, O, A, &Device::Cpu, 5).unwrap();
    push(&mut rb, 0, 20);
    let n = 100_000;
    let ids = sampled_ids(&mut rb, n);
    let mut counts = [0usize; 20];
    for i in ids {
        counts[i] += 1;
    }
    let e = n as f64 / 20.0;
    let chi2: f64 = counts.iter().map(|&c| (c as f64 - e).powi(2) / e).sum();
    // 19 degrees of freedom: P(chi2 > 45) < 1e-3.
    assert!(chi2 < 45.0, "chi2 {chi2}, counts {counts:?}");
    // A fresh batch every call; the same seed gives the same sequence, another seed another.
    let a = sampled_ids(&mut rb, 32);
    let b = sampled_ids(&mut rb, 32);
    assert_ne!(a, b);
    let mut r1 = ReplayBuffer::new(64, O, A, &Device::Cpu, 9).unwrap();
    let mut r2 = ReplayBuffer::new(64, O, A, &Device::Cpu, 9).unwrap();
    let mut r3 = ReplayBuffer::new(64, O, A, &Device::Cpu, 10).unwrap();
    for r in [&mut r1, &mut r2, &mut r3] {
        push(r, 0, 50);
    }
    let s1: Vec<_> = (0..3).map(|_| sampled_ids(&mut r1, 16)).collect();
    let s2: Vec<_> = (0..3).map(|_| sampled_ids(&mut r2, 16)).collect();
    let s3: Vec<_> = (0..3).map(|_| sampled_ids(&mut r3, 16)).collect();
    assert_eq!(s1, s2);
    assert_ne!(s1, s3);
}

#[test]
fn host_and_device_storage_give_the_same_batches() {
    let mut h = ReplayBuffer::with_storage(30, O, A, &Device::Cpu, 3, RingStorage::Host).unwrap();
    let mut d = ReplayBuffer::with_storage(30, O, A, &Device::Cpu, 3, RingStorage::Device).unwrap();
    assert_eq!((h.storage(), d.storage()), (RingStorage::Host, RingStorage::Device));
    for (first, n) in [(0, 7), (7, 20), (27, 11), (38, 45)] {
        push(&mut h, first, n);
        push(&mut d, first, n);
        let (bh, bd) = (h.sample(17).unwrap(), d.sample(17).unwrap());
        for (x, y) in bh.tensors().iter().zip(bd.tensors()) {
            assert_eq!(x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), y.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        }
    }
}

#[test]
fn save_load_is_bit_exact_and_sampling_continues_identically() {
    let dir = tempfile::tempdir().unwrap();
    for storage in [RingStorage::Host, RingStorage::Device] {
        let mut rb = ReplayBuffer::with_storage(40, O, A, &Device::Cpu, 21, storage).unwrap();
        push(&mut rb, 0, 55);
        // A value whose bits must survive: a NaN payload and a negative zero.
        let mut o = transitions(55, 1);
        o[0][0] = f32::from_bits(0x7fc0_1234);
        o[1][1] = -0.0;
        rb.push_batch(&o[0], &o[1], &o[2], &o[3], &o[4]).unwrap();
        sampled_ids(&mut rb, 5);
        let p = dir.path().join(format!("replay-{storage:?}.safetensors"));
        rb.save(&p).unwrap();
        let mut back = ReplayBuffer::load(&p, &Device::Cpu).unwrap();
        assert_eq!((back.len(), back.position(), back.capacity()), (rb.len(), rb.position(), rb.capacity()));
        let p2 = dir.path().join("again.safetensors");
        back.save(&p2).unwrap();
        // The same tensors, byte for byte (the header's metadata order is a HashMap's).
        let (f1, f2) = (std::fs::read(&p).unwrap(), std::fs::read(&p2).unwrap());
        let (t1, t2) = (safetensors::SafeTensors::deserialize(&f1).unwrap(), safetensors::SafeTensors::deserialize(&f2).unwrap());
        assert_eq!(t1.len(), t2.len());
        for n in t1.names() {
            assert!(t1.tensor(n).unwrap().data() == t2.tensor(n).unwrap().data(), "{n} differs after a round trip");
        }
        for _ in 0..3 {
            let (x, y) = (rb.sample(9).unwrap(), back.sample(9).unwrap());
            for (a, b) in x.tensors().iter().zip(y.tensors()) {
                let a: Vec<u32> = a.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect();
                let b: Vec<u32> = b.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect();
                assert_eq!(a, b);
            }
        }
        push(&mut rb, 60, 3);
        push(&mut back, 60, 3);
        assert_eq!(sampled_ids(&mut rb, 50), sampled_ids(&mut back, 50));
    }
}

#[test]
fn bad_input_is_an_error() {
    let dev = Device::Cpu;
    assert!(ReplayBuffer::new(0, O, A, &dev, 0).is_err());
    let mut rb = ReplayBuffer::new(8, O, A, &dev, 0).unwrap();
    assert!(rb.sample(4).is_err(), "empty");
    let [o, a, r, x, t] = transitions(0, 3);
    assert!(rb.push_batch(&o[1..], &a, &r, &x, &t).is_err());
    assert!(rb.push_batch(&o, &a[1..], &r, &x, &t).is_err());
    assert!(rb.push_batch(&o, &a, &r, &x[..3], &t).is_err());
    assert!(rb.push_batch(&o, &a, &r, &x, &t[..2]).is_err());
    let e = rb.push_batch(&o, &a, &r, &x, &[0.0, 0.5, 1.0]).unwrap_err();
    assert!(format!("{e}").contains("terminated[1]"), "{e}");
    assert_eq!(rb.len(), 0, "rejected pushes insert nothing");
    rb.push_batch(&o, &a, &r, &x, &t).unwrap();
    assert!(rb.sample(0).is_err());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.safetensors");
    std::fs::write(&p, b"garbage").unwrap();
    assert!(ReplayBuffer::load(&p, &dev).is_err());
    assert!(ReplayBuffer::load(&dir.path().join("missing"), &dev).is_err());
    rb.save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 4]).unwrap();
    assert!(ReplayBuffer::load(&p, &dev).is_err());
}
