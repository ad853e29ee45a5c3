//! GPU remap (feature `gpu`): bilinear sampling of an interleaved 8-bit image through a
//! per-pixel source-coordinate table — the rectification / undistortion warp of
//! [`parallax_calib::rectify::Rectification::remap`] — as the WGSL kernel `shaders/remap.wgsl`,
//! one invocation per output pixel. Same arithmetic as the CPU reference
//! [`parallax_calib::rectify::apply_remap_u8`] in f32; outputs agree to 1 DN where a fused
//! multiply-add moves a value across a rounding boundary.

use wgpu::util::DeviceExt;

use crate::error::{ReconError, Result};
use crate::gpu::acquire_device;

/// The WGSL source of the remap kernel.
pub const REMAP_WGSL: &str = include_str!("../../shaders/remap.wgsl");
/// Invocations per workgroup (must match `@workgroup_size` in the shader).
const WORKGROUP: u32 = 64;
/// Workgroups per dispatch row (WebGPU's guaranteed `maxComputeWorkgroupsPerDimension`).
const MAX_GROUPS_X: u32 = 65_535;
/// Interleaved channels the kernel takes (grey, grey+alpha, RGB, RGBA).
const MAX_CHANNELS: u32 = 4;

fn gpu_err(what: &str, e: impl std::fmt::Display) -> ReconError {
    ReconError::Gpu(format!("remap: {what}: {e}"))
}

/// A Vulkan device with the remap pipeline built.
pub struct GpuRemap {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    info: wgpu::AdapterInfo,
    max_binding: u64,
}

