//! Safetensors files with checks: every failure is an error naming the file and the tensor,
//! never a panic. Every file cspr persists as tensors (learner, replay, env snapshot, exported
//! policy) goes through [`TensorFileWriter`] and [`TensorFile`].
//!
//! Written files are byte-for-byte reproducible: the `safetensors` crate serialises the metadata
//! map in hash order, so the header is rewritten with its keys sorted ([`canonical_header`]).
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context};
use candle_core::{Device, Tensor};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

/// Tensors to write, kept as little-endian bytes.
#[derive(Default)]
pub struct TensorFileWriter {
    entries: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
}

fn le_bytes<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    v.iter().flat_map(|&x| f(x)).collect()
}

impl TensorFileWriter {
    /// An f32 tensor (any device, any float dtype: converted to f32).
    pub fn f32(&mut self, name: &str, t: &Tensor) -> anyhow::Result<()> {
        let v: Vec<f32> = t
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1()
            .with_context(|| format!("reading tensor {name}"))?;
        self.f32_slice(name, t.dims(), &v);
        Ok(())
    }

    pub fn f32_slice(&mut self, name: &str, shape: &[usize], v: &[f32]) {
        self.entries.push((name.to_string(), Dtype::F32, shape.to_vec(), le_bytes(v, f32::to_le_bytes)));
    }

    pub fn f64_slice(&mut self, name: &str, shape: &[usize], v: &[f64]) {
        self.entries.push((name.to_string(), Dtype::F64, shape.to_vec(), le_bytes(v, f64::to_le_bytes)));
    }

    pub fn u32s(&mut self, name: &str, v: &[u32]) {
        self.entries.push((name.to_string(), Dtype::U32, vec![v.len()], le_bytes(v, u32::to_le_bytes)));
    }

    pub fn u64s(&mut self, name: &str, v: &[u64]) {
        self.entries.push((name.to_string(), Dtype::U64, vec![v.len()], le_bytes(v, u64::to_le_bytes)));
    }

    pub fn u8s(&mut self, name: &str, v: &[u8]) {
        self.entries.push((name.to_string(), Dtype::U8, vec![v.len()], v.to_vec()));
    }

    /// The file's bytes, with `metadata` in the header (keys sorted).
    pub fn to_bytes(&self, metadata: Option<HashMap<String, String>>) -> anyhow::Result<Vec<u8>> {
        let mut views = Vec::with_capacity(self.entries.len());
        for (name, dtype, shape, bytes) in &self.entries {
            let view = TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| anyhow::anyhow!("tensor {name}: {e}"))?;
            views.push((name.clone(), view));
        }
        let data = safetensors::tensor::serialize(views, metadata).map_err(|e| anyhow::anyhow!("serializing: {e}"))?;
        canonical_header(data)
    }

    /// Writes atomically (a temporary file beside `path`, synced, then renamed).
    pub fn write(&self, path: &Path, metadata: Option<HashMap<String, String>>) -> anyhow::Result<()> {
        let data = self.to_bytes(metadata).with_context(|| format!("writing {}", path.display()))?;
        super::write_atomic(path, &data)
    }
}

/// Rewrites a serialized safetensors file's JSON header with every map's keys sorted (tensor
/// entries and `__metadata__`), padded with spaces to a multiple of 8 bytes as the crate does.
/// The data section and the offsets in the header are unchanged.
pub fn canonical_header(data: Vec<u8>) -> anyhow::Result<Vec<u8>> {
    ensure!(data.len() >= 8, "safetensors data shorter than its length prefix");
    let n = u64::from_le_bytes(data[..8].try_into().expect("8 bytes")) as usize;
    ensure!(data.len() >= 8 + n, "safetensors header runs past the data");
    let header: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&data[8..8 + n]).context("safetensors header is not a JSON object")?;
    let mut sorted: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    for (k, v) in header {
        let v = if k == "__metadata__" {
            let m: BTreeMap<String, String> = serde_json::from_value(v).context("__metadata__ is not a string map")?;
            serde_json::to_value(m)?
        } else {
            v
        };
        sorted.insert(k, v);
    }
    let mut text = serde_json::to_string(&sorted)?.into_bytes();
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + data.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&data[8 + n..]);
    Ok(out)
}

/// A parsed safetensors file.
pub struct TensorFile {
    path: PathBuf,
    tensors: HashMap<String, (Dtype, Vec<usize>, Vec<u8>)>,
    metadata: HashMap<String, String>,
}

