//! Atomic files and checkpoint directories.
//!
//! Every file is written to a temporary name in the same directory, synced, then renamed over
//! the destination, so a crash mid-write leaves the previous version intact. A checkpoint is a
//! directory `ckpt-<env_steps>/` made complete under a temporary name and then renamed; the file
//! `latest` (itself written atomically) names the newest complete one.
use anyhow::{bail, Context, Result};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Write `bytes` to `path` atomically (temporary file + fsync + rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp", name.to_string_lossy()));
    {
        let mut f = fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        f.write_all(bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
        f.sync_all().with_context(|| format!("cannot sync {}", tmp.display()))?;
    }
    fs::rename(&tmp, path).with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// Write through a closure that fills a temporary path, then rename (for writers that take a path).
pub fn write_atomic_with(path: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().with_context(|| format!("{} has no file name", path.display()))?;
    let tmp = dir.join(format!(".{}.tmp", name.to_string_lossy()));
    fill(&tmp).with_context(|| format!("while writing {}", path.display()))?;
    fs::File::open(&tmp).and_then(|f| f.sync_all()).with_context(|| format!("cannot sync {}", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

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