impl GpuRemap {
    /// Opens the first Vulkan adapter and compiles the kernel; [`ReconError::NoGpuAdapter`]
    /// without one.
    pub fn new() -> Result<Self> {
        let (device, queue, info, limits) = acquire_device("parallax-remap")?;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("remap.wgsl"),
            source: wgpu::ShaderSource::Wgsl(REMAP_WGSL.into()),
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("remap"),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err("compiling remap.wgsl", e));
        }
        let layout = pipeline.get_bind_group_layout(0);
        Ok(GpuRemap {
            device,
            queue,
            pipeline,
            layout,
            info,
            max_binding: limits.max_storage_buffer_binding_size,
        })
    }

    /// Adapter name and backend, e.g. "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan)".
    pub fn adapter_name(&self) -> String {
        format!("{} ({:?})", self.info.name, self.info.backend)
    }

    /// Applies `map` (per output pixel, the source pixel; non-finite = unmapped → 0) to the
    /// interleaved `src` (`src_w × src_h × channels` bytes), like
    /// [`parallax_calib::rectify::apply_remap_u8`]. Errors on inconsistent sizes, a source
    /// under 2×2, more than 4 channels, or buffers over the device's binding limit.
    pub fn apply_u8(
        &self,
        src: &[u8],
        src_w: u32,
        src_h: u32,
        channels: u32,
        map: &[[f32; 2]],
    ) -> Result<Vec<u8>> {
        let (sw, sh, ch) = (src_w as usize, src_h as usize, channels as usize);
        if src_w < 2 || src_h < 2 || channels == 0 || channels > MAX_CHANNELS {
            return Err(ReconError::Config(format!(
                "remap: source {src_w}x{src_h} with {channels} channels (need >= 2x2, 1-{MAX_CHANNELS} channels)"
            )));
        }
        if src.len() != sw * sh * ch {
            return Err(ReconError::Config(format!(
                "remap: source has {} bytes, {src_w}x{src_h}x{channels} needs {}",
                src.len(),
                sw * sh * ch
            )));
        }
        let n = map.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        let out_size = (n * ch * 4) as u64;
        let map_size = (n * 8) as u64;
        if out_size.max(map_size) > self.max_binding {
            return Err(ReconError::Config(format!(
                "remap: {n} output pixels need {out_size} bytes, the device binds at most {}",
                self.max_binding
            )));
        }
        let mut words = vec![0u32; src.len().div_ceil(4)];
        for (i, &b) in src.iter().enumerate() {
            words[i / 4] |= (b as u32) << ((i % 4) * 8);
        }
        let coords: Vec<u8> = map
            .iter()
            .flat_map(|m| {
                let m = if m[0].is_finite() && m[1].is_finite() {
                    *m
                } else {
                    [-1.0, -1.0]
                };
                [m[0].to_le_bytes(), m[1].to_le_bytes()].concat()
            })
            .collect();
        let params: Vec<u8> = [src_w, src_h, channels, n as u32]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let dev = &self.device;
        let b_params = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("remap params"),
            contents: &params,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let b_src = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("remap src"),
            contents: &words
                .iter()
                .flat_map(|w| w.to_le_bytes())
                .collect::<Vec<u8>>(),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let b_map = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("remap coords"),
            contents: &coords,
            usage: wgpu::BufferUsages::STORAGE,
        });
        let b_out = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("remap out"),
            size: out_size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let b_read = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("remap readback"),
            size: out_size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let bind = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("remap"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: b_params.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: b_src.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: b_map.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: b_out.as_entire_binding(),
                },
            ],
        });
        let groups = (n as u32).div_ceil(WORKGROUP);
        let (gx, gy) = if groups <= MAX_GROUPS_X {
            (groups, 1)
        } else {
            (MAX_GROUPS_X, groups.div_ceil(MAX_GROUPS_X))
        };
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("remap"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("remap"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        enc.copy_buffer_to_buffer(&b_out, 0, &b_read, 0, out_size);
        self.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err("dispatch", e));
        }
        let (tx, rx) = std::sync::mpsc::channel();
        b_read.map_async(wgpu::MapMode::Read, .., move |r| {
            // The receiver outlives the poll below; a failed send only means it gave up.
            let _ = tx.send(r);
        });
        dev.poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_err("poll", e))?;
        rx.recv()
            .map_err(|e| gpu_err("map_async", e))?
            .map_err(|e| gpu_err("map_async", e))?;
        let view = b_read
            .get_mapped_range(..)
            .map_err(|e| gpu_err("get_mapped_range", e))?;
        let out: Vec<u8> = view
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]).min(255) as u8)
            .collect();
        drop(view);
        b_read.unmap();
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_calib::rectify::{apply_remap_u8, rectify_array};
    use parallax_calib::{CalibratedCamera, Lens, LensModelKind};
    use parallax_core::{Rng, Rt};

    /// f32 bilinear in both; a fused multiply-add on the GPU can move a value across a
    /// rounding boundary: at most 1 DN, on few samples.
    const PARITY_TOL_DN: i32 = 1;
    /// Share of samples allowed that 1 DN.
    const MAX_OFF_BY_ONE: f64 = 0.01;

    fn remap_or_skip() -> Option<GpuRemap> {
        match GpuRemap::new() {
            Ok(r) => {
                eprintln!("gpu adapter: {}", r.adapter_name());
                Some(r)
            }
            Err(e) => {
                if std::env::var("PARALLAX_REQUIRE_GPU").as_deref() == Ok("1") {
                    panic!("PARALLAX_REQUIRE_GPU=1 but no GPU: {e}");
                }
                eprintln!("skipping GPU remap parity test: {e}");
                None
            }
        }
    }

    /// Two cameras of a small array with OPENCV5 lenses, 160x120.
    fn pair() -> Vec<CalibratedCamera> {
        (0..2)
            .map(|k| {
                let c = glam::DVec3::new(0.1 * k as f64, 0.0, 0.0);
                let r = [0.01 * k as f64, -0.02, 0.015];
                let rot = parallax_core::pose::rodrigues_to_matrix(r);
                CalibratedCamera {
                    id: k,
                    lens: Lens::new(
                        LensModelKind::OpenCv5,
                        vec![150.0, 151.0, 79.5, 59.5, -0.2, 0.05, 0.001, -0.001, 0.0],
                    )
                    .unwrap(),
                    cam_from_rig: Rt {
                        r,
                        t: (-(rot * c)).to_array(),
                    },
                    width: 160,
                    height: 120,
                }
            })
            .collect()
    }

    #[test]
    fn gpu_remap_matches_cpu_reference() {
        let Some(gpu) = remap_or_skip() else {
            return;
        };
        let cams = pair();
        let rect = rectify_array(&cams).unwrap();
        let mut rng = Rng::new(17);
        for channels in [1u32, 3] {
            let (w, h) = (cams[1].width, cams[1].height);
            let src: Vec<u8> = (0..(w * h * channels) as usize)
                .map(|_| (rng.range(0.0, 256.0) as u32).min(255) as u8)
                .collect();
            let mut map = rect.remap(1, &cams[1]);
            // Exercise the right/bottom clamp and the unmapped path explicitly.
            map[0] = [w as f32 - 1.0, h as f32 - 1.0];
            map[1] = [f32::NAN, 3.0];
            let cpu = apply_remap_u8(&src, w, h, channels, &map);
            let out = gpu.apply_u8(&src, w, h, channels, &map).unwrap();
            assert_eq!(out.len(), cpu.len(), "output length");
            let unmapped = map.iter().filter(|m| !m[0].is_finite()).count();
            assert!(unmapped > 0 && unmapped < map.len(), "{unmapped} unmapped");
            let (mut worst, mut off) = (0i32, 0usize);
            for (a, b) in out.iter().zip(&cpu) {
                let d = (*a as i32 - *b as i32).abs();
                worst = worst.max(d);
                off += usize::from(d > 0);
            }
            let frac = off as f64 / cpu.len() as f64;
            eprintln!(
                "channels {channels}: worst {worst} DN, {off} of {} samples differ",
                cpu.len()
            );
            assert!(
                worst <= PARITY_TOL_DN && frac <= MAX_OFF_BY_ONE,
                "channels {channels}: worst |gpu - cpu| = {worst} DN (tol {PARITY_TOL_DN}), {frac:.4} of samples differ (tol {MAX_OFF_BY_ONE})"
            );
        }
    }

    #[test]
    fn gpu_remap_rejects_bad_sizes() {
        let Some(gpu) = remap_or_skip() else {
            return;
        };
        let map = vec![[0.5f32, 0.5]; 4];
        for (len, w, h, ch) in [
            (8usize, 4u32, 2u32, 2u32),
            (3, 1, 3, 1),
            (10, 4, 2, 1),
            (40, 2, 4, 5),
        ] {
            let src = vec![0u8; len];
            let r = gpu.apply_u8(&src, w, h, ch, &map);
            assert!(
                r.is_err() == (len != (w * h * ch) as usize || w < 2 || h < 2 || ch > 4),
                "{len} bytes {w}x{h}x{ch}: {:?}",
                r.map(|v| v.len())
            );
        }
    }
}
