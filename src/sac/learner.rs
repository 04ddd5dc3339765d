//! The SAC learner: all networks, target critics, temperature, optimizer states, RNGs and
//! counters in one value; [`Learner::update`] orders the steps of one gradient update the way
//! stable-baselines does (the paper's library):
//!
//! 1. critic target with the target critics and the current actor and alpha ([`losses::critic_target`]);
//! 2. critic step on [`losses::critic_loss`];
//! 3. actor step on [`losses::actor_loss`], against the critics just updated;
//! 4. temperature step on [`losses::alpha_loss`] (alpha in steps 1 and 3 is the value before it);
//! 5. Polyak update of the target critics every `target_update_interval` updates.
//!
//! An update is all or nothing: every step is first computed into fresh tensors and checked
//! (batch, losses and gradients finite); only then is anything replaced. A non-finite value
//! returns an error and leaves the learner exactly as it was.
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, ensure, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::actor::Actor;
use crate::nn::adam::{Adam, AdamConfig};
use super::critic::Critic;
use super::export::activation_name;
use crate::nn::kernels::{ensure_finite, Kernels};
use super::losses;
use crate::nn::mlp::Mlp;
use crate::nn::params::StateSource;
use super::Batch;
use crate::config::SacConfig;
use crate::io::tensorfile::{put_rng, TensorFile, TensorFileWriter};

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
    /// The temperature used in this update (before its own step).
    pub alpha: f32,
    /// 0 with a fixed alpha.
    pub alpha_loss: f32,
    /// `-mean log pi(a|s)` over the batch.
    pub entropy: f32,
    /// Mean of both critics on the batch's `(obs, action)`.
    pub q_mean: f32,
}

/// The whole SAC learner state.
pub struct Learner {
    cfg: SacConfig,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    kernels: Kernels,
    actor: Actor,
    critic: Critic,
    critic_target: Critic,
    /// `[1]` f32.
    log_alpha: Tensor,
    opt_actor: Adam,
    opt_critic: Adam,
    opt_alpha: Adam,
    /// Noise of the updates.
    rng_update: ChaCha8Rng,
    /// Noise of [`Learner::act`].
    rng_act: ChaCha8Rng,
    updates: u64,
    /// Threads an update's rows are split over (CPU), and their pool (None for one thread).
    threads: usize,
    pool: Option<std::sync::Arc<rayon::ThreadPool>>,
}

const FORMAT_KEY: &str = "cspr.format";
const FORMAT: &str = "cspr-sac-learner-v1";
/// ChaCha8 streams of the seed (stream 0 initialises the networks: `params::INIT_STREAM`).
const RNG_STREAM_UPDATE: u64 = 1;
const RNG_STREAM_ACT: u64 = 2;

fn check_config(cfg: &SacConfig) -> anyhow::Result<()> {
    ensure!((0.0..=1.0).contains(&cfg.gamma), "gamma {} not in [0, 1]", cfg.gamma);
    ensure!((0.0..=1.0).contains(&cfg.tau), "tau {} not in [0, 1]", cfg.tau);
    for (name, lr) in [("lr_actor", cfg.lr_actor), ("lr_critic", cfg.lr_critic), ("lr_alpha", cfg.lr_alpha)] {
        ensure!(lr.is_finite() && lr >= 0.0, "{name} {lr} must be finite and >= 0");
    }
    ensure!((0.0..1.0).contains(&cfg.adam_beta1), "adam_beta1 {} not in [0, 1)", cfg.adam_beta1);
    ensure!((0.0..1.0).contains(&cfg.adam_beta2), "adam_beta2 {} not in [0, 1)", cfg.adam_beta2);
    ensure!(cfg.adam_eps > 0.0, "adam_eps must be > 0");
    ensure!(cfg.alpha_init.is_finite() && cfg.alpha_init > 0.0, "alpha_init {} must be > 0", cfg.alpha_init);
    ensure!(cfg.target_update_interval >= 1, "target_update_interval must be >= 1");
    ensure!(cfg.log_std_min < cfg.log_std_max, "log_std_min must be below log_std_max");
    Ok(())
}

fn adam_config(lr: f64, cfg: &SacConfig) -> AdamConfig {
    AdamConfig { lr, beta1: cfg.adam_beta1, beta2: cfg.adam_beta2, eps: cfg.adam_eps }
}

