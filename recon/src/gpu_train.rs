//! GPU training of the dense-grid radiance field (feature `gpu`): the training step of
//! [`Trainer::train_step`] in WGSL, run through wgpu on Vulkan.
//!
//! * **Rays** are drawn on the CPU exactly as the CPU trainer draws them (the same lanes,
//!   random streams, rejection sampling, jitter, random backgrounds and targets), so a GPU
//!   step and a CPU step of the same trainer see the same batch.
//! * **Forward, loss and backward** per ray (`shaders/train_rays.wgsl`): the CPU kernel of
//!   [`crate::render`] and the trainer's losses (photometric, Cauchy-robust, metric depth,
//!   Mip-NeRF 360 distortion). The ray is marched twice instead of storing its samples: the
//!   first march gives the outputs and the totals of the backward pass, the second revisits
//!   the same samples and scatters each parameter's gradient to the sample's 8 corners.
//! * **Accumulation** (`shaders/train_fixed.wgsl`): WGSL has no float atomics, so each
//!   parameter's gradient is a 64-bit fixed-point integer (2⁻⁴⁶ units) in two `atomic<u32>`
//!   words, added with a carry. Chosen over a per-ray scatter list plus a sort-and-reduce
//!   because it needs no per-sample memory (a 4096-ray batch on lego scatters ~10⁶ samples ×
//!   8 corners × 13 values) and no second pass, and because integer addition is associative:
//!   the sum is exact and the same for any execution order, so GPU training is deterministic
//!   like the CPU's. The cost is one or two atomics per value and the quantum, a millionth of
//!   Adam's ε (see the shader).
//! * **Optimiser** (`shaders/train_adam.wgsl`): density TV, then lazy Adam over the vertices
//!   the batch touched, on the GPU (the gradients never leave it). The field is read back after
//!   every step, so [`Trainer::field`] stays the truth for rendering, the occupancy grid
//!   (recomputed on the CPU at the trainer's schedule and uploaded when it changes),
//!   upsampling and shrinking.
//!
//! A step that fails (device lost, out of memory, a grid past the adapter's binding limit after
//! upsampling) leaves the field at the last completed step; the trainer records why in
//! [`Trainer::gpu_fallback`] and trains on on the CPU.
//!
//! Not on the GPU: the MV colour branch of view selection and the scale-invariant depth loss
//! ([`GpuTraining::supports`] says so before training).

use std::sync::Arc;

use parallax_core::Rng;
use wgpu::util::DeviceExt;

use crate::error::{ReconError, Result};
use crate::field::{Field, Occupancy};
use crate::gpu::acquire_device;
use crate::render::March;
use crate::train::{
    DepthLoss, StepStats, TrainConfig, Trainer, ADAM_B1, ADAM_B2, ADAM_EPS, DEPTH_MIN_ALPHA,
    SAMPLE_TRIES,
};

/// WGSL of the per-ray kernel (fixed-point helpers prepended).
pub const TRAIN_RAYS_WGSL: &str = concat!(
    include_str!("../../shaders/train_fixed.wgsl"),
    include_str!("../../shaders/train_rays.wgsl")
);
/// WGSL of the TV and Adam kernels (fixed-point helpers prepended).
pub const TRAIN_ADAM_WGSL: &str = concat!(
    include_str!("../../shaders/train_fixed.wgsl"),
    include_str!("../../shaders/train_adam.wgsl")
);
/// Fractional bits of the fixed-point gradients (`FIXED_SCALE` in the shader).
pub const FIXED_FRAC_BITS: i32 = 46;
/// Invocations per workgroup (`@workgroup_size` of every entry point).
const WORKGROUP: u32 = 64;
/// Workgroups per dispatch row (WebGPU's guaranteed `maxComputeWorkgroupsPerDimension`).
const MAX_GROUPS_X: u32 = 65_535;
/// Floats per ray in (`RAY_FLOATS` in the shader) and out.
const RAY_IN: usize = 16;
const RAY_OUT: usize = 4;
/// Largest stride the kernel holds: 1 density + 12 SH-1 colour (no MV colour).
const MAX_STRIDE: usize = 13;

/// One training ray in kernel form.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GpuRay {
    pub origin: [f32; 3],
    /// Unit direction.
    pub dir: [f32; 3],
    /// Target colour, composited on `bg`.
    pub target: [f32; 3],
    pub bg: [f32; 3],
    /// Offset of the first sample in steps, [0, 1).
    pub jitter: f32,
    /// Weight of the photometric and depth terms (the view's confidence; 1 normally).
    pub weight: f32,
    /// z-depth target, metres (0 = no depth term).
    pub z_gt: f32,
    /// z per unit ray parameter.
    pub z_per_t: f32,
}

/// Loss settings of a batch (per-ray settings are in [`GpuRay`]).
#[derive(Clone, Copy, Debug)]
pub struct BatchLoss {
    /// 1 / batch size: the losses are batch means.
    pub inv_b: f32,
    pub lambda_dist: f32,
    pub lambda_depth: f32,
    /// Cauchy scale of the photometric loss (0 = squared error).
    pub robust_c: f32,
}

/// What [`GpuTraining::gradients`] returns.
#[derive(Clone, Debug)]
pub struct BatchGradients {
    /// ∂L/∂parameter, laid out like [`Field::data`].
    pub grad: Vec<f32>,
    /// Vertices that received gradient.
    pub touched: Vec<bool>,
    /// Per ray: squared colour error summed over channels, samples, distortion loss, opacity.
    pub rays: Vec<[f32; RAY_OUT]>,
}

struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

struct Kernels {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    max_binding: u64,
    rays: Kernel,
    tv: Kernel,
    adam: Kernel,
}

/// A Vulkan device with the training kernels built; cheap to clone (shared), so it can ride
/// in a [`TrainConfig`]. The per-field state (field, Adam moments, gradients) lives in each
/// [`Trainer`].
#[derive(Clone)]
pub struct GpuTraining {
    k: Arc<Kernels>,
}

impl std::fmt::Debug for GpuTraining {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuTraining({})", self.adapter_name())
    }
}

