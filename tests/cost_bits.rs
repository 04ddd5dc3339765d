//! The faster step paths of the cost work are the code they replaced, bit for bit: the unit
//! vectors laid out across the cables (`robot::cable_geometry`, AVX where present) against the
//! generic per-cable loop, the platform's and the elastic cables' shared pose geometry against
//! the loops they were, and the allocation's lazily taken scales against the two phases.
use cspr::config::Config;
use cspr::env::allocation::{allocate, allocate_active_set, interior_optimum, Limits, Structure, MAX_M};
use cspr::env::dynamics::MIN_CABLE_LENGTH;
use cspr::env::platform::{self as pf, elastic, Body, Platform};
use cspr::env::robot::{self, Robot, V3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn config(name: &str) -> Config {
    Config::from_file(std::path::Path::new(&format!("{}/configs/{name}", env!("CARGO_MANIFEST_DIR")))).unwrap()
}

fn rand_v3(rng: &mut ChaCha8Rng, s: f64) -> V3 {
    V3::new(rng.random_range(-s..s), rng.random_range(-s..s), rng.random_range(-s..s))
}

fn bits(v: &[V3]) -> Vec<u64> {
    v.iter().flat_map(|x| x.iter().map(|c| c.to_bits()).collect::<Vec<_>>()).collect()
}

const ROBOTS: [&str; 4] = ["spatial-8cable.toml", "planar-4cable.toml", "spatial-4cable-circle.toml", "paper-r3.toml"];

#[test]
fn point_mass_unit_vectors_are_the_generic_loops() {
    let mut rng = ChaCha8Rng::seed_from_u64(27);
    for name in ROBOTS {
        let r = Robot::from_config(&config(name)).unwrap();
        for i in 0..20_000 {
            // Mostly inside the frame, some on an anchor (a cable of zero length) and far out.
            let p = match i % 50 {
                0 => r.anchors[i % r.cables],
                1 => r.anchors[i % r.cables] + V3::new(1e-10, 0.0, 0.0),
                2 => rand_v3(&mut rng, 1e6),
                _ => rand_v3(&mut rng, 1.5),
            };
            let p = if r.dim == 2 { V3::new(p.x, p.y, 0.0) } else { p };
            let fast = robot::cable_units(p, &r);
            let slow = robot::cable_units_generic(p, &r);
            assert_eq!(bits(&fast), bits(&slow), "{name}: p = {p:?}");
        }
    }
}

/// `elastic::lengths_and_rates` as it was written before the shared pose geometry.
fn lengths_and_rates_reference(b: &Body, r: &Platform) -> ([f64; MAX_M], [f64; MAX_M]) {
    let rot = pf::rotation(&b.q);
    let rb = pf::attachments_world(&rot, r);
    let w_world = rot * b.w;
    let (mut len, mut rate) = ([0.0; MAX_M], [0.0; MAX_M]);
    for j in 0..r.cables {
        let d = r.anchors[j] - (b.p + rb[j]);
        let l = d.norm();
        len[j] = l;
        if l > 0.0 {
            let x_dot: V3 = b.v + w_world.cross(&rb[j]);
            rate[j] = -(d / l).dot(&x_dot);
        }
    }
    (len, rate)
}

/// `platform::derivative` as it was: the wrench from the 6-row columns.
fn derivative_reference(b: &Body, t: &[f64; MAX_M], r: &Platform) -> Vec<u64> {
    let cols = pf::wrench_columns(b.p, &b.q, r);
    let rot = pf::rotation(&b.q);
    let (mut f, mut tau) = (V3::zeros(), V3::zeros());
    for j in 0..r.cables {
        f += V3::new(cols[j][0], cols[j][1], cols[j][2]) * t[j];
        tau += V3::new(cols[j][3], cols[j][4], cols[j][5]) * t[j];
    }
    let a = f / r.mass + r.gravity;
    let dw = r.inertia_inv * (rot.transpose() * tau - pf::gyroscopic(b.w, r));
    let dq = b.q * nalgebra::Quaternion::from_parts(0.0, b.w) * 0.5;
    let mut out = bits(&[b.v, a, dw]);
    out.extend(dq.coords.iter().map(|x| x.to_bits()));
    out
}

#[test]
fn platform_geometry_is_the_loops_it_replaced() {
    let mut rng = ChaCha8Rng::seed_from_u64(28);
    for name in ["platform-ipanema2.toml", "platform-ipanema2-elastic.toml", "platform-kntu-planar.toml"] {
        let r = Platform::from_config(&config(name)).unwrap();
        for i in 0..20_000 {
            let mut q = nalgebra::Quaternion::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let mut p = rand_v3(&mut rng, 1.0);
            if r.dim == 2 {
                q = nalgebra::Quaternion::new(q.w, 0.0, 0.0, q.k);
                p.z = 0.0;
            }
            // Some poses with an attachment on its anchor (zero and tiny cable lengths).
            if i % 100 == 0 {
                let rb = pf::attachments_world(&pf::rotation(&q), &r);
                p = r.anchors[0] - rb[0] + V3::new(if i % 200 == 0 { 0.0 } else { 0.5 * MIN_CABLE_LENGTH }, 0.0, 0.0);
            }
            let b = Body { p, q, v: rand_v3(&mut rng, 2.0), w: rand_v3(&mut rng, 3.0) };
            let rb = pf::attachments_world(&pf::rotation(&q), &r);
            assert_eq!(bits(&pf::cable_units(p, &rb, &r)), bits(&pf::cable_units_reference(p, &rb, &r)), "{name}");
            let (l1, r1) = elastic::lengths_and_rates(&b, &r);
            let (l2, r2) = lengths_and_rates_reference(&b, &r);
            assert_eq!(l1.map(f64::to_bits), l2.map(f64::to_bits), "{name}: lengths");
            assert_eq!(r1.map(f64::to_bits), r2.map(f64::to_bits), "{name}: rates");
            let t: [f64; MAX_M] = std::array::from_fn(|j| if j < r.cables { rng.random_range(0.0..100.0) } else { 0.0 });
            let (_, dq, a, dw) = pf::derivative(&b, &t, &r);
            let mut fast = bits(&[b.v, a, dw]);
            fast.extend(dq.coords.iter().map(|x| x.to_bits()));
            assert_eq!(fast, derivative_reference(&b, &t, &r), "{name}: derivative");
        }
    }
}

#[test]
fn the_fast_paths_scales_change_no_allocation() {
    // `allocate` (lazy scales, fast path) against the public pieces it is made of, which take
    // every scale eagerly: the same tensions and flags to the bit.
    let mut rng = ChaCha8Rng::seed_from_u64(29);
    for &(n, m) in &[(2usize, 4usize), (3, 8), (3, 4), (6, 8), (6, 7)] {
        let lim = Limits::uniform(m, 1.0, 10.0).unwrap();
        for _ in 0..20_000 {
            let cols: Vec<Vec<f64>> = (0..m).map(|_| (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()).collect();
            let refs: Vec<&[f64]> = cols.iter().map(|c| c.as_slice()).collect();
            let a = Structure::from_columns(&refs).unwrap();
            let mut f = [0.0; 6];
            for k in 0..n {
                f[k] = rng.random_range(-30.0..30.0);
            }
            let al = allocate(&a, &f, &lim);
            let want = match interior_optimum(&a, &f, &lim) {
                Some((t, residual)) => (t, true, residual),
                None => {
                    let s = allocate_active_set(&a, &f, &lim);
                    (s.t, s.feasible, s.residual)
                }
            };
            assert_eq!(al.t.map(f64::to_bits), want.0.map(f64::to_bits));
            assert_eq!((al.feasible, al.residual.to_bits()), (want.1, want.2.to_bits()));
        }
    }
}