/// `"{prefix}.fc{l}.weight"`, `"{prefix}.fc{l}.bias"`, in [`Mlp::params`] order.
fn param_names(prefix: &str, layers: usize) -> Vec<String> {
    (0..layers).flat_map(|l| [format!("{prefix}.fc{l}.weight"), format!("{prefix}.fc{l}.bias")]).collect()
}

/// Adam's state for `params` (named `names`) under `adam.{opt}`: moments `m.{name}`, `v.{name}`
/// (zeros when fresh) and the step count `adam.{opt}.step`.
fn adam_from(
    vb: &VarBuilder,
    source: &StateSource,
    opt: &str,
    cfg: AdamConfig,
    names: &[String],
    params: &[Tensor],
    kernels: Kernels,
) -> anyhow::Result<Adam> {
    let vo = vb.pp("adam").pp(opt);
    let mut m = Vec::with_capacity(params.len());
    let mut v = Vec::with_capacity(params.len());
    for (name, p) in names.iter().zip(params) {
        m.push(vo.pp("m").get_with_hints(p.shape(), name, Init::Const(0.0))?);
        v.push(vo.pp("v").get_with_hints(p.shape(), name, Init::Const(0.0))?);
    }
    let step = source.counter(&format!("adam.{opt}.step"))?;
    Ok(Adam { cfg, step, m, v, kernels })
}

impl Learner {
    /// A fresh learner; every random number derives from `seed`.
    pub fn new(obs_dim: usize, act_dim: usize, cfg: &SacConfig, device: &Device, seed: u64) -> anyhow::Result<Self> {
        let aliases = vec![("critic_target".to_string(), "critic".to_string())];
        Self::assemble(obs_dim, act_dim, cfg, device, &StateSource::Fresh { seed, aliases })
    }

    /// A learner whose networks are `tensors`, named and laid out as in [`Learner::save`]
    /// (`actor.fc{l}.weight` `[1, in, out]`, `critic.fc{l}.weight` `[2, in, out]`, biases
    /// `[members, 1, out]`, `critic_target.*`, optionally `log_alpha` and Adam moments, else their
    /// initial values); counters at 0, generators from `seed`. For networks made elsewhere.
    pub fn from_tensors(
        obs_dim: usize,
        act_dim: usize,
        cfg: &SacConfig,
        device: &Device,
        tensors: &HashMap<String, Tensor>,
        seed: u64,
    ) -> anyhow::Result<Self> {
        Self::assemble(obs_dim, act_dim, cfg, device, &StateSource::Given { tensors, seed })
    }

