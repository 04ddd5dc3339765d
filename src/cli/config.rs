//! `cspr config --print [--config F] [--set k=v ...]`: the config a run of these arguments would
//! use, every field written out as TOML (what `config.toml` of the run would hold), so tools
//! outside cspr read cspr's values instead of keeping copies of its defaults.
use super::ConfigArgs;
use crate::config::{Config, ConfigError};
use anyhow::Result;

#[derive(clap::Args)]
pub(super) struct Args {
    #[command(flatten)]
    cfg: ConfigArgs,
    /// Print the resolved config (the file or the embedded default, with the --set overrides).
    #[arg(long)]
    print: bool,
}

pub(super) fn run(a: Args) -> Result<()> {
    if !a.print {
        return Err(ConfigError::new("cspr config", "nothing to do: use --print").into());
    }
    let (cfg, _) = a.cfg.load()?;
    print!("{}", resolved_toml(&cfg));
    Ok(())
}

/// `cfg` as TOML, every field with a value, and a comment for each optional field left unset
/// (TOML has no null), so the text parses back to `cfg` itself.
pub fn resolved_toml(cfg: &Config) -> String {
    let mut s = cfg.to_toml();
    if cfg.sac.target_entropy.is_none() {
        s.push_str("\n# sac.target_entropy is unset: -dim(A) (= -2), set it with sac.target_entropy = <number>\n");
    }
    s
}
