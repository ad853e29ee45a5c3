//! DIBR on the GPU (feature `gpu`): [`super::dibr::render`] as the WGSL kernels of
//! `shaders/dibr.wgsl` on wgpu/Vulkan — the forward warp of every used source's disparity with
//! an atomic z-buffer, crack filling, and the backward colour warp with photo-consistency and
//! Gaussian blend, one invocation per pixel. Hole filling (a fraction of a millisecond) stays on
//! the CPU, the same function as the CPU renderer's.
//!
//! The sources are uploaded once ([`GpuDibr::upload`]) and any number of targets rendered from
//! them ([`GpuDibr::render`]): a path of novel views moves only the per-source mappings. The
//! arithmetic is the CPU's in f32; results agree with it to f32 rounding, except where a fused
//! multiply-add decides a rounding tie (nearest pixel of the forward warp, an equal-cost medoid)
//! the other way on a pixel (see the parity test's tolerances).
//!
//! Runs on any Vulkan device, including Mesa's lavapipe; without one [`GpuDibr::new`] returns
//! [`ReconError::NoGpuAdapter`].

use std::time::Instant;

use wgpu::util::DeviceExt;

use super::dibr::{
    check_sources, check_target, fill_holes, select_sources, RenderOptions, RenderTiming, Rendered,
    Selection, Warp,
};
use super::{delta, ArrayGeometry, DisparityMap, LfView};
use crate::error::{ReconError, Result};
use crate::gpu::acquire_device;
use parallax_core::ImageF32;

/// The WGSL source of the DIBR kernels.
pub const DIBR_WGSL: &str = include_str!("../../../shaders/dibr.wgsl");
/// Invocations per workgroup (must match `@workgroup_size` in the shader).
const WORKGROUP: u32 = 64;
/// Workgroups per dispatch row (WebGPU's guaranteed `maxComputeWorkgroupsPerDimension`).
const MAX_GROUPS_X: u32 = 65_535;
/// Most sources one render may use (the kernel's per-pixel sample arrays; `MAX_SOURCES` in the
/// shader). With the default weights a render uses the views within 2.8 pitches: at most 25.
pub const MAX_SOURCES: usize = 32;
/// "No disparity" in the kernels (`EMPTY` in the shader): WGSL may assume no NaN occurs.
const EMPTY: f32 = -1.0e30;
/// Anything above this is a disparity (`VALID` in the shader).
const VALID: f32 = -1.0e29;
/// Floats per target pixel out of the blend: r, g, b, disparity.
const OUT_FLOATS: usize = 4;
/// Bytes of one `Source` record in the shader (12 four-byte fields).
const SOURCE_BYTES: usize = 48;

fn gpu_err(what: &str, e: impl std::fmt::Display) -> ReconError {
    ReconError::Gpu(format!("dibr: {what}: {e}"))
}

/// A Vulkan device with the three DIBR pipelines built.
pub struct GpuDibr {
    device: wgpu::Device,
    queue: wgpu::Queue,
    layout: wgpu::BindGroupLayout,
    forward: wgpu::ComputePipeline,
    cracks: wgpu::ComputePipeline,
    blend: wgpu::ComputePipeline,
    info: wgpu::AdapterInfo,
    max_binding: u64,
}

/// Source views and disparity maps resident on the device, with the scratch of a render.
pub struct GpuSources {
    w: usize,
    h: usize,
    ids: Vec<u32>,
    centres: Vec<[f64; 3]>,
    disp: wgpu::Buffer,
    rgb: wgpu::Buffer,
    zbuf: wgpu::Buffer,
    warped: wgpu::Buffer,
    out: wgpu::Buffer,
    readback: wgpu::Buffer,
    /// Wall time of the upload, ms.
    pub upload_ms: f64,
}

