//! An exported policy (`policy.safetensors`) as a user loads it: the actor and the metadata it
//! was written with, among them the whole training config.
use crate::config::{Config, ConfigError};
use crate::sac::Actor;
use anyhow::{Context, Result};
use candle_core::Device;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub struct Policy {
    pub path: PathBuf,
    pub actor: Actor,
    pub metadata: HashMap<String, String>,
}

impl Policy {
    /// Reads an exported policy onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let (actor, metadata) = Actor::load_exported(path, device).with_context(|| format!("cannot load policy {}", path.display()))?;
        Ok(Self { path: path.to_path_buf(), actor, metadata })
    }

    /// The config the policy was trained with (its metadata `config`), with `sets` applied;
    /// None for a file without it.
    pub fn training_config(&self, sets: &[String]) -> Result<Option<Config>, ConfigError> {
        let Some(text) = self.metadata.get("config") else { return Ok(None) };
        let source = format!("the config in {}", self.path.display());
        let base = Config::from_toml(text, &source)?;
        Ok(Some(if sets.is_empty() { base } else { base.with_overrides(sets, &source)? }))
    }
}
