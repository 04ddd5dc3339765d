//! `run.json`: which run this is (group, seed) and what made it, so a result can be traced to
//! the binary, the machine and the command behind it.
//!
//! ```text
//! { "group": "fast", "seed": 0,
//!   "provenance": { ...the process that created the run... },
//!   "resumes": [ { ...each process that continued it, the same fields... } ] }
//! ```
//! A process's record ([`Provenance`]) is written when it starts (`ended_utc`,
//! `done_env_steps` and `stopped_by` null; `matmul_ran` what the kernels will take), rewritten at
//! every checkpoint (`matmul_ran` as observed so far: "bf16-amx" once a matmul of this process's
//! run took the AMX tiles) and at the end of its run. So a process that
//! was killed is the one whose `ended_utc` stays null; the run's outcome is in the last record
//! (the last resume, or `provenance` if there is none). A resume keeps every earlier record as it
//! was, and so does a resume of a run written before provenance existed (`provenance` then stays
//! absent; readers take a missing field as unknown). Every write goes through `io::write_atomic`.
use super::StoppedBy;
use crate::config::{Config, MatmulPrecision};
use crate::io::write_atomic;
use anyhow::{Context, Result};
use candle_core::Device;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::path::Path;
use std::time::SystemTime;

pub const RUN_JSON: &str = "run.json";

/// What one process running (part of) a run was: binary, machine, settings that do not change the
/// result's definition but may change its bits or its time, and what it did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// "recorded": written by the run itself (a record made later says where its facts come from).
    pub source: String,
    pub cspr_version: String,
    /// The commit the binary was built from, and whether tracked files differed from it (null:
    /// built without git).
    pub git_commit: Option<String>,
    pub git_dirty: Option<bool>,
    pub cpu_model: Option<String>,
    /// Instruction sets this CPU offers, detected at run time (the kernels pick among them).
    pub cpu_features: Vec<String>,
    /// `sac.matmul`, and what the matmuls did: "bf16-amx" only if AMX tiles were used.
    pub matmul_requested: MatmulPrecision,
    pub matmul_ran: MatmulRan,
    /// Threads the learner's updates (APG: the rollouts) are split over.
    pub threads: usize,
    /// `train.backend`, and the wgpu adapter it ran on (null for the cpu backend).
    pub env_backend: crate::config::Backend,
    pub adapter: Option<String>,
    /// The candle device of the learner ("cpu", "cuda").
    pub learner_device: String,
    pub command_line: Vec<String>,
    /// RFC 3339, UTC, whole seconds.
    pub started_utc: String,
    pub ended_utc: Option<String>,
    /// Env steps when this process began (0, or the checkpoint's), `train.total_env_steps`, the
    /// steps done when it ended and what ended it.
    pub from_env_steps: u64,
    pub planned_env_steps: u64,
    pub done_env_steps: Option<u64>,
    pub stopped_by: Option<StoppedBy>,
}

/// The arithmetic the matmuls really ran in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MatmulRan {
    #[serde(rename = "f32")]
    F32,
    #[serde(rename = "bf16-amx")]
    Bf16Amx,
}