fn gpu_err(what: &str, e: impl std::fmt::Display) -> ReconError {
    ReconError::Gpu(format!("{what}: {e}"))
}

fn compile(device: &wgpu::Device, label: &str, src: &str, entry: &str) -> Result<Kernel> {
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: None,
        module: &module,
        entry_point: Some(entry),
        compilation_options: Default::default(),
        cache: None,
    });
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(gpu_err(&format!("compiling {label} ({entry})"), e));
    }
    let layout = pipeline.get_bind_group_layout(0);
    Ok(Kernel { pipeline, layout })
}

/// Workgroups of a 1-D launch of `n` invocations, folded into rows (the shaders rebuild the
/// index from `num_workgroups`).
fn groups(n: usize) -> (u32, u32) {
    let g = (n as u32).div_ceil(WORKGROUP).max(1);
    if g <= MAX_GROUPS_X {
        (g, 1)
    } else {
        (MAX_GROUPS_X, g.div_ceil(MAX_GROUPS_X))
    }
}

fn bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn words_to_bytes(words: &[[u8; 4]]) -> Vec<u8> {
    words.iter().flatten().copied().collect()
}

/// A fixed-point gradient from its two words.
pub fn decode_fixed(lo: u32, hi: u32) -> f64 {
    let v = ((hi as u64) << 32 | lo as u64) as i64;
    v as f64 * 2f64.powi(-FIXED_FRAC_BITS)
}

/// Per-field GPU buffers of one [`Trainer`] (dropped when its optimiser restarts).
pub struct GpuFieldState {
    res: [usize; 3],
    stride: usize,
    field: wgpu::Buffer,
    adam_m: wgpu::Buffer,
    adam_v: wgpu::Buffer,
    grad: wgpu::Buffer,
    touched: wgpu::Buffer,
    occ: wgpu::Buffer,
    field_read: wgpu::Buffer,
    /// The occupancy flags last uploaded (`None` = none yet).
    occ_uploaded: Option<Vec<bool>>,
    /// Adam's step count (bias correction), from 1.
    t: i32,
}

impl GpuTraining {
    /// Opens the first Vulkan adapter and compiles the training kernels;
    /// [`ReconError::NoGpuAdapter`] without one.
    pub fn new() -> Result<Self> {
        let (device, queue, info, limits) = acquire_device("parallax-train")?;
        let rays = compile(&device, "train_rays.wgsl", TRAIN_RAYS_WGSL, "rays_main")?;
        let tv = compile(&device, "train_adam.wgsl", TRAIN_ADAM_WGSL, "tv_main")?;
        let adam = compile(&device, "train_adam.wgsl", TRAIN_ADAM_WGSL, "adam_main")?;
        Ok(GpuTraining {
            k: Arc::new(Kernels {
                device,
                queue,
                info,
                max_binding: limits.max_storage_buffer_binding_size,
                rays,
                tv,
                adam,
            }),
        })
    }

    /// Adapter name and backend, e.g. "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan)".
    pub fn adapter_name(&self) -> String {
        format!("{} ({:?})", self.k.info.name, self.k.info.backend)
    }

    /// Whether a configuration trains on the GPU: not with the MV colour branch (view
    /// selection), runs of neighbouring rays, colour TV or the scale-invariant depth loss.
    pub fn supports(cfg: &TrainConfig) -> Result<()> {
        if cfg.mv_branch {
            return Err(ReconError::Config(
                "GPU training: the MV colour branch (view selection) trains on the CPU only".into(),
            ));
        }
        if cfg.ray_run > 1 {
            return Err(ReconError::Config(
                "GPU training: runs of neighbouring rays (ray_run > 1) are drawn on the CPU trainer only".into(),
            ));
        }
        if cfg.lambda_tv_colour > 0.0 {
            return Err(ReconError::Config(
                "GPU training: colour TV trains on the CPU only".into(),
            ));
        }
        if cfg.lambda_depth > 0.0 && cfg.depth_loss == DepthLoss::ScaleInvariant {
            return Err(ReconError::Config(
                "GPU training: the scale-invariant depth loss trains on the CPU only".into(),
            ));
        }
        Ok(())
    }

    fn check_field(&self, field: &Field) -> Result<()> {
        if field.mv_branch || field.stride > MAX_STRIDE {
            return Err(ReconError::Config(format!(
                "GPU training: stride {} (MV colour {}) not supported",
                field.stride, field.mv_branch
            )));
        }
        // The largest binding is the gradient: two words per parameter.
        let grad_bytes = (field.data.len() * 8) as u64;
        if grad_bytes > self.k.max_binding {
            return Err(ReconError::Gpu(format!(
                "the gradient of {} parameters ({grad_bytes} bytes) exceeds the adapter's \
                 storage binding limit {}",
                field.data.len(),
                self.k.max_binding
            )));
        }
        Ok(())
    }

