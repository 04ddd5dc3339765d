//! `cspr info`: the adapters found, the one chosen and why, its limits, and how many
//! environments the gpu backend serves on it.
use anyhow::Result;

pub(super) fn run() -> Result<()> {
    let (mut text, limits) = crate::gpu::info_report()?;
    if let Some(l) = limits {
        text.push_str(&format!("  largest num_envs the gpu backend serves here: {}\n", crate::env::gpu::max_envs_for_limits(&l)));
    }
    print!("{text}");
    Ok(())
}
