//! Random geometries, limits and wrenches for the allocation tests (CPU and GPU), one copy.
#![allow(dead_code)]
use cspr::env::allocation::{wrench, Limits, Structure, MAX_M, MAX_N};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub fn padded(t: &[f64]) -> [f64; MAX_M] {
    let mut out = [0.0; MAX_M];
    out[..t.len()].copy_from_slice(t);
    out
}

pub fn unit(v: &[f64]) -> Vec<f64> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.iter().map(|x| x / n).collect()
}

/// Unit vectors from `p` to each anchor: a point mass's structure matrix.
pub fn point_mass(p: &[f64], anchors: &[Vec<f64>]) -> Structure {
    let cols: Vec<Vec<f64>> = anchors.iter().map(|a| unit(&a.iter().zip(p).map(|(a, p)| a - p).collect::<Vec<_>>())).collect();
    let refs: Vec<&[f64]> = cols.iter().map(|c| c.as_slice()).collect();
    Structure::from_columns(&refs).expect("structure")
}

#[derive(Clone, Copy, Debug)]
pub enum Family {
    /// Two cables from the top corners of a frame (today's robot's class).
    Planar2,
    Planar4,
    Spatial4,
    Spatial8,
    Random3,
    Random6x8,
}

/// A random geometry of the family, its limits, and a wrench: half of them A t for t in the box
/// (feasible by construction), half a point mass's m (a - g) for a random acceleration, or a
/// random wrench for the random matrices (often infeasible).
pub fn draw(fam: Family, rng: &mut ChaCha8Rng) -> (Structure, Limits, [f64; MAX_N]) {
    let r = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| rng.random_range(lo..hi);
    let (a, n) = match fam {
        Family::Planar2 => {
            let (w, h) = (r(rng, 0.5, 2.0), r(rng, 0.5, 2.0));
            let p = [r(rng, -0.9, 0.9) * w, r(rng, 0.05, 0.95) * h];
            (point_mass(&p, &[vec![-w, h], vec![w, h]]), 2)
        }
        Family::Planar4 => {
            let (w, h) = (r(rng, 0.5, 2.0), r(rng, 0.5, 2.0));
            let anchors = vec![vec![-w, -h], vec![w, -h], vec![w, h], vec![-w, h]];
            let p = [r(rng, -0.9, 0.9) * w, r(rng, -0.9, 0.9) * h];
            (point_mass(&p, &anchors), 2)
        }
        Family::Spatial4 | Family::Spatial8 => {
            let (w, d, h) = (r(rng, 0.5, 2.0), r(rng, 0.5, 2.0), r(rng, 1.0, 3.0));
            let mut anchors = vec![vec![-w, -d, h], vec![w, -d, h], vec![w, d, h], vec![-w, d, h]];
            if let Family::Spatial8 = fam {
                anchors.extend([vec![-w, -d, 0.0], vec![w, -d, 0.0], vec![w, d, 0.0], vec![-w, d, 0.0]]);
            }
            let p = [r(rng, -0.9, 0.9) * w, r(rng, -0.9, 0.9) * d, r(rng, 0.05, 0.95) * h];
            (point_mass(&p, &anchors), 3)
        }
        Family::Random3 | Family::Random6x8 => {
            let (n, m) = if let Family::Random3 = fam { (3, rng.random_range(3..=8)) } else { (6, 8) };
            let rows: Vec<Vec<f64>> = (0..n).map(|_| (0..m).map(|_| r(rng, -1.0, 1.0)).collect()).collect();
            let refs: Vec<&[f64]> = rows.iter().map(|x| x.as_slice()).collect();
            (Structure::from_rows(&refs).expect("structure"), n)
        }
    };
    let m = a.m();
    let per_cable = rng.random_bool(0.5);
    let (lo0, hi0) = (r(rng, 0.0, 10.0), r(rng, 20.0, 100.0));
    let lo: Vec<f64> = (0..m).map(|_| if per_cable { r(rng, 0.0, 10.0) } else { lo0 }).collect();
    let hi: Vec<f64> = (0..m).map(|j| if per_cable { lo[j] + r(rng, 5.0, 100.0) } else { hi0 }).collect();
    let lim = Limits::new(&lo, &hi).expect("limits");
    let f = if rng.random_bool(0.5) {
        let t: Vec<f64> = (0..m).map(|j| r(rng, lo[j], hi[j])).collect();
        let at = a.apply(&padded(&t));
        wrench(&at[..n])
    } else {
        match fam {
            Family::Random3 | Family::Random6x8 => wrench(&(0..n).map(|_| r(rng, -100.0, 100.0)).collect::<Vec<_>>()),
            _ => {
                // m (a - g): a 1-3 kg mass, gravity along the last axis, |a| up to 2 g.
                let mass = r(rng, 1.0, 3.0);
                let mut f: Vec<f64> = (0..n).map(|_| mass * r(rng, -20.0, 20.0)).collect();
                f[n - 1] += mass * 9.81;
                wrench(&f)
            }
        }
    };
    (a, lim, f)
}