    fn new_state(&self, field: &Field) -> Result<GpuFieldState> {
        self.check_field(field)?;
        let dev = &self.k.device;
        let n = field.data.len() as u64;
        let storage = wgpu::BufferUsages::STORAGE;
        let zeroed = |label: &str, size: u64, usage: wgpu::BufferUsages| {
            // wgpu zero-initialises buffers.
            dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size.max(4),
                usage,
                mapped_at_creation: false,
            })
        };
        let cells = field.res.map(|r| r - 1);
        let n_cells = (cells[0] * cells[1] * cells[2]) as u64;
        Ok(GpuFieldState {
            res: field.res,
            stride: field.stride,
            field: dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("field"),
                contents: &bytes_f32(&field.data),
                usage: storage | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            }),
            adam_m: zeroed("adam_m", n * 4, storage),
            adam_v: zeroed("adam_v", n * 4, storage),
            grad: zeroed("grad", n * 8, storage | wgpu::BufferUsages::COPY_SRC),
            touched: zeroed(
                "touched",
                field.vertices() as u64 * 4,
                storage | wgpu::BufferUsages::COPY_SRC,
            ),
            occ: zeroed(
                "occupancy",
                n_cells * 4,
                storage | wgpu::BufferUsages::COPY_DST,
            ),
            field_read: zeroed(
                "field_read",
                n * 4,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            occ_uploaded: None,
            t: 0,
        })
    }

    fn upload_occupancy(&self, st: &mut GpuFieldState, occ: Option<&Occupancy>) {
        let Some(occ) = occ else { return };
        if st.occ_uploaded.as_deref() == Some(&occ.occupied[..]) {
            return;
        }
        let words: Vec<u8> = occ
            .occupied
            .iter()
            .flat_map(|&b| (b as u32).to_le_bytes())
            .collect();
        self.k.queue.write_buffer(&st.occ, 0, &words);
        st.occ_uploaded = Some(occ.occupied.clone());
    }

    fn rays_params(&self, field: &Field, occ: bool, n: usize, m: &March, l: &BatchLoss) -> Vec<u8> {
        let inv = field.cell_m().map(|c| 1.0 / c);
        let u = |v: u32| v.to_le_bytes();
        let f = |v: f32| v.to_le_bytes();
        let flags =
            occ as u32 | ((l.robust_c > 0.0) as u32) << 1 | ((l.lambda_dist > 0.0) as u32) << 2;
        words_to_bytes(&[
            u(field.res[0] as u32),
            u(field.res[1] as u32),
            u(field.res[2] as u32),
            u(field.stride as u32),
            u(n as u32),
            u(field.sh.coeffs() as u32),
            u(flags),
            u(0),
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
            f(l.inv_b),
            f(l.lambda_dist * l.inv_b),
            f(1.0 / m.dist_norm_m),
            f(l.lambda_depth),
            f(l.robust_c * l.robust_c),
            f(0.0),
        ])
    }

    fn storage_init(
        &self,
        label: &str,
        contents: &[u8],
        extra: wgpu::BufferUsages,
    ) -> wgpu::Buffer {
        let four = [0u8; 4];
        self.k
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: if contents.is_empty() { &four } else { contents },
                usage: wgpu::BufferUsages::STORAGE | extra,
            })
    }

    fn uniform(&self, label: &str, contents: &[u8]) -> wgpu::Buffer {
        self.k
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents,
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }

    fn bind(&self, k: &Kernel, entries: &[(u32, &wgpu::Buffer)]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = entries
            .iter()
            .map(|&(binding, b)| wgpu::BindGroupEntry {
                binding,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.k.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &k.layout,
            entries: &entries,
        })
    }

    /// Records the per-ray pass over `rays` into `enc`; returns the per-ray output buffer.
    #[allow(clippy::too_many_arguments)]
    fn record_rays(
        &self,
        enc: &mut wgpu::CommandEncoder,
        st: &GpuFieldState,
        field: &Field,
        occ: bool,
        rays: &[GpuRay],
        m: &March,
        l: &BatchLoss,
    ) -> wgpu::Buffer {
        let mut data = Vec::with_capacity(rays.len() * RAY_IN);
        for r in rays {
            data.extend_from_slice(&r.origin);
            data.extend_from_slice(&r.dir);
            data.extend_from_slice(&r.target);
            data.extend_from_slice(&r.bg);
            data.extend_from_slice(&[r.jitter, r.weight, r.z_gt, r.z_per_t]);
        }
        let params = self.uniform(
            "train params",
            &self.rays_params(field, occ, rays.len(), m, l),
        );
        let b_rays = self.storage_init("rays", &bytes_f32(&data), wgpu::BufferUsages::empty());
        let b_out = self.k.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ray_out"),
            size: (rays.len().max(1) * RAY_OUT * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let bind = self.bind(
            &self.k.rays,
            &[
                (0, &params),
                (1, &st.field),
                (2, &st.occ),
                (3, &b_rays),
                (4, &st.grad),
                (5, &st.touched),
                (6, &b_out),
            ],
        );
        let (gx, gy) = groups(rays.len());
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("train rays"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.k.rays.pipeline);
        pass.set_bind_group(0, &bind, &[]);
        if !rays.is_empty() {
            pass.dispatch_workgroups(gx, gy, 1);
        }
        drop(pass);
        b_out
    }

    /// Submits `enc`, copying each `(source, size)` into a fresh readback buffer, and returns
    /// their bytes.
    fn submit_and_read(
        &self,
        mut enc: wgpu::CommandEncoder,
        reads: &[(&wgpu::Buffer, u64)],
        scope: wgpu::ErrorScopeGuard,
    ) -> Result<Vec<Vec<u8>>> {
        let dev = &self.k.device;
        let staging: Vec<wgpu::Buffer> = reads
            .iter()
            .map(|&(src, size)| {
                let b = dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("readback"),
                    size: size.max(4),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                enc.copy_buffer_to_buffer(src, 0, &b, 0, size.max(4));
                b
            })
            .collect();
        let bufs: Vec<&wgpu::Buffer> = staging.iter().collect();
        self.finish_and_map(enc, &bufs, scope)
    }

    fn finish_and_map(
        &self,
        enc: wgpu::CommandEncoder,
        bufs: &[&wgpu::Buffer],
        scope: wgpu::ErrorScopeGuard,
    ) -> Result<Vec<Vec<u8>>> {
        let dev = &self.k.device;
        self.k.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err("training dispatch", e));
        }
        let (tx, rx) = std::sync::mpsc::channel();
        for (i, b) in bufs.iter().enumerate() {
            let tx = tx.clone();
            b.map_async(wgpu::MapMode::Read, .., move |r| {
                // The receiver outlives the poll below; a failed send only means it gave up.
                let _ = tx.send((i, r));
            });
        }
        drop(tx);
        dev.poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_err("poll", e))?;
        for _ in 0..bufs.len() {
            let (_, r) = rx.recv().map_err(|e| gpu_err("map_async", e))?;
            r.map_err(|e| gpu_err("map_async", e))?;
        }
        let mut out = Vec::with_capacity(bufs.len());
        for b in bufs {
            let view = b
                .get_mapped_range(..)
                .map_err(|e| gpu_err("get_mapped_range", e))?;
            out.push(view.to_vec());
            drop(view);
            b.unmap();
        }
        Ok(out)
    }

    /// The gradient of a batch's loss with respect to every parameter of `field` (the per-ray
    /// kernel alone, no optimiser step), decoded from fixed point; `occ` skips empty cells as
    /// in training. The parity tests compare it with the CPU's [`crate::render::backward`].
    pub fn gradients(
        &self,
        field: &Field,
        occ: Option<&Occupancy>,
        rays: &[GpuRay],
        m: &March,
        loss: &BatchLoss,
    ) -> Result<BatchGradients> {
        let mut st = self.new_state(field)?;
        self.upload_occupancy(&mut st, occ);
        let dev = &self.k.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("gradients"),
        });
        let b_out = self.record_rays(&mut enc, &st, field, occ.is_some(), rays, m, loss);
        let n = field.data.len() as u64;
        let got = self.submit_and_read(
            enc,
            &[
                (&st.grad, n * 8),
                (&st.touched, field.vertices() as u64 * 4),
                (&b_out, (rays.len().max(1) * RAY_OUT * 4) as u64),
            ],
            scope,
        )?;
        let words = |b: &[u8]| -> Vec<u32> {
            b.chunks_exact(4)
                .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        let g = words(&got[0]);
        let grad = g
            .chunks_exact(2)
            .map(|w| decode_fixed(w[0], w[1]) as f32)
            .collect();
        let touched = words(&got[1]).iter().map(|&t| t != 0).collect();
        let rays_out = got[2]
            .chunks_exact(4 * RAY_OUT)
            .take(rays.len())
            .map(|c| {
                let f = |k: usize| {
                    f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]])
                };
                [f(0), f(1), f(2), f(3)]
            })
            .collect();
        Ok(BatchGradients {
            grad,
            touched,
            rays: rays_out,
        })
    }

    /// One optimisation step on the GPU: gradients of `rays`, TV, lazy Adam, and the updated
    /// field read back into `field`. `st` holds the field's GPU state (created on first use or
    /// after the field changed shape). Returns the per-ray outputs.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn step(
        &self,
        st: &mut Option<GpuFieldState>,
        field: &mut Field,
        occ: Option<&Occupancy>,
        rays: &[GpuRay],
        m: &March,
        loss: &BatchLoss,
        opt: &AdamStep,
    ) -> Result<Vec<[f32; RAY_OUT]>> {
        if st
            .as_ref()
            .is_none_or(|s| s.res != field.res || s.stride != field.stride)
        {
            *st = Some(self.new_state(field)?);
        }
        let Some(st) = st.as_mut() else {
            return Err(ReconError::Gpu(
                "training state missing after creation".into(),
            ));
        };
        self.upload_occupancy(st, occ);
        st.t += 1;
        let u = |v: u32| v.to_le_bytes();
        let f = |v: f32| v.to_le_bytes();
        let adam_params = self.uniform(
            "adam params",
            &words_to_bytes(&[
                u(field.vertices() as u32),
                u(field.stride as u32),
                u(field.res[0] as u32),
                u(field.res[1] as u32),
                u(field.res[2] as u32),
                u(0),
                u(0),
                u(0),
                f(opt.lr_density),
                f(opt.lr_colour),
                f(1.0 - ADAM_B1.powi(st.t)),
                f(1.0 - ADAM_B2.powi(st.t)),
                f(ADAM_B1),
                f(ADAM_B2),
                f(ADAM_EPS),
                f(opt.lambda_tv),
            ]),
        );
        let dev = &self.k.device;
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("train step"),
        });
        let b_out = self.record_rays(&mut enc, st, field, occ.is_some(), rays, m, loss);
        let (gx, gy) = groups(field.vertices());
        let tv_bind = [
            (0, &adam_params),
            (1, &st.field),
            (4, &st.grad),
            (5, &st.touched),
        ];
        let adam_bind = [
            (0, &adam_params),
            (1, &st.field),
            (2, &st.adam_m),
            (3, &st.adam_v),
            (4, &st.grad),
            (5, &st.touched),
        ];
        // Each kernel's layout holds exactly the bindings it uses.
        for (k, entries, on) in [
            (&self.k.tv, &tv_bind[..], opt.lambda_tv > 0.0),
            (&self.k.adam, &adam_bind[..], true),
        ] {
            if !on {
                continue;
            }
            let bind = self.bind(k, entries);
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("optimiser"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&k.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        let n_bytes = (field.data.len() * 4) as u64;
        enc.copy_buffer_to_buffer(&st.field, 0, &st.field_read, 0, n_bytes);
        let out_bytes = (rays.len().max(1) * RAY_OUT * 4) as u64;
        let out_read = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ray_out read"),
            size: out_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        enc.copy_buffer_to_buffer(&b_out, 0, &out_read, 0, out_bytes);
        let got = self.finish_and_map(enc, &[&st.field_read, &out_read], scope)?;
        for (x, c) in field.data.iter_mut().zip(got[0].chunks_exact(4)) {
            *x = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        Ok(got[1]
            .chunks_exact(4 * RAY_OUT)
            .take(rays.len())
            .map(|c| {
                let f = |k: usize| {
                    f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]])
                };
                [f(0), f(1), f(2), f(3)]
            })
            .collect())
    }
}