impl Provenance {
    /// This process, about to run `cfg` from `from_env_steps` on `device` with `threads`.
    pub fn of_process(cfg: &Config, device: &Device, threads: usize, from_env_steps: u64) -> Self {
        // The learner's own section: APG's actor always multiplies in f32 (`rollout_gradient`
        // refuses anything else), whatever `[sac]` says.
        let (matmul_requested, generic_kernels) = match cfg.train.algorithm {
            crate::config::Algorithm::Sac => (cfg.sac.matmul, cfg.sac.generic_kernels),
            crate::config::Algorithm::Apg => (MatmulPrecision::F32, cfg.apg.generic_kernels),
        };
        // Before any matmul: what the kernels will take (`nn::kernels::matmul` runs AMX for the
        // fused CPU kernels when it is asked for and usable); observed from the first checkpoint on.
        let fused = crate::nn::Kernels::for_device(device, generic_kernels) == crate::nn::Kernels::CpuFused;
        let amx = matmul_requested == MatmulPrecision::Bf16 && fused && crate::nn::kernels::amx::amx_available();
        let adapter = match cfg.train.backend {
            crate::config::Backend::Gpu => crate::gpu::GpuContext::shared().ok().map(|c| c.adapter_name()),
            crate::config::Backend::Cpu => None,
        };
        Self {
            source: "recorded".into(),
            cspr_version: env!("CARGO_PKG_VERSION").into(),
            git_commit: Some(env!("CSPR_GIT_COMMIT")).filter(|s| !s.is_empty()).map(String::from),
            git_dirty: env!("CSPR_GIT_DIRTY").parse().ok(),
            cpu_model: cpu_model(),
            cpu_features: cpu_features(),
            matmul_requested,
            matmul_ran: if amx { MatmulRan::Bf16Amx } else { MatmulRan::F32 },
            threads,
            env_backend: cfg.train.backend,
            adapter,
            learner_device: crate::device::name(device).into(),
            command_line: std::env::args_os().map(|a| a.to_string_lossy().into_owned()).collect(),
            started_utc: rfc3339(SystemTime::now()),
            ended_utc: None,
            from_env_steps,
            planned_env_steps: cfg.train.total_env_steps,
            done_env_steps: None,
            stopped_by: None,
        }
    }
}

/// A run's `run.json` as this process keeps it: what was there (kept as it was read) and this
/// process's own record, which it rewrites.
#[derive(Debug, Clone)]
pub struct RunRecord {
    doc: Map<String, Value>,
    /// Where this process's record goes: `provenance`, or `resumes[i]`.
    resume_index: Option<usize>,
    pub current: Provenance,
    /// AMX matmuls of this process before this run began (only this run's count).
    amx_before: u64,
}

impl RunRecord {
    /// The record of a new run in group `group`.
    pub fn fresh(group: &str, seed: u64, current: Provenance) -> Self {
        let mut doc = Map::new();
        doc.insert("group".into(), group.into());
        doc.insert("seed".into(), seed.into());
        Self { doc, resume_index: None, current, amx_before: crate::nn::kernels::amx_matmuls() }
    }

    /// The record of the run in `dir`, continued by this process (appended to `resumes`).
    pub fn resumed(dir: &Path, current: Provenance) -> Result<Self> {
        let path = dir.join(RUN_JSON);
        // A run directory without one (copied without it, say) still resumes; it gets one.
        let mut doc: Map<String, Value> = match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text).with_context(|| format!("malformed {}", path.display()))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Map::new(),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let resumes = doc.entry("resumes").or_insert_with(|| Value::Array(vec![]));
        let list = resumes.as_array_mut().with_context(|| format!("{}: `resumes` is not a list", path.display()))?;
        list.push(Value::Null);
        let resume_index = Some(list.len() - 1);
        Ok(Self { doc, resume_index, current, amx_before: crate::nn::kernels::amx_matmuls() })
    }

    /// The whole file as it is now.
    pub fn to_json(&self) -> Value {
        let mut doc = self.doc.clone();
        let me = serde_json::to_value(&self.current).unwrap_or(Value::Null);
        match self.resume_index {
            None => {
                doc.insert("provenance".into(), me);
            }
            Some(i) => {
                if let Some(slot) = doc.get_mut("resumes").and_then(|r| r.as_array_mut()).and_then(|r| r.get_mut(i)) {
                    *slot = me;
                }
            }
        }
        Value::Object(doc)
    }

    /// Write the file.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(&self.to_json())?;
        write_atomic(&dir.join(RUN_JSON), text.as_bytes())
    }

    /// `matmul_ran` from what the matmuls of this run have done so far (before a checkpoint's
    /// and the final write).
    pub fn observe_matmuls(&mut self) {
        let amx = crate::nn::kernels::amx_matmuls() > self.amx_before;
        self.current.matmul_ran = if amx { MatmulRan::Bf16Amx } else { MatmulRan::F32 };
    }

    /// This process's run has ended at `env_steps`, for `why`.
    pub fn finish(&mut self, env_steps: u64, why: StoppedBy) {
        self.observe_matmuls();
        self.current.ended_utc = Some(rfc3339(SystemTime::now()));
        self.current.done_env_steps = Some(env_steps);
        self.current.stopped_by = Some(why);
    }
}

