//! Replay buffer: a preallocated ring of transitions `(obs, action, reward, next_obs,
//! terminated)`, filled N at a time, sampled uniformly (with replacement) with its own seeded
//! RNG, a fresh batch every call.
//!
//! Storage follows the training device:
//! - CPU: the ring is host memory (`Vec<f32>`, which is the CPU device's memory); a sample
//!   gathers the rows into fresh vectors that become the batch tensors without another copy
//!   (`Tensor::from_vec`). This is the fastest CPU path: one gather, no index tensor, no
//!   candle op dispatch.
//! - other devices (CUDA): the ring is device tensors; pushes write with `slice_set`, samples
//!   upload the indices and gather with `index_select`, so transitions never leave the device.
//!
//! The sampled indices depend only on the seed and the buffer length, so both storages give the
//! same batches (tested).
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::io::tensorfile::{get_rng, put_rng, TensorFile, TensorFileWriter};
use crate::sac::Batch;

pub mod nstep;
pub use nstep::NStepWindow;

/// Where the ring lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RingStorage {
    /// Host vectors (the CPU device's memory).
    Host,
    /// Tensors on the device.
    Device,
}

enum Ring {
    Host { cols: [Vec<f32>; 5] },
    Device { cols: [Tensor; 5] },
}

/// The preallocated ring buffer.
pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    ring: Ring,
    /// Next row written.
    pos: usize,
    len: usize,
    rng: ChaCha8Rng,
}

const FORMAT_KEY: &str = "cspr.format";
const FORMAT: &str = "cspr-replay-v1";
const NAMES: [&str; 5] = ["obs", "action", "reward", "next_obs", "terminated"];
/// Columns stored as `[N]` rather than `[N, width]`.
const SCALAR: [bool; 5] = [false, false, true, false, true];

/// `[rows]` for the scalar columns, `[rows, width]` for the others.
fn col_shape(col: usize, rows: usize, width: usize) -> Vec<usize> {
    if SCALAR[col] {
        vec![rows]
    } else {
        vec![rows, width]
    }
}