/// Optimiser settings of one step.
#[derive(Clone, Copy, Debug)]
pub(crate) struct AdamStep {
    pub lr_density: f32,
    pub lr_colour: f32,
    pub lambda_tv: f32,
}

/// A trainer's batch, drawn as [`Trainer::train_step`] draws it on the CPU: per lane its own
/// random stream, rejection sampling of supervising pixels, jitter, random background,
/// pixel jitter (the order of the random draws is the CPU's).
pub fn draw_batch(tr: &Trainer) -> Vec<GpuRay> {
    let cfg = &tr.cfg;
    let lanes = cfg.lanes.max(1);
    let per_lane = cfg.batch_rays.div_ceil(lanes);
    let cum = &tr.cum_pixels;
    let total_px = cum.last().copied().unwrap_or(0) as u64;
    let pick = |rng: &mut Rng| -> Option<(usize, usize)> {
        if total_px == 0 {
            return None;
        }
        for _ in 0..SAMPLE_TRIES {
            let flat = rng.below(total_px) as usize;
            let vi = cum.partition_point(|&c| c <= flat) - 1;
            let pi = flat - cum[vi];
            let v = &tr.views[vi];
            if v.rays.z_per_t[pi] == 0.0 {
                continue;
            }
            if v.valid.as_ref().is_some_and(|m| m[pi] <= 0.0) {
                continue;
            }
            if v.inpainted.as_ref().is_some_and(|m| m[pi])
                && !tr.in_p[vi]
                && !v.fill_always.as_ref().is_some_and(|m| m[pi])
            {
                continue;
            }
            return Some((vi, pi));
        }
        None
    };
    let mut out = Vec::with_capacity(per_lane * lanes);
    for lane in 0..lanes {
        let mut rng = Rng::derive(cfg.seed, (tr.step as u64) << 8 | lane as u64);
        for _ in 0..per_lane {
            let Some((vi, pi)) = pick(&mut rng) else {
                continue;
            };
            let v = &tr.views[vi];
            let inpainted = v.inpainted.as_ref().is_some_and(|m| m[pi]);
            let jitter = rng.uniform() as f32;
            let a = if inpainted {
                1.0
            } else {
                v.alpha.as_ref().map_or(1.0, |a| a[pi])
            };
            let mut target = [0, 1, 2].map(|c| v.rgb_premul[3 * pi + c]);
            let mut bg = tr.background;
            if cfg.random_background && v.alpha.is_some() {
                bg = [0, 1, 2].map(|_| rng.uniform() as f32);
            }
            for c in 0..3 {
                target[c] += (1.0 - a) * bg[c];
            }
            let (o, mut d) = (v.rays.origins[pi], v.rays.dirs[pi]);
            if cfg.pixel_jitter {
                if let Some(fp) = &v.footprint {
                    let (ox, oy) = (rng.uniform() as f32 - 0.5, rng.uniform() as f32 - 0.5);
                    d = fp.offset_dir(d, pi, ox, oy);
                }
            }
            let weight = if inpainted && tr.confidence_weighting {
                (-tr.uncertainty[vi]).exp()
            } else {
                1.0
            };
            let mut z_gt = 0.0;
            if cfg.lambda_depth > 0.0 && a >= DEPTH_MIN_ALPHA {
                if let Some(dz) = &v.depth_z {
                    z_gt = dz[pi].max(0.0);
                }
            }
            out.push(GpuRay {
                origin: o,
                dir: d,
                target,
                bg,
                jitter,
                weight,
                z_gt,
                z_per_t: v.rays.z_per_t[pi],
            });
        }
    }
    out
}