fn from_le<T, const N: usize>(bytes: &[u8], f: impl Fn([u8; N]) -> T) -> Vec<T> {
    bytes.chunks_exact(N).map(|c| f(c.try_into().expect("chunk of N bytes"))).collect()
}

impl TensorFile {
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| anyhow::anyhow!("{} is not a valid safetensors file: {e}", path.display()))?;
        let (_, header) =
            SafeTensors::read_metadata(&bytes).map_err(|e| anyhow::anyhow!("{}: bad header: {e}", path.display()))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let tensors =
            st.tensors().into_iter().map(|(name, v)| (name, (v.dtype(), v.shape().to_vec(), v.data().to_vec()))).collect();
        Ok(Self { path: path.to_path_buf(), tensors, metadata })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Names of every tensor, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        v.sort_unstable();
        v
    }

    fn entry(&self, name: &str, dtype: Dtype) -> anyhow::Result<&(Dtype, Vec<usize>, Vec<u8>)> {
        let e = self.tensors.get(name).with_context(|| format!("{}: tensor {name} missing", self.path.display()))?;
        ensure!(e.0 == dtype, "{}: tensor {name} is {:?}, expected {dtype:?}", self.path.display(), e.0);
        Ok(e)
    }

    fn shaped(&self, name: &str, dtype: Dtype, shape: &[usize]) -> anyhow::Result<&[u8]> {
        let (_, s, bytes) = self.entry(name, dtype)?;
        ensure!(s == shape, "{}: tensor {name} has shape {s:?}, expected {shape:?}", self.path.display());
        Ok(bytes)
    }

    pub fn shape(&self, name: &str) -> anyhow::Result<Vec<usize>> {
        match self.tensors.get(name) {
            Some(e) => Ok(e.1.clone()),
            None => bail!("{}: tensor {name} missing", self.path.display()),
        }
    }

    /// The f32 values of `name`, which must have `shape`.
    pub fn f32_vec(&self, name: &str, shape: &[usize]) -> anyhow::Result<Vec<f32>> {
        Ok(from_le(self.shaped(name, Dtype::F32, shape)?, f32::from_le_bytes))
    }

    pub fn f32(&self, name: &str, shape: &[usize], device: &Device) -> anyhow::Result<Tensor> {
        let v = self.f32_vec(name, shape)?;
        Tensor::from_vec(v, shape, device).with_context(|| format!("{}: tensor {name}", self.path.display()))
    }

    pub fn f64_vec(&self, name: &str, shape: &[usize]) -> anyhow::Result<Vec<f64>> {
        Ok(from_le(self.shaped(name, Dtype::F64, shape)?, f64::from_le_bytes))
    }

    pub fn u32s(&self, name: &str, len: usize) -> anyhow::Result<Vec<u32>> {
        Ok(from_le(self.shaped(name, Dtype::U32, &[len])?, u32::from_le_bytes))
    }

    pub fn u64s(&self, name: &str, len: usize) -> anyhow::Result<Vec<u64>> {
        Ok(from_le(self.shaped(name, Dtype::U64, &[len])?, u64::from_le_bytes))
    }

    pub fn u8s(&self, name: &str, len: usize) -> anyhow::Result<Vec<u8>> {
        Ok(self.shaped(name, Dtype::U8, &[len])?.to_vec())
    }
}

/// Saves a ChaCha8 generator's full state (seed, stream, word position) under `prefix`.
pub fn put_rng(w: &mut TensorFileWriter, prefix: &str, rng: &rand_chacha::ChaCha8Rng) {
    let pos = rng.get_word_pos();
    w.u8s(&format!("{prefix}.seed"), &rng.get_seed());
    w.u64s(&format!("{prefix}.stream_word_pos"), &[rng.get_stream(), pos as u64, (pos >> 64) as u64]);
}

pub fn get_rng(f: &TensorFile, prefix: &str) -> anyhow::Result<rand_chacha::ChaCha8Rng> {
    use rand::SeedableRng;
    let seed: [u8; 32] =
        f.u8s(&format!("{prefix}.seed"), 32)?.try_into().map_err(|_| anyhow::anyhow!("{prefix}.seed: wrong length"))?;
    let s = f.u64s(&format!("{prefix}.stream_word_pos"), 3)?;
    let mut rng = rand_chacha::ChaCha8Rng::from_seed(seed);
    rng.set_stream(s[0]);
    rng.set_word_pos(u128::from(s[1]) | (u128::from(s[2]) << 64));
    Ok(rng)
}