    /// The learner whose state `source` gives: the one constructor of fresh and loaded learners.
    fn assemble(obs_dim: usize, act_dim: usize, cfg: &SacConfig, device: &Device, source: &StateSource) -> anyhow::Result<Self> {
        check_config(cfg)?;
        ensure!(obs_dim > 0 && act_dim > 0, "obs_dim and act_dim must be positive");
        let kernels = Kernels::for_device(device, cfg.generic_kernels);
        let vb = source.var_builder(device);
        let actor = Actor::new(&vb.pp("actor"), obs_dim, act_dim, cfg, kernels)?;
        let critic = Critic::new(&vb.pp("critic"), obs_dim, act_dim, cfg, kernels)?;
        let critic_target = Critic::new(&vb.pp("critic_target"), obs_dim, act_dim, cfg, kernels)?;
        let log_alpha = vb.get_with_hints(1, "log_alpha", Init::Const(cfg.alpha_init.ln()))?;
        let (na, nc) = (actor.mlp.layers.len(), critic.mlp.layers.len());
        let opt_actor =
            adam_from(&vb, source, "actor", adam_config(cfg.lr_actor, cfg), &param_names("actor", na), &actor.mlp.params(), kernels)?;
        let opt_critic = adam_from(
            &vb,
            source,
            "critic",
            adam_config(cfg.lr_critic, cfg),
            &param_names("critic", nc),
            &critic.mlp.params(),
            kernels,
        )?;
        let opt_alpha = adam_from(
            &vb,
            source,
            "alpha",
            adam_config(cfg.lr_alpha, cfg),
            &["log_alpha".to_string()],
            std::slice::from_ref(&log_alpha),
            kernels,
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            obs_dim,
            act_dim,
            device: device.clone(),
            kernels,
            actor,
            critic,
            critic_target,
            log_alpha,
            opt_actor,
            opt_critic,
            opt_alpha,
            rng_update: source.rng("rng.update", RNG_STREAM_UPDATE)?,
            rng_act: source.rng("rng.act", RNG_STREAM_ACT)?,
            updates: source.counter("updates")?,
            threads: 1,
            pool: None,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn config(&self) -> &SacConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    pub fn critic(&self) -> &Critic {
        &self.critic
    }

    pub fn critic_target(&self) -> &Critic {
        &self.critic_target
    }

    pub fn optimizers(&self) -> (&Adam, &Adam, &Adam) {
        (&self.opt_actor, &self.opt_critic, &self.opt_alpha)
    }

    /// Split every update's rows over `threads` threads (CPU kernels only; other devices ignore
    /// it). The result depends on the number of threads (the order of the gradient sums) and on
    /// nothing else: for a given count, runs are deterministic.
    pub fn set_threads(&mut self, threads: usize) -> anyhow::Result<()> {
        ensure!(threads >= 1, "the learner needs at least one thread");
        if threads == self.threads {
            return Ok(());
        }
        self.pool = if threads > 1 {
            // The caller runs one part of every split (kernels::fork_join): one thread fewer.
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads - 1)
                .thread_name(|i| format!("cspr-learner-{i}"))
                // The pool's threads only run the learner's work: they flush denormals for good.
                .start_handler(|_| std::mem::forget(crate::nn::kernels::FlushDenormals::new()))
                .build()
                .map_err(|e| anyhow::anyhow!("cannot start {threads} learner threads: {e}"))?;
            Some(std::sync::Arc::new(pool))
        } else {
            None
        };
        self.threads = threads;
        Ok(())
    }

    /// Threads an update is split over.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Gradient updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Scale every learning rate to `scale` times its configured value (a schedule the trainer
    /// computes from its counters, so a resumed run follows the same one).
    pub fn set_lr_scale(&mut self, scale: f64) {
        self.opt_actor.cfg.lr = self.cfg.lr_actor * scale;
        self.opt_critic.cfg.lr = self.cfg.lr_critic * scale;
        self.opt_alpha.cfg.lr = self.cfg.lr_alpha * scale;
    }

    pub fn log_alpha(&self) -> anyhow::Result<f32> {
        Ok(self.log_alpha.to_vec1::<f32>()?[0])
    }

    /// The current temperature `exp(log_alpha)`.
    pub fn alpha(&self) -> anyhow::Result<f32> {
        Ok(self.log_alpha.exp()?.to_vec1::<f32>()?[0])
    }

    /// The entropy target: `cfg.target_entropy`, or `-act_dim`.
    pub fn target_entropy(&self) -> f64 {
        self.cfg.target_entropy.unwrap_or(-(self.act_dim as f64))
    }

    /// Standard-normal noise `[rows, act_dim]` from `rng`.
    fn noise(&self, rng: &mut ChaCha8Rng, rows: usize) -> anyhow::Result<Tensor> {
        let v: Vec<f32> = (0..rows * self.act_dim).map(|_| StandardNormal.sample(rng)).collect();
        Ok(Tensor::from_vec(v, (rows, self.act_dim), &self.device)?)
    }

    /// Actions in `[-1, 1]`, `[N, act_dim]`, for `obs: [N, obs_dim]`: `tanh(mean)` if
    /// `deterministic`, else `tanh(mean + std eps)` with `eps` from the learner's own seeded RNG.
    pub fn act(&mut self, obs: &Tensor, deterministic: bool) -> anyhow::Result<Tensor> {
        let (n, d) = obs.dims2().context("act: obs must be [N, obs_dim]")?;
        ensure!(d == self.obs_dim, "act: obs has {d} columns, expected {}", self.obs_dim);
        if n == 0 {
            return Ok(Tensor::zeros((0, self.act_dim), DType::F32, &self.device)?);
        }
        let obs = obs.to_dtype(DType::F32)?;
        let dist = self.actor.distribution(&obs)?;
        if deterministic {
            return dist.mode();
        }
        let mut rng = self.rng_act.clone();
        let eps = self.noise(&mut rng, n)?;
        let a = dist.rsample(&eps)?.action;
        self.rng_act = rng;
        Ok(a)
    }

    /// One gradient update (critic, actor, temperature, Polyak) on `batch`, its policy noise
    /// from the learner's own stream. On error nothing changed.
    pub fn update(&mut self, batch: &Batch) -> anyhow::Result<UpdateStats> {
        let mut rng = self.rng_update.clone();
        // stable-baselines draws the policy sample at obs first, then at next_obs.
        let eps_pi = self.noise(&mut rng, batch.len())?;
        let eps_next = self.noise(&mut rng, batch.len())?;
        let stats = self.update_on(batch, &eps_pi, &eps_next)?;
        self.rng_update = rng;
        Ok(stats)
    }

    /// [`Learner::update`] with the standard-normal noise given, `[B, act_dim]` each: `eps_pi`
    /// samples the policy at `batch.obs` (actor and temperature losses), `eps_next` at
    /// `batch.next_obs` (the critics' target). The learner's noise stream is not used, so an
    /// update can be replayed beside another implementation's.
    pub fn update_with_noise(&mut self, batch: &Batch, eps_pi: &Tensor, eps_next: &Tensor) -> anyhow::Result<UpdateStats> {
        // Checked here, not in `update_on`: the learner's own draws are well-formed by construction.
        let b = batch.len();
        for (name, eps) in [("eps_pi", eps_pi), ("eps_next", eps_next)] {
            ensure!(eps.dims() == [b, self.act_dim], "{name} has shape {:?}, expected [{b}, {}]", eps.dims(), self.act_dim);
            ensure!(eps.dtype() == DType::F32, "{name} is {:?}, expected f32", eps.dtype());
        }
        ensure_finite(&[eps_pi.clone(), eps_next.clone()], "the policy noise", self.kernels)?;
        self.update_on(batch, eps_pi, eps_next)
    }

    /// The update itself, on well-formed noise. On error nothing changed.
    fn update_on(&mut self, batch: &Batch, eps_pi: &Tensor, eps_next: &Tensor) -> anyhow::Result<UpdateStats> {
        let _ftz = crate::nn::kernels::FlushDenormals::new();
        batch.check(self.obs_dim, self.act_dim)?;
        ensure_finite(&batch.tensors().map(|t| t.clone()), "the batch", self.kernels)?;
        let cfg = &self.cfg;
        let alpha = f64::from(self.alpha()?);

        // On the CPU the rows are split over the learner's threads, each part in blocks of rows
        // that stay in cache.
        let split = match self.kernels {
            Kernels::CpuFused => losses::RowSplit {
                pool: self.pool.as_deref(),
                parts: self.threads,
                block_rows: if cfg.cpu_chunk_rows > 0 { cfg.cpu_chunk_rows } else { usize::MAX },
            },
            Kernels::Generic => losses::RowSplit::blocks(usize::MAX),
        };

        // Critics: the target and the loss of each part's rows in one pass.
        let c = losses::critic_step_split(&self.actor, &self.critic_target, &self.critic, batch, eps_next, alpha, cfg.bootstrap_discount(), &split)?;
        ensure!(c.loss.is_finite(), "critic loss is {} (update {})", c.loss, self.updates);
        let c_grads = c.grads.flat();
        ensure_finite(&c_grads, "the critic gradients", self.kernels)?;
        let critic_step = self.opt_critic.propose_on(&self.critic.mlp.params(), &c_grads, self.pool.as_deref())?;
        let mut critic = self.critic.clone();
        critic.mlp.set_params(critic_step.params.clone())?;

        // During `actor_delay_updates` the critics' step is the whole update.
        if self.updates < cfg.actor_delay_updates {
            self.opt_critic.commit(critic_step);
            self.critic = critic;
            return self.finish_update(UpdateStats {
                critic_loss: c.loss,
                actor_loss: f32::NAN,
                alpha: alpha as f32,
                alpha_loss: f32::NAN,
                entropy: f32::NAN,
                q_mean: c.q_mean,
            });
        }

        // Actor, against the updated critics.
        let a = losses::actor_loss_split(&self.actor, &critic, &batch.obs, eps_pi, alpha, &split)?;
        ensure!(a.loss.is_finite(), "actor loss is {} (update {})", a.loss, self.updates);
        let a_grads = a.grads.flat();
        ensure_finite(&a_grads, "the actor gradients", self.kernels)?;
        let actor_step = self.opt_actor.propose_on(&self.actor.mlp.params(), &a_grads, self.pool.as_deref())?;
        let mut actor = self.actor.clone();
        actor.mlp.set_params(actor_step.params.clone())?;

        // Temperature.
        let (alpha_loss, alpha_step) = if cfg.auto_alpha {
            let log_alpha = f64::from(self.log_alpha()?);
            let l = losses::alpha_loss(log_alpha, f64::from(a.log_prob_mean), self.target_entropy());
            ensure!(l.loss.is_finite() && l.grad.is_finite(), "alpha loss is {} (update {})", l.loss, self.updates);
            let g = Tensor::from_vec(vec![l.grad], 1, &self.device)?;
            let s = self.opt_alpha.propose(std::slice::from_ref(&self.log_alpha), &[g])?;
            (l.loss, Some(s))
        } else {
            (0.0, None)
        };

        // Commit.
        self.opt_critic.commit(critic_step);
        self.critic = critic;
        self.opt_actor.commit(actor_step);
        self.actor = actor;
        if let Some(s) = alpha_step {
            let mut p = self.opt_alpha.commit(s);
            self.log_alpha = p.remove(0);
        }
        self.finish_update(UpdateStats {
            critic_loss: c.loss,
            actor_loss: a.loss,
            alpha: alpha as f32,
            alpha_loss,
            entropy: -a.log_prob_mean,
            q_mean: c.q_mean,
        })
    }

    /// The end of every update: the targets' Polyak step, the count.
    fn finish_update(&mut self, stats: UpdateStats) -> anyhow::Result<UpdateStats> {
        if self.updates.is_multiple_of(self.cfg.target_update_interval as u64) {
            self.critic_target.mlp.polyak_from_on(&self.critic.mlp, self.cfg.tau, self.pool.as_deref())?;
        }
        self.updates += 1;
        Ok(stats)
    }

    /// Matmul flops of one [`Learner::update`] at batch `b`, counting the matmuls it runs.
    pub fn update_flops(&self, b: usize) -> f64 {
        let fa = self.actor.mlp.forward_flops(b);
        let fa0 = self.actor.mlp.layer_flops(b)[0];
        let fc = self.critic.mlp.forward_flops(b);
        let fc0 = self.critic.mlp.layer_flops(b)[0];
        let h1 = self.critic.mlp.sizes()[1] as f64;
        let fc0_action = 2.0 * 2.0 * (b as f64) * h1 * self.act_dim as f64;
        // Critic backward for the action only; on the CPU each row goes through one twin.
        let critic_action_bwd = match self.kernels {
            Kernels::CpuFused => (fc - fc0 + fc0_action) / 2.0,
            Kernels::Generic => fc - fc0 + fc0_action,
        };
        // actor forward at next_obs and obs; target critic forward; critic forward twice
        // (loss, actor loss); critic backward (weights + inputs past layer 0); critic backward
        // for the action; actor backward (weights + inputs past layer 0).
        2.0 * fa + fc + 2.0 * fc + (fc + fc - fc0) + critic_action_bwd + (fa + fa - fa0)
    }

    /// Every tensor of the state, with its checkpoint name (f32 parameters, moments, log-alpha).
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        let nets: [(&str, &Mlp); 3] =
            [("actor", &self.actor.mlp), ("critic", &self.critic.mlp), ("critic_target", &self.critic_target.mlp)];
        for (prefix, mlp) in nets {
            out.extend(param_names(prefix, mlp.layers.len()).into_iter().zip(mlp.params()));
        }
        out.push(("log_alpha".to_string(), self.log_alpha.clone()));
        let opts: [(&str, &Adam, Vec<String>); 3] = [
            ("actor", &self.opt_actor, param_names("actor", self.actor.mlp.layers.len())),
            ("critic", &self.opt_critic, param_names("critic", self.critic.mlp.layers.len())),
            ("alpha", &self.opt_alpha, vec!["log_alpha".to_string()]),
        ];
        for (name, opt, pnames) in opts {
            for (p, (m, v)) in pnames.iter().zip(opt.m.iter().zip(&opt.v)) {
                out.push((format!("adam.{name}.m.{p}"), m.clone()));
                out.push((format!("adam.{name}.v.{p}"), v.clone()));
            }
        }
        out
    }