impl GpuSources {
    /// Number of uploaded sources.
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    /// Whether none was uploaded (never: [`GpuDibr::upload`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// Dispatch size for `n` invocations: rows of at most [`MAX_GROUPS_X`] workgroups (the shader
/// folds `gid.y` back in).
fn groups(n: usize) -> (u32, u32) {
    let g = (n as u32).div_ceil(WORKGROUP);
    if g <= MAX_GROUPS_X {
        (g, 1)
    } else {
        (MAX_GROUPS_X, g.div_ceil(MAX_GROUPS_X))
    }
}

fn bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl GpuDibr {
    /// Opens the first Vulkan adapter and compiles the kernels; [`ReconError::NoGpuAdapter`]
    /// without one.
    pub fn new() -> Result<Self> {
        let (device, queue, info, limits) = acquire_device("parallax-dibr")?;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("dibr.wgsl"),
            source: wgpu::ShaderSource::Wgsl(DIBR_WGSL.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("dibr"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                storage_entry(1, true),
                storage_entry(2, true),
                storage_entry(3, true),
                storage_entry(4, false),
                storage_entry(5, false),
                storage_entry(6, false),
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("dibr"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipe = |entry: &str| {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        let (forward, cracks, blend) = (pipe("forward"), pipe("cracks"), pipe("blend"));
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err("compiling dibr.wgsl", e));
        }
        Ok(GpuDibr {
            device,
            queue,
            layout,
            forward,
            cracks,
            blend,
            info,
            max_binding: limits.max_storage_buffer_binding_size,
        })
    }

    /// Adapter name and backend, e.g. "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan)".
    pub fn adapter_name(&self) -> String {
        format!("{} ({:?})", self.info.name, self.info.backend)
    }

    /// Uploads the sources (views and their disparity maps, checked as [`super::dibr::render`]
    /// checks them) and allocates the scratch of a render from them.
    pub fn upload(&self, sources: &[(&LfView, &DisparityMap)]) -> Result<GpuSources> {
        let t = Instant::now();
        let (w, h) = check_sources(sources)?;
        let (n, npix) = (sources.len(), w * h);
        let rgb_bytes = (n * npix * 3 * 4) as u64;
        if rgb_bytes > self.max_binding {
            return Err(ReconError::Gpu(format!(
                "dibr: {n} sources of {w}x{h} need {rgb_bytes} bytes of colour, the device binds at most {}",
                self.max_binding
            )));
        }
        let mut disp = Vec::with_capacity(n * npix);
        let mut rgb = Vec::with_capacity(n * npix * 3);
        for (v, m) in sources {
            disp.extend(
                m.disparity
                    .iter()
                    .map(|&d| if d.is_finite() && d > VALID { d } else { EMPTY }),
            );
            rgb.extend_from_slice(&v.rgb.data);
        }
        let dev = &self.device;
        let init = |label, data: &[f32]| {
            dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &bytes_f32(data),
                usage: wgpu::BufferUsages::STORAGE,
            })
        };
        let scratch = |label, size: usize, usage| {
            dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size as u64,
                usage,
                mapped_at_creation: false,
            })
        };
        let storage = wgpu::BufferUsages::STORAGE;
        let out_bytes = npix * OUT_FLOATS * 4;
        let up = GpuSources {
            w,
            h,
            ids: sources.iter().map(|(v, _)| v.id).collect(),
            centres: sources.iter().map(|(v, _)| v.centre).collect(),
            disp: init("dibr disparity", &disp),
            rgb: init("dibr colour", &rgb),
            zbuf: scratch(
                "dibr zbuf",
                n.min(MAX_SOURCES) * npix * 4,
                storage | wgpu::BufferUsages::COPY_DST,
            ),
            warped: scratch("dibr warped", n.min(MAX_SOURCES) * npix * 4, storage),
            out: scratch(
                "dibr out",
                out_bytes,
                storage | wgpu::BufferUsages::COPY_SRC,
            ),
            readback: scratch(
                "dibr readback",
                out_bytes,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            upload_ms: 0.0,
        };
        dev.poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_err("poll", e))?;
        Ok(GpuSources {
            upload_ms: t.elapsed().as_secs_f64() * 1e3,
            ..up
        })
    }

    /// Renders the view at `target` (pitch units) from the uploaded sources, like
    /// [`super::dibr::render`] on them with the same options. `timing`: wall ms of the forward
    /// and crack passes, of the blend with the read-back, and of the hole fill on the CPU.
    pub fn render(
        &self,
        src: &mut GpuSources,
        g: &ArrayGeometry,
        target: [f64; 3],
        opts: &RenderOptions,
    ) -> Result<Rendered> {
        check_target(g, target)?;
        let Selection { raw, used, wsum } = select_sources(&src.centres, target, opts);
        let (w, h, n) = (src.w, src.h, used.len());
        let npix = w * h;
        if n > MAX_SOURCES {
            return Err(ReconError::Config(format!(
                "dibr: {n} sources above the weight floor, the GPU kernel blends at most {MAX_SOURCES} (raise min_weight_ratio or lower sigma_steps)"
            )));
        }
        let t0 = Instant::now();
        let mut recs: Vec<u8> = Vec::with_capacity(n * SOURCE_BYTES);
        for &k in &used {
            let f = Warp::new(g, delta(src.centres[k], target)).terms();
            let bk = delta(target, src.centres[k]);
            let b = Warp::new(g, bk).terms();
            let vals = [
                f[0],
                f[1],
                f[2],
                b[0],
                b[1],
                b[2],
                f[3],
                f[4],
                bk[0].hypot(bk[1]) as f32,
                raw[k] as f32,
                0.0,
            ];
            recs.extend_from_slice(&(k as u32).to_le_bytes());
            for v in vals {
                recs.extend_from_slice(&v.to_le_bytes());
            }
        }
        let tol = opts.colour_tol;
        let words: [[u8; 4]; 8] = [
            (w as u32).to_le_bytes(),
            (h as u32).to_le_bytes(),
            (n as u32).to_le_bytes(),
            (npix as u32).to_le_bytes(),
            (opts.conflict_tol_px as f32).to_le_bytes(),
            tol.to_le_bytes(),
            (0.25 * tol * tol).to_le_bytes(),
            0f32.to_le_bytes(),
        ];
        let params: Vec<u8> = words.iter().flatten().copied().collect();
        let dev = &self.device;
        let b_params = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("dibr params"),
            contents: &params,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let b_src = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("dibr sources"),
            // A storage binding may not be empty: one zero record when no source is used.
            contents: if recs.is_empty() {
                &[0u8; SOURCE_BYTES]
            } else {
                &recs
            },
            usage: wgpu::BufferUsages::STORAGE,
        });
        let scope = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let buffers = [
            &b_params,
            &b_src,
            &src.disp,
            &src.rgb,
            &src.zbuf,
            &src.warped,
            &src.out,
        ];
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        let bind = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("dibr"),
            layout: &self.layout,
            entries: &entries,
        });
        // Forward warp and cracks, then (timed apart) the blend and its read-back.
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("dibr forward"),
        });
        if n > 0 {
            enc.clear_buffer(&src.zbuf, 0, Some((n * npix * 4) as u64));
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("dibr forward"),
                timestamp_writes: None,
            });
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = groups(n * npix);
            pass.set_pipeline(&self.forward);
            pass.dispatch_workgroups(gx, gy, 1);
            pass.set_pipeline(&self.cracks);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        self.queue.submit([enc.finish()]);
        dev.poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_err("poll", e))?;
        let forward_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let mut enc = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("dibr blend"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("dibr blend"),
                timestamp_writes: None,
            });
            pass.set_bind_group(0, &bind, &[]);
            pass.set_pipeline(&self.blend);
            let (gx, gy) = groups(npix);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        let out_bytes = (npix * OUT_FLOATS * 4) as u64;
        enc.copy_buffer_to_buffer(&src.out, 0, &src.readback, 0, out_bytes);
        self.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(gpu_err("dispatch", e));
        }
        let (tx, rx) = std::sync::mpsc::channel();
        src.readback.map_async(wgpu::MapMode::Read, .., move |r| {
            // The receiver outlives the poll below; a failed send only means it gave up.
            let _ = tx.send(r);
        });
        dev.poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_err("poll", e))?;
        rx.recv()
            .map_err(|e| gpu_err("map_async", e))?
            .map_err(|e| gpu_err("map_async", e))?;
        let mut rgb = ImageF32::new(w as u32, h as u32, 3);
        let mut disparity = vec![f32::NAN; npix];
        let mut holes = vec![false; npix];
        {
            let view = src
                .readback
                .get_mapped_range(..)
                .map_err(|e| gpu_err("get_mapped_range", e))?;
            let f = |j: usize| {
                let b = &view[4 * j..4 * j + 4];
                f32::from_le_bytes([b[0], b[1], b[2], b[3]])
            };
            for p in 0..npix {
                let d = f(OUT_FLOATS * p + 3);
                if d > VALID {
                    for c in 0..3 {
                        rgb.data[3 * p + c] = f(OUT_FLOATS * p + c);
                    }
                    disparity[p] = d;
                } else {
                    holes[p] = true;
                }
            }
        }
        src.readback.unmap();
        let blend_ms = t1.elapsed().as_secs_f64() * 1e3;
        let t2 = Instant::now();
        fill_holes(&mut rgb, &holes);
        let fill_ms = t2.elapsed().as_secs_f64() * 1e3;
        Ok(Rendered {
            rgb,
            disparity,
            holes,
            weights: used.iter().map(|&k| (src.ids[k], raw[k] / wsum)).collect(),
            timing: RenderTiming {
                forward_ms,
                blend_ms,
                fill_ms,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightfield::dibr::render;
    use crate::lightfield::synthetic;

    /// f32 in both, the same operations in the same order; the GPU may fuse a multiply-add,
    /// which moves a position by ~1e-7 px and a colour by ~1e-6: far below this.
    const PARITY_TOL: f32 = 1e-4;
    /// Pixels allowed beyond PARITY_TOL: a fused rounding that puts a forward-warped pixel on
    /// the other side of a ±0.5 px rounding tie, or decides an equal-cost medoid the other
    /// way, changes that pixel's sample set.
    const PARITY_MAX_DIFFERENT_FRAC: f64 = 1e-3;

    fn dibr_or_skip() -> Option<GpuDibr> {
        match GpuDibr::new() {
            Ok(r) => {
                eprintln!("gpu adapter: {}", r.adapter_name());
                Some(r)
            }
            Err(e) => {
                if std::env::var("PARALLAX_REQUIRE_GPU").as_deref() == Ok("1") {
                    panic!("PARALLAX_REQUIRE_GPU=1 but no GPU: {e}");
                }
                eprintln!("skipping GPU DIBR parity test: {e}");
                None
            }
        }
    }

    /// Compares two renders pixel by pixel; returns (pixels differing, worst colour diff).
    fn compare(a: &Rendered, b: &Rendered) -> (usize, f32) {
        let (mut differ, mut worst) = (0usize, 0f32);
        for p in 0..a.holes.len() {
            let dc = (0..3)
                .map(|c| (a.rgb.data[3 * p + c] - b.rgb.data[3 * p + c]).abs())
                .fold(0.0f32, f32::max);
            let dd = match (a.disparity[p].is_finite(), b.disparity[p].is_finite()) {
                (true, true) => (a.disparity[p] - b.disparity[p]).abs(),
                (false, false) => 0.0,
                _ => f32::INFINITY,
            };
            worst = worst.max(dc);
            differ += usize::from(dc.max(dd) > PARITY_TOL || a.holes[p] != b.holes[p]);
        }
        (differ, worst)
    }

    #[test]
    fn gpu_dibr_matches_cpu_render() {
        let Some(gpu) = dibr_or_skip() else {
            return;
        };
        // A 3×3 array with off-plane jitter (δz ≠ 0: the full perspective mapping), a held-out
        // centre and corner camera, and targets between views and in front of the array.
        let opts = synthetic::SyntheticArray {
            jitter_m: 0.002,
            ..Default::default()
        };
        let (lf, maps) = synthetic::render(&opts).unwrap();
        let g = lf.geometry;
        let ro = RenderOptions::default();
        // A tighter colour tolerance sends many pixels down the medoid path too.
        let strict = RenderOptions {
            colour_tol: 0.01,
            ..RenderOptions::default()
        };
        for held in [4usize, 0] {
            let sources: Vec<(&LfView, &DisparityMap)> = (0..lf.views.len())
                .filter(|&k| k != held)
                .map(|k| (&lf.views[k], &maps[k]))
                .collect();
            let mut up = gpu.upload(&sources).unwrap();
            assert_eq!(up.len(), sources.len());
            for target in [lf.views[held].centre, [0.3, -0.2, 0.4], [-0.7, 0.45, 0.0]] {
                for o in [&ro, &strict] {
                    let cpu = render(&g, &sources, target, o).unwrap();
                    let got = gpu.render(&mut up, &g, target, o).unwrap();
                    assert_eq!(got.weights, cpu.weights, "held {held} target {target:?}");
                    let n = cpu.holes.len();
                    let covered = cpu.holes.iter().filter(|&&h| !h).count();
                    assert!(covered > n / 2, "only {covered} of {n} pixels covered");
                    let (differ, worst) = compare(&got, &cpu);
                    eprintln!(
                        "held {held} target {target:?} colour_tol {}: {differ} of {n} pixels differ, worst colour {worst:e}, gpu {:.1}+{:.1} ms",
                        o.colour_tol, got.timing.forward_ms, got.timing.blend_ms
                    );
                    assert!(
                        (differ as f64) <= PARITY_MAX_DIFFERENT_FRAC * n as f64,
                        "held {held} target {target:?}: {differ} of {n} pixels differ by > {PARITY_TOL} (worst colour {worst:e})"
                    );
                }
            }
        }
    }

    #[test]
    fn gpu_dibr_keeps_unknown_disparity_and_refusals() {
        let Some(gpu) = dibr_or_skip() else {
            return;
        };
        let (lf, mut maps) = synthetic::render(&synthetic::SyntheticArray::default()).unwrap();
        // A band of unknown disparity in every map: it must stay out of both renders alike.
        let w = lf.width() as usize;
        for m in &mut maps {
            for y in 10..30 {
                for x in 0..w {
                    m.disparity[y * w + x] = f32::NAN;
                }
            }
        }
        let sources: Vec<(&LfView, &DisparityMap)> = (1..lf.views.len())
            .map(|k| (&lf.views[k], &maps[k]))
            .collect();
        let mut up = gpu.upload(&sources).unwrap();
        let target = lf.views[0].centre;
        let ro = RenderOptions::default();
        let cpu = render(&lf.geometry, &sources, target, &ro).unwrap();
        let got = gpu.render(&mut up, &lf.geometry, target, &ro).unwrap();
        let holes = cpu.holes.iter().filter(|&&h| h).count();
        assert!(holes > 0, "the unknown band left no hole");
        let (differ, worst) = compare(&got, &cpu);
        assert!(
            (differ as f64) <= PARITY_MAX_DIFFERENT_FRAC * cpu.holes.len() as f64,
            "{differ} pixels differ (worst colour {worst:e}); {holes} holes"
        );
        // Off the plane without a focal length, no sources, mismatched sizes: refused.
        let flat = ArrayGeometry {
            inv_f_px: 0.0,
            ..lf.geometry
        };
        assert!(gpu.render(&mut up, &flat, [0.0, 0.0, 0.5], &ro).is_err());
        assert!(gpu.upload(&[]).is_err());
        let small = DisparityMap::new(3, 3);
        assert!(gpu.upload(&[(&lf.views[0], &small)]).is_err());
    }
}
