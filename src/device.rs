//! Opening the device candle runs the learner on (`train.device`, `--device`).
use crate::config::LearnerDevice;
use anyhow::{Context, Result};
use candle_core::Device;

/// The candle device for `which`: the CPU, or CUDA device 0 (needs a build with the `cuda`
/// feature and a driver); every failure is an error naming the setting.
pub fn open(which: LearnerDevice) -> Result<Device> {
    match which {
        LearnerDevice::Cpu => Ok(Device::Cpu),
        LearnerDevice::Cuda => {
            if cfg!(feature = "cuda") {
                Device::new_cuda(0).context("cannot open CUDA device 0 (train.device = \"cuda\" / --device cuda)")
            } else {
                anyhow::bail!("train.device = \"cuda\" but this cspr was built without the `cuda` feature (cargo build --release --features cuda)")
            }
        }
    }
}

/// "cpu", "cuda", "metal": the device's kind, for reports.
pub fn name(device: &Device) -> &'static str {
    match device {
        Device::Cpu => "cpu",
        Device::Cuda(_) => "cuda",
        Device::Metal(_) => "metal",
    }
}

/// The cores this process may run on (its CPU affinity, so `taskset` counts), at least 1.
pub fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