/// [`Trainer::train_step`] on the GPU (what it runs when `cfg.gpu` is set).
pub(crate) fn train_step(tr: &mut Trainer, gpu: &GpuTraining) -> Result<StepStats> {
    GpuTraining::supports(&tr.cfg)?;
    tr.maybe_upsample();
    let march = March {
        step_m: tr.step_m(),
        near_m: 0.0,
        min_transmittance: tr.cfg.min_transmittance,
        jitter: 0.0,
        bg: tr.background,
        dist_norm_m: tr.dist_norm_m,
    };
    let rays = draw_batch(tr);
    let loss = BatchLoss {
        inv_b: 1.0 / tr.cfg.batch_rays as f32,
        lambda_dist: tr.cfg.lambda_dist,
        lambda_depth: tr.cfg.lambda_depth,
        robust_c: tr.cfg.robust_c,
    };
    let lr_scale = tr.lr_scale();
    let opt = AdamStep {
        lr_density: tr.cfg.lr_density * lr_scale,
        lr_colour: tr.cfg.lr_colour * lr_scale,
        lambda_tv: tr.cfg.lambda_tv,
    };
    let occ = (tr.cfg.occupancy_every > 0).then_some(&tr.occupancy);
    let outs = gpu.step(
        &mut tr.gpu_state,
        &mut tr.field,
        occ,
        &rays,
        &march,
        &loss,
        &opt,
    )?;
    let mut stats = StepStats::default();
    for o in &outs {
        stats.rgb_mse += (o[0] / 3.0) as f64;
        stats.samples += o[1] as u64;
        stats.dist_loss += o[2] as f64;
    }
    stats.rays = outs.len();
    if stats.rays > 0 {
        stats.rgb_mse /= stats.rays as f64;
        stats.dist_loss /= stats.rays as f64;
    }
    tr.step += 1;
    if tr.cfg.occupancy_every > 0
        && tr.step >= tr.cfg.occupancy_warmup
        && tr.step.is_multiple_of(tr.cfg.occupancy_every)
    {
        tr.update_occupancy();
    }
    Ok(stats)
}