    /// Saves the whole state (safetensors): parameters of actor, critics and target critics,
    /// log-alpha, Adam moments and step counts, the update counter and both RNG states.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut w = TensorFileWriter::default();
        for (name, t) in self.state_tensors() {
            w.f32(&name, &t)?;
        }
        w.u64s("updates", &[self.updates]);
        w.u64s("adam.actor.step", &[self.opt_actor.step]);
        w.u64s("adam.critic.step", &[self.opt_critic.step]);
        w.u64s("adam.alpha.step", &[self.opt_alpha.step]);
        put_rng(&mut w, "rng.update", &self.rng_update);
        put_rng(&mut w, "rng.act", &self.rng_act);
        let mut meta = HashMap::new();
        meta.insert(FORMAT_KEY.to_string(), FORMAT.to_string());
        meta.insert("obs_dim".to_string(), self.obs_dim.to_string());
        meta.insert("act_dim".to_string(), self.act_dim.to_string());
        meta.insert("activation".to_string(), activation_name(self.cfg.activation).to_string());
        meta.insert("config".to_string(), serde_json::to_string(&self.cfg)?);
        w.write(path, Some(meta)).with_context(|| format!("saving the learner to {}", path.display()))
    }

    /// Loads a state written by [`Learner::save`] onto `device`, with `cfg` for the
    /// hyperparameters. The network architecture (hidden sizes, activation, log-std bounds) must
    /// match the file's; every mismatch or malformed entry is an error.
    pub fn load(path: &Path, cfg: &SacConfig, device: &Device) -> anyhow::Result<Self> {
        check_config(cfg)?;
        let f = TensorFile::read(path)?;
        let p = path.display();
        let meta = f.metadata();
        match meta.get(FORMAT_KEY) {
            Some(v) if v == FORMAT => {}
            other => bail!("{p}: metadata {FORMAT_KEY} is {other:?}, expected {FORMAT:?} (not a learner checkpoint)"),
        }
        let get = |k: &str| meta.get(k).with_context(|| format!("{p}: metadata {k} missing"));
        let obs_dim: usize = get("obs_dim")?.parse().with_context(|| format!("{p}: obs_dim"))?;
        let act_dim: usize = get("act_dim")?.parse().with_context(|| format!("{p}: act_dim"))?;
        ensure!(obs_dim > 0 && act_dim > 0, "{p}: obs_dim {obs_dim}, act_dim {act_dim}");
        if let Some(saved) = meta.get("config") {
            let saved: SacConfig =
                serde_json::from_str(saved).with_context(|| format!("{p}: the saved config does not parse"))?;
            ensure!(
                saved.actor_hidden == cfg.actor_hidden && saved.critic_hidden == cfg.critic_hidden,
                "{p}: saved with actor {:?} / critic {:?} hidden layers, config has {:?} / {:?}",
                saved.actor_hidden,
                saved.critic_hidden,
                cfg.actor_hidden,
                cfg.critic_hidden
            );
            ensure!(
                saved.activation == cfg.activation,
                "{p}: saved with activation {:?}, config has {:?}",
                saved.activation,
                cfg.activation
            );
            ensure!(
                saved.log_std_min == cfg.log_std_min && saved.log_std_max == cfg.log_std_max,
                "{p}: saved with log-std bounds [{}, {}], config has [{}, {}]",
                saved.log_std_min,
                saved.log_std_max,
                cfg.log_std_min,
                cfg.log_std_max
            );
        }
        Self::assemble(obs_dim, act_dim, cfg, device, &StateSource::File(&f)).with_context(|| format!("loading {p}"))
    }

    /// Writes the actor alone (see [`Actor::export`] for names and layouts).
    pub fn export_actor(&self, path: &Path, metadata: HashMap<String, String>) -> anyhow::Result<()> {
        self.actor.export(path, metadata)
    }
}