impl ReplayBuffer {
    /// An empty buffer of `capacity` transitions on `device` (host ring on the CPU, device
    /// tensors elsewhere); sampling is seeded by `seed`.
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize, device: &Device, seed: u64) -> Result<Self> {
        let storage = if device.is_cpu() { RingStorage::Host } else { RingStorage::Device };
        Self::with_storage(capacity, obs_dim, act_dim, device, seed, storage)
    }

    /// Like [`ReplayBuffer::new`] with the storage chosen explicitly.
    pub fn with_storage(
        capacity: usize,
        obs_dim: usize,
        act_dim: usize,
        device: &Device,
        seed: u64,
        storage: RingStorage,
    ) -> Result<Self> {
        ensure!(capacity > 0, "replay capacity must be positive");
        ensure!(obs_dim > 0 && act_dim > 0, "replay obs_dim and act_dim must be positive");
        let widths = [obs_dim, act_dim, 1, obs_dim, 1];
        let ring = match storage {
            RingStorage::Host => Ring::Host { cols: widths.map(|w| vec![0.0f32; capacity * w]) },
            RingStorage::Device => {
                let mk = |c: usize| Tensor::zeros(col_shape(c, capacity, widths[c]), DType::F32, device);
                Ring::Device { cols: [mk(0)?, mk(1)?, mk(2)?, mk(3)?, mk(4)?] }
            }
        };
        Ok(Self { capacity, obs_dim, act_dim, device: device.clone(), ring, pos: 0, len: 0, rng: ChaCha8Rng::seed_from_u64(seed) })
    }

    fn widths(&self) -> [usize; 5] {
        [self.obs_dim, self.act_dim, 1, self.obs_dim, 1]
    }

    /// Transitions stored (at most the capacity).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Next row to be written.
    pub fn position(&self) -> usize {
        self.pos
    }

    pub fn storage(&self) -> RingStorage {
        match self.ring {
            Ring::Host { .. } => RingStorage::Host,
            Ring::Device { .. } => RingStorage::Device,
        }
    }

    /// Inserts N transitions at once (row-major `obs: [N, obs_dim]`, `action: [N, act_dim]`,
    /// `reward: [N]`, `next_obs: [N, obs_dim]`, `terminated: [N]` of 0 or 1), overwriting the
    /// oldest. With N above the capacity only the last `capacity` are kept.
    pub fn push_batch(&mut self, obs: &[f32], action: &[f32], reward: &[f32], next_obs: &[f32], terminated: &[f32]) -> Result<()> {
        let n = reward.len();
        let data = [obs, action, reward, next_obs, terminated];
        for ((name, d), w) in NAMES.iter().zip(&data).zip(self.widths()) {
            ensure!(d.len() == n * w, "push_batch: {name} has {} values, expected {n} x {w} = {}", d.len(), n * w);
        }
        if let Some(i) = terminated.iter().position(|&t| t != 0.0 && t != 1.0) {
            bail!("push_batch: terminated[{i}] = {} (must be 0 or 1)", terminated[i]);
        }
        if n == 0 {
            return Ok(());
        }
        // Keep the last `capacity` rows.
        let skip = n.saturating_sub(self.capacity);
        let rows = n - skip;
        let start = (self.pos + skip) % self.capacity;
        // Up to two contiguous segments: [start, min(cap, start + rows)), then from 0.
        let first = rows.min(self.capacity - start);
        let segments = [(start, skip, first), (0, skip + first, rows - first)];
        let widths = self.widths();
        for (dst_row, src_row, count) in segments {
            if count == 0 {
                continue;
            }
            match &mut self.ring {
                Ring::Host { cols } => {
                    for ((col, d), w) in cols.iter_mut().zip(&data).zip(widths) {
                        col[dst_row * w..(dst_row + count) * w].copy_from_slice(&d[src_row * w..(src_row + count) * w]);
                    }
                }
                Ring::Device { cols } => {
                    for (c, ((col, d), w)) in cols.iter().zip(&data).zip(widths).enumerate() {
                        let part = &d[src_row * w..(src_row + count) * w];
                        let src = Tensor::from_slice(part, col_shape(c, count, w), &self.device)?;
                        col.slice_set(&src, 0, dst_row)?;
                    }
                }
            }
        }
        self.pos = (self.pos + n) % self.capacity;
        self.len = (self.len + rows).min(self.capacity);
        Ok(())
    }

    /// A batch of `batch_size` transitions drawn uniformly with replacement.
    pub fn sample(&mut self, batch_size: usize) -> Result<Batch> {
        ensure!(self.len > 0, "cannot sample from an empty replay buffer");
        ensure!(batch_size > 0, "batch size must be positive");
        let len = self.len;
        let idx: Vec<u32> = (0..batch_size).map(|_| self.rng.random_range(0..len) as u32).collect();
        let widths = self.widths();
        let t: [Tensor; 5] = match &self.ring {
            Ring::Host { cols } => {
                let mut out = Vec::with_capacity(5);
                for (c, (col, w)) in cols.iter().zip(widths).enumerate() {
                    let mut v = Vec::with_capacity(batch_size * w);
                    for &i in &idx {
                        let i = i as usize;
                        v.extend_from_slice(&col[i * w..(i + 1) * w]);
                    }
                    out.push(Tensor::from_vec(v, col_shape(c, batch_size, w), &self.device)?);
                }
                out.try_into().map_err(|_| anyhow::anyhow!("internal: five columns"))?
            }
            Ring::Device { cols } => {
                let it = Tensor::from_vec(idx, batch_size, &self.device)?;
                let mut out = Vec::with_capacity(5);
                for col in cols {
                    out.push(col.index_select(&it, 0)?);
                }
                out.try_into().map_err(|_| anyhow::anyhow!("internal: five columns"))?
            }
        };
        let [obs, action, reward, next_obs, terminated] = t;
        Ok(Batch { obs, action, reward, next_obs, terminated })
    }

    /// Saves contents, ring position, length and RNG state (safetensors), bit-exact.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut w = TensorFileWriter::default();
        let widths = self.widths();
        match &self.ring {
            Ring::Host { cols } => {
                for ((name, col), wd) in NAMES.iter().zip(cols).zip(widths) {
                    w.f32_slice(name, &[self.capacity, wd], col);
                }
            }
            Ring::Device { cols } => {
                for ((name, col), wd) in NAMES.iter().zip(cols).zip(widths) {
                    w.f32(name, &col.reshape((self.capacity, wd))?)?;
                }
            }
        }
        w.u64s("pos_len", &[self.pos as u64, self.len as u64]);
        put_rng(&mut w, "rng", &self.rng);
        let mut meta = HashMap::new();
        meta.insert(FORMAT_KEY.to_string(), FORMAT.to_string());
        meta.insert("capacity".to_string(), self.capacity.to_string());
        meta.insert("obs_dim".to_string(), self.obs_dim.to_string());
        meta.insert("act_dim".to_string(), self.act_dim.to_string());
        w.write(path, Some(meta)).with_context(|| format!("saving the replay buffer to {}", path.display()))
    }

    /// Loads a buffer written by [`ReplayBuffer::save`] onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let f = TensorFile::read(path)?;
        let p = path.display();
        let meta = f.metadata();
        match meta.get(FORMAT_KEY) {
            Some(v) if v == FORMAT => {}
            other => bail!("{p}: metadata {FORMAT_KEY} is {other:?}, expected {FORMAT:?} (not a replay buffer)"),
        }
        let get = |k: &str| -> Result<usize> {
            meta.get(k)
                .with_context(|| format!("{p}: metadata {k} missing"))?
                .parse()
                .with_context(|| format!("{p}: metadata {k}"))
        };
        let (capacity, obs_dim, act_dim) = (get("capacity")?, get("obs_dim")?, get("act_dim")?);
        ensure!(capacity > 0 && obs_dim > 0 && act_dim > 0, "{p}: capacity {capacity}, obs_dim {obs_dim}, act_dim {act_dim}");
        let widths = [obs_dim, act_dim, 1, obs_dim, 1];
        // Read the columns first: their sizes are checked against the file's data, so a
        // corrupt capacity cannot make us allocate.
        let mut cols = Vec::with_capacity(5);
        for (name, w) in NAMES.iter().zip(widths) {
            cols.push(f.f32_vec(name, &[capacity, w])?);
        }
        let pl = f.u64s("pos_len", 2)?;
        let (pos, len) = (pl[0] as usize, pl[1] as usize);
        ensure!(pos < capacity && len <= capacity, "{p}: position {pos} / length {len} outside capacity {capacity}");
        ensure!(len == capacity || pos == len, "{p}: position {pos} inconsistent with length {len}");
        let cols: [Vec<f32>; 5] = cols.try_into().map_err(|_| anyhow::anyhow!("internal: five columns"))?;
        let ring = if device.is_cpu() {
            Ring::Host { cols }
        } else {
            let mut t = Vec::with_capacity(5);
            for (c, (v, w)) in cols.into_iter().zip(widths).enumerate() {
                t.push(Tensor::from_vec(v, col_shape(c, capacity, w), device)?);
            }
            Ring::Device { cols: t.try_into().map_err(|_| anyhow::anyhow!("internal: five columns"))? }
        };
        let rng = get_rng(&f, "rng").with_context(|| format!("{p}: rng"))?;
        Ok(Self { capacity, obs_dim, act_dim, device: device.clone(), ring, pos, len, rng })
    }
}