#[cfg(test)]
impl GpuTraining {
    /// Runs the accumulator's self-test kernels: adds each `(index, value)` into a zeroed
    /// gradient of `n_params` parameters, then decodes every parameter on the GPU. Returns the
    /// raw words (two per parameter) and the GPU-decoded values.
    fn fixed_roundtrip(
        &self,
        pairs: &[(u32, f32)],
        n_params: usize,
    ) -> Result<(Vec<u32>, Vec<f32>)> {
        let add = compile(
            &self.k.device,
            "train_rays.wgsl",
            TRAIN_RAYS_WGSL,
            "fixed_selftest",
        )?;
        let dec = compile(
            &self.k.device,
            "train_adam.wgsl",
            TRAIN_ADAM_WGSL,
            "fixed_decode",
        )?;
        let mut p = vec![0u8; 112];
        p[16..20].copy_from_slice(&(pairs.len() as u32).to_le_bytes());
        let p_add = self.uniform("selftest params", &p);
        let mut q = vec![0u8; 64];
        q[0..4].copy_from_slice(&(n_params as u32).to_le_bytes());
        let p_dec = self.uniform("decode params", &q);
        let input: Vec<f32> = pairs
            .iter()
            .flat_map(|&(i, v)| [f32::from_bits(i), v])
            .collect();
        let b_in = self.storage_init(
            "selftest in",
            &bytes_f32(&input),
            wgpu::BufferUsages::empty(),
        );
        let dev = &self.k.device;
        let zeroed = |size: u64| {
            dev.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            })
        };
        let b_grad = zeroed(n_params as u64 * 8);
        let b_dec = zeroed(n_params as u64 * 4);
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = dev.create_command_encoder(&Default::default());
        for (k, bind, n) in [
            (
                &add,
                self.bind(&add, &[(0, &p_add), (4, &b_grad), (7, &b_in)]),
                pairs.len(),
            ),
            (
                &dec,
                self.bind(&dec, &[(0, &p_dec), (4, &b_grad), (6, &b_dec)]),
                n_params,
            ),
        ] {
            let (gx, gy) = groups(n);
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&k.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        let got = self.submit_and_read(
            enc,
            &[
                (&b_grad, n_params as u64 * 8),
                (&b_dec, n_params as u64 * 4),
            ],
            scope,
        )?;
        let words = got[0]
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let dec = got[1]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok((words, dec))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{look_at, Camera};
    use crate::dataset::Aabb;
    use crate::field::ShDegree;
    use crate::metrics::psnr;
    use crate::render::{backward, forward, GradSink, RayGrads};
    use crate::scene::{ProceduralScene, SceneOptions};
    use crate::train::TrainView;
    use glam::DVec3;

    fn gpu_or_skip() -> Option<GpuTraining> {
        match GpuTraining::new() {
            Ok(g) => {
                eprintln!("gpu adapter: {}", g.adapter_name());
                Some(g)
            }
            Err(e) => {
                if std::env::var("PARALLAX_REQUIRE_GPU").as_deref() == Ok("1") {
                    panic!("PARALLAX_REQUIRE_GPU=1 but no GPU: {e}");
                }
                eprintln!("skipping GPU training test: {e}");
                None
            }
        }
    }

    /// The shader's quantisation of one contribution, as a signed count of 2^-46 units.
    fn quantise(v: f32) -> i128 {
        let a = (v.abs() * 2f32.powi(FIXED_FRAC_BITS)).round_ties_even() as i128;
        if v < 0.0 {
            -a
        } else {
            a
        }
    }

    /// The GPU decodes in f32: the high word's part and the low word's part are each rounded
    /// once (relative 2^-24) and added (another rounding).
    const DECODE_REL_TOL: f64 = 3.0 * 6e-8;

    #[test]
    fn gpu_fixed_point_accumulation_is_exact() {
        let Some(gpu) = gpu_or_skip() else { return };
        let n_params = 97;
        let mut rng = Rng::new(11);
        let mut pairs = Vec::new();
        for i in 0..20_000 {
            // Parameters 0..5 are kept for the extreme cases below.
            let idx = 5 + rng.below(n_params as u64 - 5) as u32;
            // Magnitudes from 1e-13 to 1e3 (the low word alone, carries into the high word,
            // high words of their own), both signs.
            let mag = 10f64.powf(rng.range(-13.0, 3.0)) as f32;
            let v = if rng.uniform() < 0.5 { -mag } else { mag };
            pairs.push((idx, if i % 1000 == 0 { 0.0 } else { v }));
        }
        // Extreme cases: the smallest quantum, values that round to zero, one slot that sums
        // to exactly zero with carries both ways, one at a large magnitude.
        let q = 2f32.powi(-FIXED_FRAC_BITS);
        pairs.extend([(0, q), (0, -q), (1, 0.4 * q), (1, -0.4 * q), (2, 0.6 * q)]);
        for _ in 0..50 {
            pairs.push((3, 0.75));
            pairs.push((3, -0.25));
        }
        for _ in 0..100 {
            pairs.push((3, -0.25));
        }
        pairs.push((4, 100_000.0));
        pairs.push((4, -0.000_123));
        let (words, decoded) = gpu.fixed_roundtrip(&pairs, n_params).unwrap();
        let mut want = vec![0i128; n_params];
        for &(i, v) in &pairs {
            want[i as usize] += quantise(v);
        }
        for p in 0..n_params {
            let got = ((words[2 * p + 1] as u64) << 32 | words[2 * p] as u64) as i64 as i128;
            assert_eq!(got, want[p], "parameter {p}: fixed-point sum differs");
            let exact = decode_fixed(words[2 * p], words[2 * p + 1]);
            let d = (decoded[p] as f64 - exact).abs();
            assert!(
                d <= DECODE_REL_TOL * exact.abs() + q as f64,
                "parameter {p}: GPU decodes {} vs {exact} (tol {DECODE_REL_TOL})",
                decoded[p]
            );
        }
        assert_eq!(want[0], 0);
        assert_eq!(want[1], 0);
        assert_eq!(want[2], 1);
        assert_eq!(want[3], 0);
        eprintln!(
            "fixed point: {} additions exact over {n_params} parameters",
            pairs.len()
        );
    }

    fn random_field(sh: ShDegree, seed: u64) -> Field {
        let aabb = Aabb {
            min: [-1.0, -0.8, -0.6],
            max: [1.0, 0.9, 0.7],
        };
        let mut f = Field::new(&aabb, [13, 11, 9], 0.15, sh, false, 0.01, 0.05);
        let mut rng = Rng::new(seed);
        for (i, v) in f.data.iter_mut().enumerate() {
            *v = if i % f.stride == 0 {
                rng.range(-3.0, 6.0) as f32
            } else {
                rng.range(-2.0, 2.0) as f32
            };
        }
        f
    }

    /// Rays of a 48 × 40 camera looking at the box, with random targets, backgrounds,
    /// jitters, weights, and depth targets on every other ray.
    fn random_rays(seed: u64) -> Vec<GpuRay> {
        let pose = look_at(DVec3::new(2.2, -1.6, 1.1), DVec3::ZERO, DVec3::Z);
        let cam = Camera::pinhole([28.0, 28.0, 23.5, 19.5], 48, 40, pose).unwrap();
        let rays = cam.rays();
        let mut rng = Rng::new(seed);
        let mut u = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
        (0..rays.len())
            .map(|i| GpuRay {
                origin: rays.origins[i],
                dir: rays.dirs[i],
                target: [u(0.0, 1.0), u(0.0, 1.0), u(0.0, 1.0)],
                bg: [u(0.0, 1.0), u(0.0, 1.0), u(0.0, 1.0)],
                jitter: u(0.0, 1.0),
                weight: u(0.5, 1.5),
                z_gt: if i % 2 == 0 { u(1.5, 3.5) } else { 0.0 },
                z_per_t: rays.z_per_t[i],
            })
            .collect()
    }

    /// The CPU kernel's gradient of the same batch: `render::forward` / `render::backward`
    /// with the trainer's loss sensitivities. Per ray: squared error, samples, distortion loss,
    /// opacity.
    fn cpu_batch(
        field: &Field,
        occ: Option<&Occupancy>,
        rays: &[GpuRay],
        m: &March,
        l: &BatchLoss,
    ) -> (GradSink, Vec<[f32; RAY_OUT]>) {
        let mut sink = GradSink::new(field);
        let mut samples = Vec::new();
        let mut outs = Vec::new();
        for r in rays {
            let mr = March {
                jitter: r.jitter,
                bg: r.bg,
                ..*m
            };
            let out = forward(field, occ, r.origin, r.dir, &mr, &mut samples);
            let res = [0, 1, 2].map(|c| out.rgb[c] - r.target[c]);
            let se = res[0] * res[0] + res[1] * res[1] + res[2] * res[2];
            let rw = if l.robust_c > 0.0 {
                1.0 / (1.0 + se / 3.0 / (l.robust_c * l.robust_c))
            } else {
                1.0
            };
            let mut g = RayGrads {
                lambda_dist: l.lambda_dist * l.inv_b,
                ..Default::default()
            };
            for c in 0..3 {
                g.d_rgb[c] = r.weight * 2.0 * res[c] / 3.0 * l.inv_b * rw;
            }
            if r.z_gt > 0.0 {
                let nrm = 1.0 / m.dist_norm_m;
                let rr = (out.depth_t * r.z_per_t - r.z_gt) * nrm;
                g.d_depth_t = rw * r.weight * l.lambda_depth * 2.0 * rr * nrm * r.z_per_t * l.inv_b;
            }
            let dl = backward(field, r.origin, r.dir, &mr, &mut samples, &g, &mut sink);
            outs.push([se, out.samples as f32, dl, out.opacity]);
        }
        (sink, outs)
    }

    /// Share of rays allowed a different sample count: a sample exactly on the box exit or an
    /// occupancy-cell boundary can flip with one ulp of the GPU's fused rounding (as in the
    /// forward parity test).
    const MAX_COUNT_FLIPS: f64 = 0.01;
    /// Per-ray outputs (squared error, opacity, distortion loss) agree to f32 rounding, as the
    /// forward kernel does (1e-5).
    const RAY_OUT_TOL: f32 = 1e-5;
    /// Gradients: |gpu - cpu| ≤ GRAD_TOL_OF_MAX · max|cpu| + GRAD_TOL_REL · |cpu|. The GPU's
    /// exp/log differ from the CPU's in the last bits, and the backward pass's suffix sum
    /// `total - prefix` is formed from the march-1 totals rather than the per-sample sum:
    /// f32 prefix sums over ~100 samples carry ~100 · 2⁻²⁴ ≈ 6e-6 of a ray's total, which
    /// cancellation near the ray's end leaves in a density gradient (measured on lavapipe:
    /// 5.0e-6 of the largest gradient, 6.7e-4 relative); the fixed-point quantum (1.4e-14) is
    /// far below both.
    const GRAD_TOL_OF_MAX: f64 = 3e-5;
    const GRAD_TOL_REL: f64 = 1e-4;

    fn check_gradients(
        gpu: &GpuTraining,
        field: &Field,
        occ: Option<&Occupancy>,
        l: BatchLoss,
        what: &str,
    ) {
        let m = March {
            step_m: 0.037,
            near_m: 0.1,
            min_transmittance: 1e-3,
            jitter: 0.0,
            bg: [0.0; 3],
            dist_norm_m: 3.0,
        };
        let all = random_rays(7);
        let (_, cpu_all) = cpu_batch(field, occ, &all, &m, &l);
        let first = gpu.gradients(field, occ, &all, &m, &l).unwrap();
        // Rays whose sample count differs (a boundary sample flipped) are left out of the
        // comparison batch.
        let keep: Vec<usize> = (0..all.len())
            .filter(|&i| first.rays[i][1] == cpu_all[i][1])
            .collect();
        let flips = all.len() - keep.len();
        assert!(
            flips as f64 <= MAX_COUNT_FLIPS * all.len() as f64,
            "{what}: {flips} of {} rays differ in sample count",
            all.len()
        );
        let rays: Vec<GpuRay> = keep.iter().map(|&i| all[i]).collect();
        let (sink, cpu_out) = cpu_batch(field, occ, &rays, &m, &l);
        let got = gpu.gradients(field, occ, &rays, &m, &l).unwrap();
        let mut worst_out = 0f32;
        for (i, (c, g)) in cpu_out.iter().zip(&got.rays).enumerate() {
            assert_eq!(c[1], g[1], "{what}: ray {i} sample count");
            for k in [0, 2, 3] {
                let d = (c[k] - g[k]).abs();
                assert!(
                    d <= RAY_OUT_TOL,
                    "{what}: ray {i} output {k}: cpu {} gpu {} tol {RAY_OUT_TOL:e}",
                    c[k],
                    g[k]
                );
                worst_out = worst_out.max(d);
            }
        }
        assert_eq!(got.touched, sink.touched, "{what}: touched vertices differ");
        let max_g = sink.grad.iter().fold(0f64, |a, &b| a.max(b.abs() as f64));
        assert!(max_g > 0.0, "{what}: no gradient");
        let (mut worst, mut worst_rel, mut nonzero) = (0f64, 0f64, 0usize);
        for (p, (&c, &g)) in sink.grad.iter().zip(&got.grad).enumerate() {
            let (c, g) = (c as f64, g as f64);
            let d = (c - g).abs();
            let tol = GRAD_TOL_OF_MAX * max_g + GRAD_TOL_REL * c.abs();
            assert!(
                d <= tol,
                "{what}: parameter {p} (channel {}): cpu {c:e} gpu {g:e} diff {d:e} tol {tol:e}",
                p % field.stride
            );
            worst = worst.max(d / max_g);
            if c.abs() > 1e-3 * max_g {
                worst_rel = worst_rel.max(d / c.abs());
            }
            nonzero += usize::from(c != 0.0);
        }
        let hits = got.rays.iter().filter(|r| r[3] > 0.5).count();
        assert!(hits > rays.len() / 10, "{what}: only {hits} opaque rays");
        eprintln!(
            "{what}: {} rays ({flips} count flips), {nonzero} nonzero gradients: max |gpu - cpu| \
             = {worst:.2e} of max |g| ({max_g:.2e}), max relative {worst_rel:.2e} (|g| > 1e-3 max); \
             ray outputs {worst_out:.2e}",
            rays.len()
        );
    }

    #[test]
    fn gpu_train_gradients_match_cpu_kernel() {
        let Some(gpu) = gpu_or_skip() else { return };
        let inv_b = 1.0 / 1920.0;
        let plain = BatchLoss {
            inv_b,
            lambda_dist: 0.0,
            lambda_depth: 0.0,
            robust_c: 0.0,
        };
        let f0 = random_field(ShDegree::Zero, 1);
        check_gradients(&gpu, &f0, None, plain, "SH0 photometric");
        let f1 = random_field(ShDegree::One, 2);
        let all = BatchLoss {
            lambda_dist: 0.5,
            lambda_depth: 0.3,
            ..plain
        };
        check_gradients(&gpu, &f1, None, all, "SH1 photometric+depth+distortion");
        // Empty the half x < 0 so that the occupancy grid skips cells there; Cauchy loss.
        let mut f2 = f1.clone();
        let (rx, stride) = (f2.res[0], f2.stride);
        for v in 0..f2.vertices() {
            if v % rx < rx / 2 {
                f2.data[v * stride] = -20.0;
            }
        }
        let mut occ = Occupancy::full(&f2);
        occ.update(&f2, 0.037, 0.05);
        assert!(occ.fill_ratio() < 0.9, "occupancy skips nothing");
        let robust = BatchLoss {
            robust_c: 0.1,
            ..all
        };
        check_gradients(
            &gpu,
            &f2,
            Some(&occ),
            robust,
            "SH1 occupancy+Cauchy+depth+distortion",
        );
    }

    /// GPU and CPU steps see the same batches; their fields drift apart only by rounding,
    /// which Adam's normalised steps amplify where a vertex's gradient is near zero (its sign
    /// decides a step of ±lr). The batch losses stay within this share of each other
    /// (measured on lavapipe over 100 steps: 1.5e-6)...
    const LOSS_CURVE_REL_TOL: f64 = 1e-3;
    /// ...and the trained fields' held-out renders within this many dB (measured: < 1e-3).
    const HELDOUT_PSNR_TOL_DB: f64 = 0.05;

    #[test]
    fn gpu_training_tracks_cpu_loss_curve() {
        let Some(gpu) = gpu_or_skip() else { return };
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 16,
            height: 16,
            train_views: 8,
            test_views: 2,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        let steps = 100;
        let cfg = TrainConfig {
            grid_res: 16,
            coarse_res: 8,
            upsample_steps: vec![30],
            sh: ShDegree::One,
            steps,
            batch_rays: 512,
            lambda_dist: 1e-3,
            lambda_depth: 0.1,
            lambda_tv: 1e-4,
            occupancy_warmup: 32,
            occupancy_every: 4,
            ..Default::default()
        };
        let run = |cfg: TrainConfig| {
            let views = ds.train.iter().map(TrainView::from_view).collect();
            let mut tr = Trainer::new(cfg, ds.scene_box, views, ds.background);
            let t0 = crate::bench::process_cpu_secs().unwrap_or(f64::NAN);
            let curve: Vec<f64> = (0..steps).map(|_| tr.train_step().rgb_mse).collect();
            let cpu_s = crate::bench::process_cpu_secs().unwrap_or(f64::NAN) - t0;
            let p: f64 = ds
                .test
                .iter()
                .map(|v| {
                    let r = tr.render(&v.camera, ds.background);
                    psnr(&r.rgb, &v.composited(ds.background), None).unwrap()
                })
                .sum::<f64>()
                / ds.test.len() as f64;
            (curve, p, cpu_s)
        };
        let (cpu, cpu_db, cpu_s) = run(cfg.clone());
        let (gpu_curve, gpu_db, gpu_s) = run(TrainConfig {
            gpu: Some(gpu.clone()),
            ..cfg
        });
        let mut worst = 0f64;
        for (s, (c, g)) in cpu.iter().zip(&gpu_curve).enumerate() {
            let rel = (c - g).abs() / c;
            assert!(
                rel <= LOSS_CURVE_REL_TOL,
                "step {s}: cpu loss {c} gpu {g} rel {rel:.3e} tol {LOSS_CURVE_REL_TOL}"
            );
            worst = worst.max(rel);
        }
        // Batch losses are noisy: the mean of the last ten against the first step's.
        let tail = |c: &[f64]| c[steps - 10..].iter().sum::<f64>() / 10.0;
        assert!(
            tail(&cpu) < 0.5 * cpu[0],
            "the CPU loss barely fell ({} -> {}): nothing was compared",
            cpu[0],
            tail(&cpu)
        );
        assert!(
            (cpu_db - gpu_db).abs() <= HELDOUT_PSNR_TOL_DB,
            "held-out PSNR cpu {cpu_db:.3} gpu {gpu_db:.3} dB"
        );
        eprintln!(
            "{steps} steps: loss {:.5} -> {:.5} (cpu) vs {:.5} -> {:.5} (gpu; last ten), max \
             rel diff {worst:.2e}; held-out {cpu_db:.3} vs {gpu_db:.3} dB; process CPU s per \
             step: cpu trainer {:.4}, gpu trainer {:.4} ({})",
            cpu[0],
            tail(&cpu),
            gpu_curve[0],
            tail(&gpu_curve),
            cpu_s / steps as f64,
            gpu_s / steps as f64,
            gpu.adapter_name()
        );
    }
}
