//! Adam (Kingma & Ba 2015) without weight decay, with public, checkpointable moments.
//!
//! candle-nn's `AdamW` keeps its moments private and defaults to `weight_decay = 0.01`; SAC
//! (stable-baselines, PyTorch `Adam`) uses none. This one is written so that:
//! - the state (`step`, `m`, `v`) is plain public data the learner saves and loads bit-exactly;
//! - a step is first *proposed* (new parameters and moments in fresh tensors, nothing changed)
//!   and then *committed*, so an update that fails a later check leaves the learner untouched;
//! - on the CPU one fused pass per tensor reads `p, g, m, v` and writes `p', m', v'`.
//!
//! Per element, with `t` the step count after this step (PyTorch's arithmetic order):
//! `m' = b1 m + (1 - b1) g`, `v' = b2 v + (1 - b2) g^2` (on the CPU, a moment below the smallest
//! normal f32 is stored as zero: denormals are slow there),
//! `p' = p - (lr / (1 - b1^t)) m' / (sqrt(v') / sqrt(1 - b2^t) + eps)`.
use anyhow::ensure;
use candle_core::Tensor;

use super::kernels::{cpu, Kernels};

/// Adam's hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    /// PyTorch's defaults (no weight decay).
    fn default() -> Self {
        Self { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// The optimizer state for one list of parameter tensors.
#[derive(Debug, Clone)]
pub struct Adam {
    pub cfg: AdamConfig,
    /// Steps taken so far.
    pub step: u64,
    /// First moments, one per parameter tensor, same shapes.
    pub m: Vec<Tensor>,
    /// Second moments.
    pub v: Vec<Tensor>,
    pub(crate) kernels: Kernels,
}

/// A computed but not yet applied step (see [`Adam::propose`]).
pub struct AdamStep {
    /// The parameters after the step.
    pub params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
}

impl Adam {
    /// Zero moments shaped like `params`.
    pub fn new(cfg: AdamConfig, params: &[Tensor], kernels: Kernels) -> anyhow::Result<Self> {
        let m = params.iter().map(|p| p.zeros_like()).collect::<Result<Vec<_>, _>>()?;
        let v = params.iter().map(|p| p.zeros_like()).collect::<Result<Vec<_>, _>>()?;
        Ok(Self { cfg, step: 0, m, v, kernels })
    }

    /// The parameters and state after one step on `grads`; `self` and `params` are unchanged.
    pub fn propose(&self, params: &[Tensor], grads: &[Tensor]) -> anyhow::Result<AdamStep> {
        self.propose_on(params, grads, None)
    }

    /// [`Adam::propose`] with the CPU pass spread over `pool` (the same bits: the update is
    /// element by element).
    pub fn propose_on(&self, params: &[Tensor], grads: &[Tensor], pool: Option<&rayon::ThreadPool>) -> anyhow::Result<AdamStep> {
        ensure!(
            params.len() == self.m.len() && grads.len() == self.m.len(),
            "adam: {} moments, {} parameters, {} gradients",
            self.m.len(),
            params.len(),
            grads.len()
        );
        let t = self.step + 1;
        let c = self.cfg;
        let step_size = c.lr / (1.0 - c.beta1.powf(t as f64));
        let inv_bc2_sqrt = 1.0 / (1.0 - c.beta2.powf(t as f64)).sqrt();
        let mut out = AdamStep { params: Vec::new(), m: Vec::new(), v: Vec::new(), step: t };
        for (i, ((p, g), (m, v))) in params.iter().zip(grads).zip(self.m.iter().zip(&self.v)).enumerate() {
            ensure!(
                p.dims() == g.dims() && p.dims() == m.dims(),
                "adam: tensor {i}: parameter {:?}, gradient {:?}, moment {:?}",
                p.dims(),
                g.dims(),
                m.dims()
            );
            let (p2, m2, v2) = match self.kernels {
                Kernels::CpuFused => cpu_adam(p, g, m, v, c, step_size, inv_bc2_sqrt, pool)?,
                Kernels::Generic => {
                    let m2 = (m.affine(c.beta1, 0.0)? + g.affine(1.0 - c.beta1, 0.0)?)?;
                    let v2 = (v.affine(c.beta2, 0.0)? + g.sqr()?.affine(1.0 - c.beta2, 0.0)?)?;
                    let denom = v2.sqrt()?.affine(inv_bc2_sqrt, c.eps)?;
                    let p2 = (p - (m2.affine(step_size, 0.0)? / denom)?)?;
                    (p2, m2, v2)
                }
            };
            out.params.push(p2);
            out.m.push(m2);
            out.v.push(v2);
        }
        Ok(out)
    }

    /// Applies a step from [`Adam::propose`]; returns the new parameters.
    pub fn commit(&mut self, s: AdamStep) -> Vec<Tensor> {
        self.m = s.m;
        self.v = s.v;
        self.step = s.step;
        s.params
    }
}

fn contiguous(t: &Tensor) -> candle_core::Result<Tensor> {
    if t.is_contiguous() {
        Ok(t.clone())
    } else {
        t.contiguous()
    }
}

/// Elements per parallel chunk of the Adam pass (below this many a tensor runs on one thread).
const PAR_CHUNK: usize = 16 * 1024;

/// One fused pass: reads `p, g, m, v`, writes fresh `p', m', v'` (same arithmetic, element for
/// element, as the generic path, so both give identical bits), in chunks side by side on `pool`.
#[allow(clippy::too_many_arguments)]
fn cpu_adam(
    p: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    c: AdamConfig,
    step_size: f64,
    inv_bc2_sqrt: f64,
    pool: Option<&rayon::ThreadPool>,
) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
    let (p, g, m, v) = (contiguous(p)?, contiguous(g)?, contiguous(m)?, contiguous(v)?);
    let n = p.elem_count();
    let (b1, omb1) = (c.beta1 as f32, (1.0 - c.beta1) as f32);
    let (b2, omb2) = (c.beta2 as f32, (1.0 - c.beta2) as f32);
    let (ss, ibc, eps) = (step_size as f32, inv_bc2_sqrt as f32, c.eps as f32);
    let mut p2 = Vec::with_capacity(n);
    let mut m2 = Vec::with_capacity(n);
    let mut v2 = Vec::with_capacity(n);
    {
        let (sp, lp) = p.storage_and_layout();
        let (sg, lg) = g.storage_and_layout();
        let (sm, lm) = m.storage_and_layout();
        let (sv, lv) = v.storage_and_layout();
        let ps = cpu::storage_slice(&sp, lp, "adam parameter")?;
        let gs = cpu::storage_slice(&sg, lg, "adam gradient")?;
        let ms = cpu::storage_slice(&sm, lm, "adam first moment")?;
        let vs = cpu::storage_slice(&sv, lv, "adam second moment")?;
        let k = [b1, omb1, b2, omb2, ss, ibc, eps];
        match pool {
            Some(pool) if n > PAR_CHUNK => {
                // One contiguous range per thread (the pool's threads and the caller).
                let tasks = pool.current_num_threads() + 1;
                let len = n.div_ceil(tasks);
                let (dp, dm, dv) = (p2.spare_capacity_mut(), m2.spare_capacity_mut(), v2.spare_capacity_mut());
                let outs: Vec<std::sync::Mutex<_>> =
                    dp.chunks_mut(len).zip(dm.chunks_mut(len)).zip(dv.chunks_mut(len)).map(std::sync::Mutex::new).collect();
                super::kernels::fork_join(Some(pool), outs.len(), |i| {
                    let mut o = outs[i].lock().unwrap_or_else(|e| e.into_inner());
                    let ((dp, dm), dv) = &mut *o;
                    let r = i * len..i * len + dp.len();
                    adam_into(&ps[r.clone()], &gs[r.clone()], &ms[r.clone()], &vs[r], k, dp, dm, dv);
                });
                // SAFETY: the chunks above cover 0..n of each spare capacity (capacity n), and
                // `adam_into` writes every element of its chunks.
                unsafe {
                    p2.set_len(n);
                    m2.set_len(n);
                    v2.set_len(n);
                }
            }
            _ => adam_slices(ps, gs, ms, vs, k, &mut p2, &mut m2, &mut v2),
        }
    }
    let shape = p.shape().clone();
    let dev = p.device();
    Ok((
        Tensor::from_vec(p2, shape.clone(), dev)?,
        Tensor::from_vec(m2, shape.clone(), dev)?,
        Tensor::from_vec(v2, shape, dev)?,
    ))
}

/// A moment that underflowed into the denormals becomes zero. Dead units' gradients are exactly
/// zero, so their moments decay geometrically into denormals, and every f32 operation on a
/// denormal takes a microcode assist on x86 (a hundred cycles): without this, Adam turned into a
/// fifth of a long run's update time. Such moments are some 30 orders of magnitude below `eps`:
/// the step does not change.
#[inline(always)]
fn flush(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

cpu::simd_kernel! {
    /// [`adam_slices`] into uninitialised chunks of the outputs (the same arithmetic); writes
    /// every element of `p2`, `m2`, `v2` (each as long as `p`).
    fn adam_into(
        p: &[f32],
        g: &[f32],
        m: &[f32],
        v: &[f32],
        k: [f32; 7],
        p2: &mut [std::mem::MaybeUninit<f32>],
        m2: &mut [std::mem::MaybeUninit<f32>],
        v2: &mut [std::mem::MaybeUninit<f32>],
    ) {
        let [b1, omb1, b2, omb2, ss, ibc, eps] = k;
        // Zipped iterators (no indexing): the loop vectorizes, as adam_slices' does.
        let outs = p2.iter_mut().zip(m2.iter_mut()).zip(v2.iter_mut());
        let ins = p.iter().zip(g).zip(m.iter().zip(v));
        for (((po, mo), vo), ((&pi, &gi), (&mi, &vi))) in outs.zip(ins) {
            let mn = flush(mi * b1 + gi * omb1);
            let vn = flush(vi * b2 + (gi * gi) * omb2);
            mo.write(mn);
            vo.write(vn);
            po.write(pi - (mn * ss) / (vn.sqrt() * ibc + eps));
        }
    }
}

cpu::simd_kernel! {
    /// The update of [`Adam`] element by element; `k = [b1, 1 - b1, b2, 1 - b2, step_size,
    /// 1 / sqrt(1 - b2^t), eps]`. Appends to the (empty) outputs.
    fn adam_slices(
        p: &[f32],
        g: &[f32],
        m: &[f32],
        v: &[f32],
        k: [f32; 7],
        p2: &mut Vec<f32>,
        m2: &mut Vec<f32>,
        v2: &mut Vec<f32>,
    ) {
        let [b1, omb1, b2, omb2, ss, ibc, eps] = k;
        m2.extend(m.iter().zip(g).map(|(&mi, &gi)| flush(mi * b1 + gi * omb1)));
        v2.extend(v.iter().zip(g).map(|(&vi, &gi)| flush(vi * b2 + (gi * gi) * omb2)));
        p2.extend(p.iter().zip(m2.iter()).zip(v2.iter()).map(|((&pi, &mn), &vn)| pi - (mn * ss) / (vn.sqrt() * ibc + eps)));
    }
}
