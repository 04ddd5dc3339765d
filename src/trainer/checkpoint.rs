//! Checkpoint directories. A checkpoint is a directory `ckpt-<env_steps>/` made complete under
//! a temporary name and then renamed; the file `latest` (itself written atomically) names the
//! newest complete one. A run keeps the last few, so an unreadable newest one can fall back to
//! the one before.
use crate::io::write_atomic;
use anyhow::{bail, Context, Result};
use std::fs;
use std::path::{Path, PathBuf};

pub const LATEST: &str = "latest";

/// Create checkpoint `ckpt-<env_steps>` in `run_dir`: `fill` writes the files into a fresh
/// temporary directory, which is then renamed and recorded in `latest`. Older checkpoints beyond
/// `keep` are removed afterwards.
pub fn save_checkpoint(run_dir: &Path, env_steps: u64, keep: usize, fill: impl FnOnce(&Path) -> Result<()>) -> Result<PathBuf> {
    let name = format!("ckpt-{env_steps:012}");
    let final_dir = run_dir.join(&name);
    let tmp_dir = run_dir.join(format!(".{name}.tmp"));
    if tmp_dir.exists() {
        fs::remove_dir_all(&tmp_dir).with_context(|| format!("cannot clear {}", tmp_dir.display()))?;
    }
    fs::create_dir_all(&tmp_dir).with_context(|| format!("cannot create {}", tmp_dir.display()))?;
    fill(&tmp_dir)?;
    for entry in fs::read_dir(&tmp_dir)? {
        fs::File::open(entry?.path()).and_then(|f| f.sync_all())?;
    }
    if final_dir.exists() {
        fs::remove_dir_all(&final_dir).with_context(|| format!("cannot replace {}", final_dir.display()))?;
    }
    fs::rename(&tmp_dir, &final_dir).with_context(|| format!("cannot rename {}", tmp_dir.display()))?;
    write_atomic(&run_dir.join(LATEST), name.as_bytes())?;
    prune(run_dir, keep, &name)?;
    Ok(final_dir)
}

fn prune(run_dir: &Path, keep: usize, newest: &str) -> Result<()> {
    let mut all: Vec<String> = fs::read_dir(run_dir)?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with("ckpt-"))
        .collect();
    all.sort();
    let excess = all.len().saturating_sub(keep.max(1));
    for old in all.iter().take(excess) {
        if old != newest {
            fs::remove_dir_all(run_dir.join(old)).with_context(|| format!("cannot remove old checkpoint {old}"))?;
        }
    }
    Ok(())
}

/// The newest complete checkpoint of a run.
pub fn latest_checkpoint(run_dir: &Path) -> Result<PathBuf> {
    let pointer = run_dir.join(LATEST);
    let name = fs::read_to_string(&pointer)
        .with_context(|| format!("{} has no checkpoint (cannot read {})", run_dir.display(), pointer.display()))?;
    let dir = run_dir.join(name.trim());
    if !dir.is_dir() {
        bail!("{} names {}, which does not exist", pointer.display(), dir.display());
    }
    Ok(dir)
}

/// Every complete checkpoint of a run, newest first: the one `latest` names, then the other
/// `ckpt-*` directories by decreasing env steps (a run resumes from the first that loads).
pub fn checkpoints_newest_first(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    if let Ok(dir) = latest_checkpoint(run_dir) {
        out.push(dir);
    }
    let mut others: Vec<PathBuf> = fs::read_dir(run_dir)
        .with_context(|| format!("cannot read run directory {}", run_dir.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("ckpt-") && e.path().is_dir())
        .map(|e| e.path())
        .collect();
    others.sort();
    others.reverse();
    for d in others {
        if !out.contains(&d) {
            out.push(d);
        }
    }
    if out.is_empty() {
        bail!("{} has no checkpoint (no `latest`, no ckpt-* directory)", run_dir.display());
    }
    Ok(out)
}

/// The environments' part of a checkpoint (`env.safetensors`): their exact state, the
/// observations the trainer holds and each episode's return so far.
pub struct EnvFile {
    pub snapshot: crate::env::EnvSnapshot,
    pub obs: Vec<f32>,
    pub episode_returns: Vec<f64>,
}

impl EnvFile {
    pub fn save(&self, path: &Path) -> Result<()> {
        use crate::io::tensorfile::TensorFileWriter;
        let s = &self.snapshot;
        let n = s.step.len();
        // Widths per environment: 8 state floats and 8 observations for the paper's robot.
        let (sw, od) = (s.state.len() / n.max(1), self.obs.len() / n.max(1));
        let mut w = TensorFileWriter::default();
        w.f64_slice("state", &[n, sw], &s.state);
        w.u32s("step", &s.step);
        w.u32s("episode", &s.episode);
        w.u32s("seed", &[s.seed as u32, (s.seed >> 32) as u32]);
        w.f32_slice("obs", &[n, od], &self.obs);
        w.f64_slice("episode_return", &[n], &self.episode_returns);
        w.write(path, None)
    }

    /// Reads a file of `n` environments (the run's `train.num_envs`) of `state_width` snapshot
    /// floats and `obs_dim` observations each (the run's env says which).
    pub fn load(path: &Path, n: usize, state_width: usize, obs_dim: usize) -> Result<Self> {
        let f = crate::io::tensorfile::TensorFile::read(path)?;
        let seed = f.u32s("seed", 2)?;
        let step = f.u32s("step", n).with_context(|| format!("{} must hold the run's {n} environments", path.display()))?;
        Ok(Self {
            snapshot: crate::env::EnvSnapshot {
                seed: seed[0] as u64 | ((seed[1] as u64) << 32),
                state: f.f64_vec("state", &[n, state_width])?,
                step,
                episode: f.u32s("episode", n)?,
            },
            obs: f.f32_vec("obs", &[n, obs_dim])?,
            episode_returns: f.f64_vec("episode_return", &[n])?,
        })
    }
}

/// The transitions held back for n-step returns (`sac.n_step`), in their own file of a checkpoint.
pub const NSTEP_FILE: &str = "nstep.json";

/// The n-step window of checkpoint `ckpt`, checked against the run's `n`, `gamma` and number of
/// envs. A checkpoint written before n-step returns has no file: it was one-step, nothing held.
pub fn load_nstep(ckpt: &Path, n: usize, gamma: f64, envs: usize) -> Result<crate::replay::NStepWindow> {
    let path = ckpt.join(NSTEP_FILE);
    if !path.exists() {
        if n == 1 {
            return crate::replay::NStepWindow::new(n, gamma, envs);
        }
        bail!("{} is missing, but the run has sac.n_step = {n}", path.display());
    }
    let bytes = fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let w: crate::replay::NStepWindow = serde_json::from_slice(&bytes).with_context(|| format!("malformed {}", path.display()))?;
    w.check(n, gamma, envs).with_context(|| format!("{}", path.display()))?;
    Ok(w)
}
