//! Shared by every GPU test: the one place that decides what happens without an adapter.
#![allow(dead_code)]
use cspr::gpu::GpuContext;
use std::sync::Arc;

/// The process-wide GPU context, or None (test skipped, message printed) when no adapter is
/// found. Under CI (`CI=true`) a missing adapter FAILS the test: CI installs lavapipe.
pub fn gpu_or_skip(test: &str) -> Option<Arc<GpuContext>> {
    match GpuContext::shared() {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            let ci = std::env::var("CI").map(|v| v.eq_ignore_ascii_case("true") || v == "1").unwrap_or(false);
            if ci {
                panic!("{test}: CI=true but no GPU adapter is usable: {e:#}");
            }
            eprintln!("SKIPPED {test}: no GPU adapter ({e:#}); set CI=true to make this a failure");
            None
        }
    }
}
