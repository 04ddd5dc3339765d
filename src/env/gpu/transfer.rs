//! Moving data between the host and a `GpuEnv`'s buffers: mapping (and waiting for) a range,
//! submitting and reading back in one go, writing the step inputs, and unpacking the rows read
//! back into a `StepOutput`.
use super::layout::{self, GpuEnvState, GpuParams, INPUT_BYTES};
use super::{GpuEnv, DONE};
use crate::config::Observation;
use crate::env::{StepOutput, OBS_DIM};
use anyhow::{anyhow, bail, Result};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

/// Output slices of a range of environments.
struct OutRows<'a> {
    obs: &'a mut [f32],
    reward: &'a mut [f32],
    error: &'a mut [f32],
    flags: &'a mut [u32],
    final_obs: &'a mut [f32],
}

/// Observations, rewards, errors and flags of the rows read back; the final observation of
/// every environment whose episode ended. True if some episode ended.
fn unpack_rows(st: &[GpuEnvState], out: OutRows<'_>, obs_mode: Observation, gp: &GpuParams) -> bool {
    let mut any_done = false;
    for (i, (s, row)) in st.iter().zip(out.obs.chunks_exact_mut(OBS_DIM)).enumerate() {
        row.copy_from_slice(&layout::observe(s, obs_mode, gp));
        out.reward[i] = s.reward;
        out.error[i] = s.error;
        let flags = s.flags();
        out.flags[i] = flags;
        if flags & DONE != 0 {
            out.final_obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(row);
            any_done = true;
        }
    }
    any_done
}

pub(super) fn unpack_all(st: &[GpuEnvState], out: &mut StepOutput, obs_mode: Observation, gp: &GpuParams) -> bool {
    let rows = OutRows {
        obs: &mut out.obs,
        reward: &mut out.reward,
        error: &mut out.error,
        flags: &mut out.flags,
        final_obs: &mut out.final_obs,
    };
    unpack_rows(st, rows, obs_mode, gp)
}

/// Copy `src` bytes into the f32/u32 slice `dst` (same length in bytes).
pub(super) fn fill<T: bytemuck::Pod>(dst: &mut [T], src: &[u8]) {
    bytemuck::cast_slice_mut::<T, u8>(dst).copy_from_slice(src);
}

/// The device states in `bytes` (a mapped range), without a copy when aligned.
pub(super) fn with_states<R>(bytes: &[u8], f: impl FnOnce(&[GpuEnvState]) -> R) -> R {
    match bytemuck::try_cast_slice::<u8, GpuEnvState>(bytes) {
        Ok(states) => f(states),
        Err(_) => f(&bytemuck::pod_collect_to_vec::<u8, GpuEnvState>(bytes)),
    }
}

impl GpuEnv {
    /// Map `range` of `buf` and wait for it, after submission `after` if given (the buffer is
    /// idle otherwise). Waits for this env's own work only, not for other threads' sharing the
    /// device.
    pub(super) fn map_wait(
        &self,
        buf: &wgpu::Buffer,
        range: std::ops::Range<u64>,
        mode: wgpu::MapMode,
        after: Option<wgpu::SubmissionIndex>,
    ) -> Result<()> {
        let state = Arc::new(AtomicU8::new(0));
        let s2 = state.clone();
        buf.slice(range).map_async(mode, move |r| {
            s2.store(if r.is_ok() { 1 } else { 2 }, Ordering::Release);
        });
        if let Some(idx) = after {
            self.ctx.wait_for(idx)?;
        }
        // Callbacks run in whichever thread polls: with envs sharing the device across threads,
        // another thread's poll may have taken this callback and not run it yet, so poll again
        // until it has.
        let t0 = std::time::Instant::now();
        loop {
            if state.load(Ordering::Acquire) == 0 {
                self.ctx.poll()?;
            }
            match state.load(Ordering::Acquire) {
                1 => return Ok(()),
                2 => {
                    self.ctx.check_errors()?;
                    bail!("mapping a buffer failed on {}", self.ctx.adapter_name())
                }
                _ if t0.elapsed() > std::time::Duration::from_secs(120) => {
                    bail!("mapping a buffer did not complete in 120 s on {}", self.ctx.adapter_name())
                }
                _ => std::thread::yield_now(),
            }
        }
    }

    /// Submit `enc` (after copying io[range] into the staging buffer on the copy path), map the
    /// bytes of `range` and hand them to `f`.
    pub(super) fn submit_and_read<T>(
        &self,
        mut enc: wgpu::CommandEncoder,
        range: std::ops::Range<u64>,
        f: impl FnOnce(&[u8]) -> T,
    ) -> Result<T> {
        let (buf, map_range) = match &self.readback {
            Some(rb) => {
                enc.copy_buffer_to_buffer(&self.io_buf, range.start, rb, 0, range.end - range.start);
                (rb, 0..range.end - range.start)
            }
            None => (&self.io_buf, range),
        };
        let idx = self.ctx.queue.submit([enc.finish()]);
        self.map_wait(buf, map_range.clone(), wgpu::MapMode::Read, Some(idx))?;
        let result = {
            let view = buf
                .slice(map_range)
                .get_mapped_range()
                .map_err(|e| anyhow!("reading mapped gpu memory on {}: {e:?}", self.ctx.adapter_name()))?;
            f(&view)
        };
        buf.unmap();
        // This env's own errors reach its caller through the error scope around the operation
        // (`GpuContext::scoped`); the device's uncaptured errors belong to no env operation.
        Ok(result)
    }

    /// Write the step inputs through the mapped input (or upload) buffer; on the copy path the
    /// copy into the input buffer is recorded into `enc`.
    pub(super) fn write_inputs(&self, data: &[f32], enc: &mut wgpu::CommandEncoder) -> Result<()> {
        let size = INPUT_BYTES * self.n as u64;
        let buf = self.upload.as_ref().unwrap_or(&self.input_buf);
        self.map_wait(buf, 0..size, wgpu::MapMode::Write, None)?;
        {
            let mut view = buf
                .slice(0..size)
                .get_mapped_range_mut()
                .map_err(|e| anyhow!("writing mapped gpu memory on {}: {e:?}", self.ctx.adapter_name()))?;
            view.copy_from_slice(bytemuck::cast_slice(data));
        }
        buf.unmap();
        if let Some(up) = &self.upload {
            enc.copy_buffer_to_buffer(up, 0, &self.input_buf, 0, size);
        }
        Ok(())
    }
}
