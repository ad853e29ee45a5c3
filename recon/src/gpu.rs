//! GPU volume rendering (feature `gpu`): the forward pass of [`crate::render::forward`] as a
//! WGSL compute shader (`shaders/forward.wgsl`) run through wgpu on Vulkan, one invocation per
//! ray. It renders the same field with the same sampling (box entry, `t0 + jitter · step`,
//! occupancy skipping, trilinear raw values, softplus density, sigmoid colour, MV colour,
//! early termination, background); outputs agree with the CPU kernel to f32 rounding (the
//! GPU's `exp`/`log` and fused multiply-adds differ in the last bits).
//!
//! Runs on any Vulkan device, including Mesa's lavapipe (`apt-get install mesa-vulkan-drivers
//! libvulkan1`), which is slow but exact enough for parity tests. Without a Vulkan loader or
//! ICD, [`GpuRenderer::new`] returns [`ReconError::NoGpuAdapter`].

use wgpu::util::DeviceExt;

use crate::camera::{Camera, Rays};
use crate::error::{ReconError, Result};
use crate::field::{Field, Occupancy};
use crate::render::{March, RayOutput};
use crate::train::{rendered_from_outputs, Rendered};

/// The WGSL source of the forward kernel.
pub const FORWARD_WGSL: &str = include_str!("../../shaders/forward.wgsl");
/// Invocations per workgroup (must match `@workgroup_size` in the shader).
const WORKGROUP: u32 = 64;
/// Workgroups per dispatch row (WebGPU's guaranteed `maxComputeWorkgroupsPerDimension`).
const MAX_GROUPS_X: u32 = 65_535;
/// Floats per ray in and out of the kernel.
const RAY_IN: usize = 6;
const RAY_OUT: usize = 9;
/// Largest stride the kernel's accumulator holds (1 density + 12 SH-1 colour + 3 MV).
const MAX_STRIDE: usize = 16;

/// A Vulkan device with the forward pipeline built.
pub struct GpuRenderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    info: wgpu::AdapterInfo,
    max_binding: u64,
}

fn gpu_err(what: &str, e: impl std::fmt::Display) -> ReconError {
    ReconError::Gpu(format!("{what}: {e}"))
}

impl GpuRenderer {
    /// Opens the first Vulkan adapter (high-performance preference) and compiles the kernel.
    pub fn new() -> Result<Self> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = wgpu::Backends::VULKAN;
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..Default::default()
        }))
        .map_err(|e| ReconError::NoGpuAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("parallax-recon"),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| gpu_err("request_device", e))?;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("forward.wgsl"),
            source: wgpu::ShaderSource::Wgsl(FORWARD_WGSL.into()),
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("forward"),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err("compiling forward.wgsl", e));
        }
        let layout = pipeline.get_bind_group_layout(0);
        Ok(GpuRenderer {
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

    /// Renders rays (`origins[i]`, unit `dirs[i]`; a zero direction renders the background) with
    /// the same semantics as [`crate::render::forward`].
    pub fn forward(
        &self,
        field: &Field,
        occ: Option<&Occupancy>,
        origins: &[[f32; 3]],
        dirs: &[[f32; 3]],
        m: &March,
    ) -> Result<Vec<RayOutput>> {
        if origins.len() != dirs.len() {
            return Err(ReconError::Config(format!(
                "gpu forward: {} origins, {} directions",
                origins.len(),
                dirs.len()
            )));
        }
        if field.stride > MAX_STRIDE {
            return Err(ReconError::Config(format!(
                "gpu forward: stride {} > {MAX_STRIDE}",
                field.stride
            )));
        }
        let n = origins.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        let field_bytes = (field.data.len() * 4) as u64;
        if field_bytes > self.max_binding {
            return Err(ReconError::Gpu(format!(
                "field of {field_bytes} bytes exceeds the adapter's storage binding limit {}",
                self.max_binding
            )));
        }
        let inv = field.cell_m().map(|c| 1.0 / c);
        let u = |v: u32| v.to_le_bytes();
        let f = |v: f32| v.to_le_bytes();
        let flags = field.mv_branch as u32 | (occ.is_some() as u32) << 1;
        let words: [[u8; 4]; 28] = [
            u(field.res[0] as u32),
            u(field.res[1] as u32),
            u(field.res[2] as u32),
            u(field.stride as u32),
            u(n as u32),
            u(field.sh.coeffs() as u32),
            u(field.mv_offset() as u32),
            u(flags),
            f(field.aabb_min[0]),
            f(field.aabb_min[1]),
            f(field.aabb_min[2]),
            f(field.density_shift),
            f(field.aabb_max[0]),
            f(field.aabb_max[1]),
            f(field.aabb_max[2]),
            f(field.density_scale),
            f(inv[0]),
            f(inv[1]),
            f(inv[2]),
            f(m.step_m),
            f(m.near_m),
            f(m.min_transmittance),
            f(m.jitter),
            f(0.0),
            f(m.bg[0]),
            f(m.bg[1]),
            f(m.bg[2]),
            f(0.0),
        ];
        let params: Vec<u8> = words.iter().flatten().copied().collect();
        let occ_words: Vec<u32> = match occ {
            Some(o) => o.occupied.iter().map(|&b| b as u32).collect(),
            None => vec![1],
        };
        let mut ray_data = Vec::with_capacity(n * RAY_IN);
        for (o, d) in origins.iter().zip(dirs) {
            ray_data.extend_from_slice(o);
            ray_data.extend_from_slice(d);
        }
        let bytes_f32 = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let bytes_u32 = |v: &[u32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let dev = &self.device;
        let storage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        let b_params = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: &params,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        });
        let b_field = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("field"),
            contents: &bytes_f32(&field.data),
            usage: storage,
        });
        let b_occ = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("occupancy"),
            contents: &bytes_u32(&occ_words),
            usage: storage,
        });
        let b_rays = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("rays"),
            contents: &bytes_f32(&ray_data),
            usage: storage,
        });
        let out_size = (n * RAY_OUT * 4) as u64;
        let b_out = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("out"),
            size: out_size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let b_read = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: out_size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let bind = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("forward"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: b_params.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: b_field.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: b_occ.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: b_rays.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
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
            label: Some("forward"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("forward"),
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
        let vals: Vec<f32> = view
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        drop(view);
        b_read.unmap();
        Ok(vals
            .chunks_exact(RAY_OUT)
            .map(|v| RayOutput {
                rgb: [v[0], v[1], v[2]],
                depth_t: v[3],
                opacity: v[4],
                mv_rgb: [v[5], v[6], v[7]],
                samples: v[8] as u32,
            })
            .collect())
    }

    /// Renders every pixel of `cam` like [`crate::train::render_field`].
    pub fn render(
        &self,
        field: &Field,
        occ: Option<&Occupancy>,
        rays: &Rays,
        cam: &Camera,
        m: &March,
    ) -> Result<Rendered> {
        let outs = self.forward(field, occ, &rays.origins, &rays.dirs, m)?;
        Ok(rendered_from_outputs(field, rays, cam, m, &outs))
    }
}

