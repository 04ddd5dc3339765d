//! Soft Actor-Critic in candle.
//!
//! - [`networks`]: the MLP with its explicit backward pass, the tanh-Gaussian [`Actor`] and the
//!   twin [`Critic`] (both critics in one batched matmul per layer); CPU kernels.
//! - [`distribution`]: the squashed Gaussian of the paper's eq. 9 and its log-density.
//! - [`losses`]: critic target, critic, actor and temperature losses as pure functions.
//! - [`adam`]: Adam without weight decay, moments public and checkpointable.
//! - [`learner`]: the [`Learner`] that owns all state, orders the steps, and saves / loads it.
mod config;
pub mod adam;
pub mod distribution;
pub mod learner;
pub mod losses;
pub mod networks;

pub use config::{Activation, SacConfig};
pub use learner::{Learner, UpdateStats};
pub use networks::{Actor, Critic, Kernels, Mlp};

use candle_core::Tensor;

/// A batch of transitions on the training device (f32).
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, obs_dim]`.
    pub obs: Tensor,
    /// `[B, act_dim]`, in `[-1, 1]`.
    pub action: Tensor,
    /// `[B]`.
    pub reward: Tensor,
    /// `[B, obs_dim]`: the observation after the action (the real final observation on a
    /// truncation, not the auto-reset one).
    pub next_obs: Tensor,
    /// `[B]`, 0 or 1: the episode ended in a terminal state (no bootstrap). Truncations are 0.
    pub terminated: Tensor,
}

impl Batch {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.obs.dims().first().copied().unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Errors unless the shapes agree with `obs_dim`, `act_dim` and each other.
    pub fn check(&self, obs_dim: usize, act_dim: usize) -> anyhow::Result<()> {
        let b = self.len();
        anyhow::ensure!(b > 0, "empty batch");
        let want: [(&str, &Tensor, Vec<usize>); 5] = [
            ("obs", &self.obs, vec![b, obs_dim]),
            ("action", &self.action, vec![b, act_dim]),
            ("reward", &self.reward, vec![b]),
            ("next_obs", &self.next_obs, vec![b, obs_dim]),
            ("terminated", &self.terminated, vec![b]),
        ];
        for (name, t, shape) in want {
            anyhow::ensure!(t.dims() == shape.as_slice(), "batch.{name} has shape {:?}, expected {shape:?}", t.dims());
            anyhow::ensure!(t.dtype() == candle_core::DType::F32, "batch.{name} is {:?}, expected f32", t.dtype());
        }
        Ok(())
    }

    /// Rows `start..start + len` (views, no copy).
    pub fn rows(&self, start: usize, len: usize) -> anyhow::Result<Batch> {
        Ok(Batch {
            obs: self.obs.narrow(0, start, len)?,
            action: self.action.narrow(0, start, len)?,
            reward: self.reward.narrow(0, start, len)?,
            next_obs: self.next_obs.narrow(0, start, len)?,
            terminated: self.terminated.narrow(0, start, len)?,
        })
    }

    /// The batch in consecutive blocks of at most `chunk_rows` rows, with their row ranges.
    pub fn row_chunks(&self, chunk_rows: usize) -> anyhow::Result<Vec<(std::ops::Range<usize>, Batch)>> {
        losses::row_ranges(self.len(), chunk_rows)
            .into_iter()
            .map(|r| Ok((r.clone(), self.rows(r.start, r.len())?)))
            .collect()
    }

    /// The five tensors, in field order.
    pub fn tensors(&self) -> [&Tensor; 5] {
        [&self.obs, &self.action, &self.reward, &self.next_obs, &self.terminated]
    }
}

/// Reading and writing safetensors files with checks: every failure is an error naming the
/// file and the tensor, never a panic.
pub(crate) mod tensorfile {
    use std::collections::HashMap;
    use std::path::{Path, PathBuf};

    use anyhow::{bail, ensure, Context};
    use candle_core::{Device, Tensor};
    use safetensors::tensor::{Dtype, SafeTensors, TensorView};

    /// Tensors to write, kept as little-endian bytes.
    #[derive(Default)]
    pub(crate) struct TensorFileWriter {
        entries: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    }

    impl TensorFileWriter {
        pub(crate) fn f32(&mut self, name: &str, t: &Tensor) -> anyhow::Result<()> {
            let v: Vec<f32> = t
                .flatten_all()?
                .to_dtype(candle_core::DType::F32)?
                .to_vec1()
                .with_context(|| format!("reading tensor {name}"))?;
            let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            self.entries.push((name.to_string(), Dtype::F32, t.dims().to_vec(), bytes));
            Ok(())
        }

        pub(crate) fn f32_slice(&mut self, name: &str, shape: &[usize], v: &[f32]) {
            let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            self.entries.push((name.to_string(), Dtype::F32, shape.to_vec(), bytes));
        }

        pub(crate) fn u64s(&mut self, name: &str, v: &[u64]) {
            let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            self.entries.push((name.to_string(), Dtype::U64, vec![v.len()], bytes));
        }

        pub(crate) fn u8s(&mut self, name: &str, v: &[u8]) {
            self.entries.push((name.to_string(), Dtype::U8, vec![v.len()], v.to_vec()));
        }

        /// Writes atomically (a temporary file beside `path`, then a rename).
        pub(crate) fn write(&self, path: &Path, metadata: Option<HashMap<String, String>>) -> anyhow::Result<()> {
            let mut views = Vec::with_capacity(self.entries.len());
            for (name, dtype, shape, bytes) in &self.entries {
                let view = TensorView::new(*dtype, shape.clone(), bytes)
                    .map_err(|e| anyhow::anyhow!("tensor {name}: {e}"))?;
                views.push((name.clone(), view));
            }
            let data = safetensors::tensor::serialize(views, metadata)
                .map_err(|e| anyhow::anyhow!("serializing {}: {e}", path.display()))?;
            let tmp: PathBuf = {
                let mut s = path.as_os_str().to_owned();
                s.push(".tmp");
                s.into()
            };
            std::fs::write(&tmp, &data).with_context(|| format!("writing {}", tmp.display()))?;
            std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
            Ok(())
        }
    }

    /// A parsed safetensors file.
    pub(crate) struct TensorFile {
        path: PathBuf,
        tensors: HashMap<String, (Dtype, Vec<usize>, Vec<u8>)>,
        metadata: HashMap<String, String>,
    }

    impl TensorFile {
        pub(crate) fn read(path: &Path) -> anyhow::Result<Self> {
            let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            let st = SafeTensors::deserialize(&bytes)
                .map_err(|e| anyhow::anyhow!("{} is not a valid safetensors file: {e}", path.display()))?;
            let (_, header) = SafeTensors::read_metadata(&bytes)
                .map_err(|e| anyhow::anyhow!("{}: bad header: {e}", path.display()))?;
            let metadata = header.metadata().clone().unwrap_or_default();
            let tensors = st
                .tensors()
                .into_iter()
                .map(|(name, v)| (name, (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
                .collect();
            Ok(Self { path: path.to_path_buf(), tensors, metadata })
        }

        pub(crate) fn metadata(&self) -> &HashMap<String, String> {
            &self.metadata
        }

        pub(crate) fn contains(&self, name: &str) -> bool {
            self.tensors.contains_key(name)
        }

        fn entry(&self, name: &str, dtype: Dtype) -> anyhow::Result<&(Dtype, Vec<usize>, Vec<u8>)> {
            let e = self
                .tensors
                .get(name)
                .with_context(|| format!("{}: tensor {name} missing", self.path.display()))?;
            ensure!(e.0 == dtype, "{}: tensor {name} is {:?}, expected {dtype:?}", self.path.display(), e.0);
            Ok(e)
        }

        pub(crate) fn shape(&self, name: &str) -> anyhow::Result<Vec<usize>> {
            match self.tensors.get(name) {
                Some(e) => Ok(e.1.clone()),
                None => bail!("{}: tensor {name} missing", self.path.display()),
            }
        }

        /// The f32 values of `name`, which must have `shape`.
        pub(crate) fn f32_vec(&self, name: &str, shape: &[usize]) -> anyhow::Result<Vec<f32>> {
            let (_, s, bytes) = self.entry(name, Dtype::F32)?;
            ensure!(s == shape, "{}: tensor {name} has shape {s:?}, expected {shape:?}", self.path.display());
            Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
        }

        pub(crate) fn f32(&self, name: &str, shape: &[usize], device: &Device) -> anyhow::Result<Tensor> {
            let v = self.f32_vec(name, shape)?;
            Tensor::from_vec(v, shape, device).with_context(|| format!("{}: tensor {name}", self.path.display()))
        }

        pub(crate) fn u64s(&self, name: &str, len: usize) -> anyhow::Result<Vec<u64>> {
            let (_, s, bytes) = self.entry(name, Dtype::U64)?;
            ensure!(s == &[len], "{}: tensor {name} has shape {s:?}, expected [{len}]", self.path.display());
            Ok(bytes
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect())
        }

        pub(crate) fn u8s(&self, name: &str, len: usize) -> anyhow::Result<Vec<u8>> {
            let (_, s, bytes) = self.entry(name, Dtype::U8)?;
            ensure!(s == &[len], "{}: tensor {name} has shape {s:?}, expected [{len}]", self.path.display());
            Ok(bytes.clone())
        }
    }

    /// Saves a ChaCha8 generator's full state (seed, stream, word position) under `prefix`.
    pub(crate) fn put_rng(w: &mut TensorFileWriter, prefix: &str, rng: &rand_chacha::ChaCha8Rng) {
        let pos = rng.get_word_pos();
        w.u8s(&format!("{prefix}.seed"), &rng.get_seed());
        w.u64s(&format!("{prefix}.stream_word_pos"), &[rng.get_stream(), pos as u64, (pos >> 64) as u64]);
    }

    pub(crate) fn get_rng(f: &TensorFile, prefix: &str) -> anyhow::Result<rand_chacha::ChaCha8Rng> {
        use rand::SeedableRng;
        let seed: [u8; 32] = f
            .u8s(&format!("{prefix}.seed"), 32)?
            .try_into()
            .map_err(|_| anyhow::anyhow!("{prefix}.seed: wrong length"))?;
        let s = f.u64s(&format!("{prefix}.stream_word_pos"), 3)?;
        let mut rng = rand_chacha::ChaCha8Rng::from_seed(seed);
        rng.set_stream(s[0]);
        rng.set_word_pos(u128::from(s[1]) | (u128::from(s[2]) << 64));
        Ok(rng)
    }
}