/// The CPU's model name (`/proc/cpuinfo`; null elsewhere).
fn cpu_model() -> Option<String> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    text.lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_string())
        .filter(|s| !s.is_empty())
}

/// The instruction sets the kernels (gemm's x86-v3/v4 paths, the AMX kernel) choose among, as
/// this CPU reports them now.
fn cpu_features() -> Vec<String> {
    #[allow(unused_mut)]
    let mut out: Vec<&str> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! detect {
            ($($f:tt),*) => { $( if std::arch::is_x86_feature_detected!($f) { out.push($f); } )* };
        }
        detect!("sse4.2", "avx", "avx2", "fma", "f16c", "bmi2", "avx512f", "avx512bw", "avx512vl", "avx512bf16", "avx512vnni");
        if crate::nn::kernels::amx::amx_available() {
            out.push("amx-bf16");
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        if std::arch::is_aarch64_feature_detected!("neon") {
            out.push("neon");
        }
    }
    out.into_iter().map(String::from).collect()
}

/// `t` as RFC 3339 in UTC, whole seconds: `2026-12-22T01:30:00Z`.
pub fn rfc3339(t: SystemTime) -> String {
    let secs = t.duration_since(SystemTime::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem / 60 % 60, rem % 60)
}

/// The proleptic Gregorian date of `z` days after 1970-01-01 (H. Hinnant's `civil_from_days`).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097); // [0, 146096]
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365; // [0, 399]
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100); // [0, 365]
    let mp = (5 * doy + 2) / 153; // [0, 11], from March
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn at(secs: u64) -> String {
        rfc3339(SystemTime::UNIX_EPOCH + Duration::from_secs(secs))
    }

    #[test]
    fn rfc3339_matches_known_instants() {
        assert_eq!(at(0), "1970-01-01T00:00:00Z");
        assert_eq!(at(86_399), "1970-01-01T23:59:59Z");
        assert_eq!(at(951_782_400), "2000-02-29T00:00:00Z"); // a leap day of a leap century
        assert_eq!(at(951_868_800), "2000-03-01T00:00:00Z");
        assert_eq!(at(1_234_567_890), "2009-02-13T23:31:30Z");
        assert_eq!(at(4_107_542_400), "2100-03-01T00:00:00Z"); // 2100 is not a leap year
        assert_eq!(at(4_107_456_000), "2100-02-28T00:00:00Z");
        assert_eq!(at(1_798_000_000), "2026-12-23T04:26:40Z");
    }

    #[test]
    fn every_day_follows_the_one_before() {
        // Day by day over four centuries: the date moves by one day, months and years roll over.
        let mut prev = civil_from_days(-1);
        assert_eq!(prev, (1969, 12, 31));
        for z in 0..146_097 {
            let cur = civil_from_days(z);
            let next_day = (prev.0, prev.1, prev.2 + 1);
            let next_month = (prev.0, prev.1 + 1, 1);
            let next_year = (prev.0 + 1, 1, 1);
            assert!(cur == next_day || cur == next_month || cur == next_year, "{prev:?} -> {cur:?}");
            if cur == next_month || cur == next_year {
                let leap = (prev.0 % 4 == 0 && prev.0 % 100 != 0) || prev.0 % 400 == 0;
                let len = [31, if leap { 29 } else { 28 }, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31][prev.1 as usize - 1];
                assert_eq!(prev.2, len, "{prev:?} ends its month");
            }
            prev = cur;
        }
    }
}