/// Opens the first Vulkan adapter (high-performance preference) and a device with its full
/// limits, for the other WGSL kernels of this crate; [`ReconError::NoGpuAdapter`] without one.
pub(crate) fn acquire_device(
    label: &'static str,
) -> Result<(wgpu::Device, wgpu::Queue, wgpu::AdapterInfo, wgpu::Limits)> {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::VULKAN;
    let instance = wgpu::Instance::new(desc);
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        ..Default::default()
    }))
    .map_err(|e| ReconError::NoGpuAdapter(e.to_string()))?;
    let info = adapter.get_info();
    let limits = adapter.limits();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some(label),
        required_limits: limits.clone(),
        ..Default::default()
    }))
    .map_err(|e| gpu_err("request_device", e))?;
    Ok((device, queue, info, limits))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::look_at;
    use crate::dataset::Aabb;
    use crate::field::ShDegree;
    use crate::render::forward;
    use glam::DVec3;
    use parallax_core::Rng;

    /// The acceptance criterion of the issue: GPU and CPU agree to 1e-5 on every output.
    const PARITY_TOL: f32 = 1e-5;
    /// Share of rays allowed a different sample count: a sample exactly on the box exit or on
    /// an occupancy-cell boundary can flip with one ulp of fused rounding.
    const MAX_COUNT_FLIPS: f64 = 0.01;

    fn renderer_or_skip() -> Option<GpuRenderer> {
        match GpuRenderer::new() {
            Ok(r) => {
                eprintln!("gpu adapter: {}", r.adapter_name());
                Some(r)
            }
            Err(e) => {
                if std::env::var("PARALLAX_REQUIRE_GPU").as_deref() == Ok("1") {
                    panic!("PARALLAX_REQUIRE_GPU=1 but no GPU: {e}");
                }
                eprintln!("skipping GPU parity test: {e}");
                None
            }
        }
    }

    fn random_field(sh: ShDegree, mv: bool, seed: u64) -> Field {
        let aabb = Aabb {
            min: [-1.0, -0.8, -0.6],
            max: [1.0, 0.9, 0.7],
        };
        let mut f = Field::new(&aabb, [13, 11, 9], 0.15, sh, mv, 0.01, 0.05);
        let mut rng = Rng::new(seed);
        for (i, v) in f.data.iter_mut().enumerate() {
            *v = if i % f.stride == 0 {
                rng.range(-2.0, 8.0) as f32
            } else {
                rng.range(-2.0, 2.0) as f32
            };
        }
        f
    }

    fn check(gpu: &GpuRenderer, field: &Field, occ: Option<&Occupancy>, m: &March, what: &str) {
        let pose = look_at(DVec3::new(2.2, -1.6, 1.1), DVec3::ZERO, DVec3::Z);
        let cam = Camera::pinhole([28.0, 28.0, 23.5, 19.5], 48, 40, pose).unwrap();
        let rays = cam.rays();
        let got = gpu
            .forward(field, occ, &rays.origins, &rays.dirs, m)
            .unwrap();
        let mut samples = Vec::new();
        let (mut worst, mut flips) = (0f32, 0usize);
        for (i, g) in got.iter().enumerate() {
            let c = forward(field, occ, rays.origins[i], rays.dirs[i], m, &mut samples);
            if c.samples != g.samples {
                flips += 1;
                continue;
            }
            let pairs = [
                (c.rgb[0], g.rgb[0]),
                (c.rgb[1], g.rgb[1]),
                (c.rgb[2], g.rgb[2]),
                (c.depth_t, g.depth_t),
                (c.opacity, g.opacity),
                (c.mv_rgb[0], g.mv_rgb[0]),
                (c.mv_rgb[1], g.mv_rgb[1]),
                (c.mv_rgb[2], g.mv_rgb[2]),
            ];
            for (k, (a, b)) in pairs.iter().enumerate() {
                let d = (a - b).abs();
                assert!(
                    d <= PARITY_TOL,
                    "{what}: ray {i} output {k}: cpu {a} gpu {b} diff {d:e} tol {PARITY_TOL:e}"
                );
                worst = worst.max(d);
            }
        }
        let share = flips as f64 / got.len() as f64;
        assert!(
            share <= MAX_COUNT_FLIPS,
            "{what}: {flips} of {} rays differ in sample count",
            got.len()
        );
        let hits = got.iter().filter(|g| g.opacity > 0.5).count();
        assert!(hits > got.len() / 10, "{what}: only {hits} opaque rays");
        eprintln!(
            "{what}: max |cpu - gpu| = {worst:e} over {} rays ({flips} count flips)",
            got.len()
        );
    }

    #[test]
    fn gpu_forward_matches_cpu_kernel() {
        let Some(gpu) = renderer_or_skip() else {
            return;
        };
        let m = March {
            step_m: 0.037,
            near_m: 0.1,
            min_transmittance: 1e-3,
            jitter: 0.37,
            bg: [0.9, 0.3, 0.6],
            dist_norm_m: 3.0,
        };
        let f0 = random_field(ShDegree::Zero, false, 1);
        check(&gpu, &f0, None, &m, "SH0");
        let f1 = random_field(ShDegree::One, true, 2);
        check(&gpu, &f1, None, &m, "SH1+MV");
        // Empty the half x < 0 so that the occupancy grid skips cells there.
        let mut f1 = f1;
        let (rx, stride) = (f1.res[0], f1.stride);
        for v in 0..f1.vertices() {
            if v % rx < rx / 2 {
                f1.data[v * stride] = -20.0;
            }
        }
        let mut occ = Occupancy::full(&f1);
        occ.update(&f1, m.step_m, 0.05);
        assert!(
            occ.fill_ratio() < 0.9,
            "occupancy skips nothing ({})",
            occ.fill_ratio()
        );
        check(&gpu, &f1, Some(&occ), &m, "SH1+MV+occupancy");
        // No early termination: every sample to the box exit.
        let m_all = March {
            min_transmittance: 0.0,
            ..m
        };
        check(&gpu, &f0, None, &m_all, "SH0 no termination");
    }
    /// Subpixel renders average n² GPU rays per pixel: a ray whose sample count flips (see
    /// [`MAX_COUNT_FLIPS`]) moves its pixel by a share of its 1/n² weight, far below this.
    const SUBPIXEL_RENDER_MIN_DB: f64 = 60.0;

    #[test]
    fn gpu_subpixel_render_matches_cpu() {
        use crate::metrics::psnr;
        use crate::scene::{ProceduralScene, SceneOptions};
        use crate::train::{TrainConfig, TrainView, Trainer};
        let Some(gpu) = renderer_or_skip() else {
            return;
        };
        let ds = ProceduralScene::new(0)
            .dataset(&SceneOptions {
                width: 16,
                height: 16,
                train_views: 6,
                test_views: 1,
                supersample: 1,
                ..Default::default()
            })
            .unwrap();
        let views = ds.train.iter().map(TrainView::from_view).collect();
        let cfg = TrainConfig {
            grid_res: 16,
            coarse_res: 16,
            upsample_steps: vec![],
            sh: ShDegree::One,
            steps: 20,
            batch_rays: 512,
            render_subpixels: 2,
            ..Default::default()
        };
        let mut tr = Trainer::new(cfg, ds.scene_box, views, ds.background);
        for _ in 0..20 {
            tr.train_step();
        }
        let cam = &ds.test[0].camera;
        let cpu = tr.render(cam, ds.background);
        let got = tr.render_gpu(&gpu, cam, ds.background).unwrap();
        let p = psnr(&got.rgb, &cpu.rgb, None).unwrap();
        assert!(
            p >= SUBPIXEL_RENDER_MIN_DB,
            "2x2 subpixel render: gpu vs cpu {p} dB < {SUBPIXEL_RENDER_MIN_DB} dB"
        );
        // And it is not the centre-ray render.
        tr.cfg.render_subpixels = 1;
        let centre = tr.render_gpu(&gpu, cam, ds.background).unwrap();
        assert_ne!(
            centre.rgb.data, got.rgb.data,
            "subpixels ignored on the GPU"
        );
    }
}
