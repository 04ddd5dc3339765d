//! The exported policy: the actor alone as safetensors in PyTorch's `[out, in]` convention, with
//! the metadata a user needs to run it elsewhere (docs/policy-format.md), and its reader.
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, ensure, Context};
use candle_core::{Device, Tensor};

use super::actor::Actor;
use crate::nn::kernels::Kernels;
use crate::nn::mlp::{Dense, Mlp};
use crate::config::Activation;
use crate::io::tensorfile::{TensorFile, TensorFileWriter};

/// Metadata keys [`Actor::export`] reserves for itself.
pub const EXPORT_FORMAT_KEY: &str = "cspr.format";
pub const EXPORT_FORMAT: &str = "cspr-sac-actor-v1";
const EXPORT_ACTIVATION_KEY: &str = "cspr.actor.activation";
const EXPORT_LOG_STD_MIN_KEY: &str = "cspr.actor.log_std_min";
const EXPORT_LOG_STD_MAX_KEY: &str = "cspr.actor.log_std_max";

impl Actor {
    /// Writes the actor alone (f32, safetensors) with these documented names and layouts
    /// (`H_i` the hidden sizes, `n` the number of hidden layers):
    /// `actor.fc{i}.weight [H_i, in_i]`, `actor.fc{i}.bias [H_i]` for `i < n`,
    /// `actor.mean.weight [act_dim, H_last]`, `actor.mean.bias [act_dim]`,
    /// `actor.log_std.weight [act_dim, H_last]`, `actor.log_std.bias [act_dim]`.
    /// Forward: `h = act(W x + b)` per hidden layer, `mean = W_mean h + b_mean`,
    /// `log_std = clamp(W_log_std h + b_log_std)`, action `tanh(mean)` (deterministic).
    /// `metadata` goes into the header with the activation and log-std bounds under the
    /// reserved keys `cspr.*`.
    pub fn export(&self, path: &Path, metadata: HashMap<String, String>) -> anyhow::Result<()> {
        let mut meta = metadata;
        for k in meta.keys() {
            ensure!(!k.starts_with("cspr."), "metadata key {k:?} is reserved (prefix \"cspr.\")");
        }
        meta.insert(EXPORT_FORMAT_KEY.into(), EXPORT_FORMAT.into());
        meta.insert(EXPORT_ACTIVATION_KEY.into(), activation_name(self.mlp.activation).into());
        meta.insert(EXPORT_LOG_STD_MIN_KEY.into(), format!("{:?}", self.log_std_min));
        meta.insert(EXPORT_LOG_STD_MAX_KEY.into(), format!("{:?}", self.log_std_max));
        let mut w = TensorFileWriter::default();
        let n = self.mlp.layers.len();
        let a = self.act_dim;
        for (l, d) in self.mlp.layers.iter().enumerate() {
            let wt = d.weight.squeeze(0)?.t()?; // [out, in]
            let b = d.bias.flatten_all()?;
            if l + 1 < n {
                w.f32(&format!("actor.fc{l}.weight"), &wt)?;
                w.f32(&format!("actor.fc{l}.bias"), &b)?;
            } else {
                w.f32("actor.mean.weight", &wt.narrow(0, 0, a)?)?;
                w.f32("actor.mean.bias", &b.narrow(0, 0, a)?)?;
                w.f32("actor.log_std.weight", &wt.narrow(0, a, a)?)?;
                w.f32("actor.log_std.bias", &b.narrow(0, a, a)?)?;
            }
        }
        w.write(path, Some(meta))
    }

    /// Reads a file written by [`Actor::export`]; returns the actor and the header metadata.
    pub fn load_exported(path: &Path, device: &Device) -> anyhow::Result<(Actor, HashMap<String, String>)> {
        let f = TensorFile::read(path)?;
        let ctx = || format!("actor file {}", path.display());
        let meta = f.metadata().clone();
        match meta.get(EXPORT_FORMAT_KEY) {
            Some(v) if v == EXPORT_FORMAT => {}
            other => bail!("{}: metadata {EXPORT_FORMAT_KEY} is {other:?}, expected {EXPORT_FORMAT:?}", ctx()),
        }
        let get = |k: &str| meta.get(k).with_context(|| format!("{}: metadata {k} missing", ctx()));
        let activation = parse_activation(get(EXPORT_ACTIVATION_KEY)?).with_context(ctx)?;
        let log_std_min: f64 = get(EXPORT_LOG_STD_MIN_KEY)?.parse().with_context(ctx)?;
        let log_std_max: f64 = get(EXPORT_LOG_STD_MAX_KEY)?.parse().with_context(ctx)?;
        let mut hidden = 0;
        while f.contains(&format!("actor.fc{hidden}.weight")) {
            hidden += 1;
        }
        let mut layers = Vec::with_capacity(hidden + 1);
        let mut fan_in = None;
        for l in 0..hidden {
            let name = format!("actor.fc{l}.weight");
            let shape = f.shape(&name)?;
            ensure!(shape.len() == 2, "{}: {name} has shape {shape:?}, expected [out, in]", ctx());
            if let Some(p) = fan_in {
                ensure!(shape[1] == p, "{}: {name} takes {} inputs, previous layer gives {p}", ctx(), shape[1]);
            }
            let w = f.f32(&name, &shape, device)?;
            let b = f.f32(&format!("actor.fc{l}.bias"), &[shape[0]], device)?;
            layers.push(dense_from_export(&w, &b)?);
            fan_in = Some(shape[0]);
        }
        let wm_shape = f.shape("actor.mean.weight")?;
        ensure!(wm_shape.len() == 2, "{}: actor.mean.weight has shape {wm_shape:?}", ctx());
        let (a, h) = (wm_shape[0], wm_shape[1]);
        ensure!(a > 0 && h > 0, "{}: actor.mean.weight has shape {wm_shape:?}", ctx());
        if let Some(p) = fan_in {
            ensure!(h == p, "{}: actor.mean.weight takes {h} inputs, last hidden layer gives {p}", ctx());
        }
        let wm = f.f32("actor.mean.weight", &[a, h], device)?;
        let bm = f.f32("actor.mean.bias", &[a], device)?;
        let ws = f.f32("actor.log_std.weight", &[a, h], device)?;
        let bs = f.f32("actor.log_std.bias", &[a], device)?;
        let w = Tensor::cat(&[&wm, &ws], 0)?;
        let b = Tensor::cat(&[&bm, &bs], 0)?;
        layers.push(dense_from_export(&w, &b)?);
        let kernels = Kernels::for_device(device, false);
        let mlp = Mlp::from_layers(layers, activation, kernels).with_context(ctx)?;
        let actor = Actor::from_mlp(mlp, a, log_std_min, log_std_max).with_context(ctx)?;
        Ok((actor, meta))
    }
}

fn dense_from_export(w_out_in: &Tensor, b: &Tensor) -> anyhow::Result<Dense> {
    let (out, _) = w_out_in.dims2()?;
    Ok(Dense {
        weight: w_out_in.t()?.contiguous()?.unsqueeze(0)?,
        bias: b.reshape((1, 1, out))?,
    })
}

pub(crate) fn activation_name(a: Activation) -> &'static str {
    match a {
        Activation::Relu => "relu",
        Activation::Tanh => "tanh",
    }
}

pub(crate) fn parse_activation(s: &str) -> anyhow::Result<Activation> {
    match s {
        "relu" => Ok(Activation::Relu),
        "tanh" => Ok(Activation::Tanh),
        _ => bail!("unknown activation {s:?}"),
    }
}
