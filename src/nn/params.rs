//! Where a learner's state comes from: one [`StateSource`] for a fresh learner (seeded
//! initialisation), a loaded one (a checkpoint file) and one given as named tensors (networks
//! made elsewhere, e.g. by stable-baselines3), so all are assembled by the same code.
//!
//! Tensors are named and fetched through candle-nn's `VarBuilder` (`vb.pp("actor").pp("fc0")`,
//! `get_with_hints(shape, "weight", init)`, the ecosystem's naming, which is also the checkpoint's).
//! The backend behind it either draws the initialisation from the learner's seeded ChaCha8
//! stream, in request order (PyTorch's `nn.Linear` bounds come as `Init::Uniform` hints; zeros for
//! optimizer moments as `Init::Const(0.0)`), or reads the file, checking every shape. Counters and
//! RNG states, which are not tensors, come from the same source.
use std::collections::HashMap;
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::io::tensorfile::{get_rng, TensorFile};

/// The state of a learner: fresh from a seed, or loaded from a checkpoint file.
pub enum StateSource<'a> {
    /// Everything random derives from `seed`: the initialisation is drawn from its ChaCha8
    /// stream [`INIT_STREAM`] in request order; generators are its other streams. `aliases` maps
    /// a prefix to another whose tensors it starts as a copy of (the target critics start as the
    /// critics).
    Fresh { seed: u64, aliases: Vec<(String, String)> },
    /// Read everything from a file written by `Learner::save`.
    File(&'a TensorFile),
    /// Named tensors in the checkpoint's names and layouts: every network parameter must be
    /// there; what is initialised to a constant (log-alpha, optimizer moments) may be left out
    /// and takes that constant. Counters start at 0, generators as [`StateSource::Fresh`]'s.
    Given { tensors: &'a HashMap<String, Tensor>, seed: u64 },
}

impl StateSource<'_> {
    /// A `VarBuilder` over this source (f32 on `device`).
    pub fn var_builder(&self, device: &Device) -> VarBuilder<'_> {
        let backend: Box<dyn SimpleBackend + '_> = match self {
            StateSource::Fresh { seed, aliases } => Box::new(FreshBackend {
                rng: Mutex::new(stream(*seed, INIT_STREAM)),
                drawn: Mutex::new(HashMap::new()),
                aliases: aliases.clone(),
            }),
            StateSource::File(f) => Box::new(FileBackend { file: f }),
            StateSource::Given { tensors, .. } => Box::new(GivenBackend { tensors }),
        };
        VarBuilder::from_backend(backend, DType::F32, device.clone())
    }

    /// A counter (`[1]` u64 in the file); 0 when fresh.
    pub fn counter(&self, name: &str) -> anyhow::Result<u64> {
        match self {
            StateSource::Fresh { .. } | StateSource::Given { .. } => Ok(0),
            StateSource::File(f) => Ok(f.u64s(name, 1)?[0]),
        }
    }

    /// A generator: stream `fresh_stream` of the seed when fresh, else its state in the file.
    pub fn rng(&self, name: &str, fresh_stream: u64) -> anyhow::Result<ChaCha8Rng> {
        match self {
            StateSource::Fresh { seed, .. } | StateSource::Given { seed, .. } => Ok(stream(*seed, fresh_stream)),
            StateSource::File(f) => get_rng(f, name),
        }
    }
}

/// The ChaCha8 stream the initialisation of a fresh source is drawn from.
pub const INIT_STREAM: u64 = 0;

/// Stream `s` of the ChaCha8 generator seeded with `seed`.
pub fn stream(seed: u64, s: u64) -> ChaCha8Rng {
    use rand::SeedableRng;
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(s);
    r
}

fn err(msg: String) -> candle_core::Error {
    candle_core::Error::Msg(msg)
}

/// Fresh values: `Init::Uniform` draws from the seeded stream, `Init::Const` fills.
struct FreshBackend {
    rng: Mutex<ChaCha8Rng>,
    /// Tensors handed out so far, by name (aliases copy from here).
    drawn: Mutex<HashMap<String, Tensor>>,
    aliases: Vec<(String, String)>,
}

impl SimpleBackend for FreshBackend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut drawn = self.drawn.lock().map_err(|_| err("parameter source poisoned".into()))?;
        for (alias, source) in &self.aliases {
            if let Some(rest) = name.strip_prefix(&format!("{alias}.")) {
                let src = format!("{source}.{rest}");
                let t = drawn.get(&src).ok_or_else(|| err(format!("{name}: starts as {src}, which was not created before it")))?;
                if t.shape() != &s {
                    return Err(err(format!("{name}: shape {s:?}, its source {src} has {:?}", t.shape())));
                }
                return t.copy();
            }
        }
        let n = s.elem_count();
        let t = match h {
            Init::Const(v) => Tensor::full(v as f32, s, dev)?,
            Init::Uniform { lo, up } => {
                let mut rng = self.rng.lock().map_err(|_| err("parameter rng poisoned".into()))?;
                let v: Vec<f32> = (0..n).map(|_| rng.random_range(lo..up) as f32).collect();
                Tensor::from_vec(v, s, dev)?
            }
            other => return Err(err(format!("{name}: unsupported initialisation {other:?}"))),
        }
        .to_dtype(dtype)?;
        drawn.insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        Err(err(format!("{name}: a fresh parameter needs a shape and an initialisation")))
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// Values read from a checkpoint file, shape-checked.
struct FileBackend<'a> {
    file: &'a TensorFile,
}

impl SimpleBackend for FileBackend<'_> {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.file.f32(name, s.dims(), dev).map_err(|e| err(format!("{e:#}")))?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let shape = self.file.shape(name).map_err(|e| err(format!("{e:#}")))?;
        self.get(Shape::from(shape), name, Init::Const(0.0), dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.file.contains(name)
    }
}

/// Values from a map of named tensors, shape-checked; constants where a name is absent and its
/// initialisation is one.
struct GivenBackend<'a> {
    tensors: &'a HashMap<String, Tensor>,
}

impl SimpleBackend for GivenBackend<'_> {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match (self.tensors.get(name), h) {
            // A copy: the learner updates its tensors in place (Polyak), the caller's must not change.
            (Some(t), _) if t.shape() == &s => t.to_device(dev)?.to_dtype(dtype)?.copy(),
            (Some(t), _) => Err(err(format!("{name}: given with shape {:?}, expected {s:?}", t.dims()))),
            (None, Init::Const(v)) => Tensor::full(v as f32, s, dev)?.to_dtype(dtype),
            (None, _) => Err(err(format!("{name}: not among the given tensors"))),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.tensors.get(name).ok_or_else(|| err(format!("{name}: not among the given tensors")))?;
        t.to_device(dev)?.to_dtype(dtype)?.copy()
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}
