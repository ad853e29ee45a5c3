//! The surface stage as one call: a NeuS-style SDF trained on a dataset of any kind recon reads
//! (Blender/nerfstudio transforms, a recording joined with a calibration, an ingested phone
//! session, the built-in scenes), optionally without the object in a removal box, meshed to
//! `OUT/mesh.ply` (binary PLY) and `OUT/mesh.obj` in the dataset's world frame and units.
//! [`crate::job::run_job`] runs it for [`crate::job::ReconMode::Surface`]; the report is what
//! `OUT/metrics.json` holds.
//!
//! Files under `OUT`: `mesh.ply`, `mesh.obj`, `mesh.png` (the mesh seen from the first
//! held-out view, or the first training view), `renders/<view>.png|_depth.png|_opacity.png`
//! (the SDF renderer's test views) and `heldout/<view>.png` (their images); with removal also
//! `masks/` and `inpainted/` of the training views.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::camera::Camera;
use crate::dataset::{Aabb, Dataset};
use crate::error::{ReconError, Result};
use crate::field::ShDegree;
use crate::inpaint::Inpainter;
use crate::io::write_png_unit;
use crate::masks::MaskOptions;
use crate::metrics::{mean, psnr, ssim};
use crate::removal::{prepare, removal_train_views};
use crate::scene::ProceduralScene;
use crate::train::{Rendered, TrainView};

use super::bench::{CONCAVE_BAND_VOX, TRUTH_SPACING_VOX};
use super::eval::{geometry_report, truth_points, GeometryReport};
use super::extract_mesh;
use super::mesh::{open_edges, write_obj, write_ply, Mesh};
use super::raster::render_mesh;
use super::train::{SdfInit, SurfaceConfig, SurfaceTrainer};

/// Grid of the SDF when the caller does not choose: 64 vertices along the longest side.
pub const SURFACE_GRID: usize = 64;
/// Steps of the radiance field the SDF starts from ([`SdfInit::DensityField`]) at most, and
/// as a share of the surface's own steps: the start needs only the coarse geometry.
pub const INIT_STEPS_MAX: usize = 300;
pub const INIT_STEPS_SHARE: f64 = 1.0 / 3.0;
/// The mesh picture is at least this wide (small views are scaled up).
pub const MESH_PNG_MIN_WIDTH: u32 = 256;
/// Progress lines every this many steps.
const LOG_EVERY: usize = 100;

/// The mesh's file names under `OUT`.
pub const MESH_PLY: &str = "mesh.ply";
pub const MESH_OBJ: &str = "mesh.obj";
pub const MESH_PNG: &str = "mesh.png";

/// Analytic geometry to score the mesh against (the procedural scene only: a recording's or
/// a phone's surfaces are not known).
#[derive(Clone, Debug)]
pub struct SurfaceTruth {
    pub scene: ProceduralScene,
    /// The removable object is part of the true surface (a dataset with it, not removed).
    pub with_removable: bool,
}

/// Options of a surface job beyond the training knobs of [`crate::job::TrainOptions`].
#[derive(Clone, Debug, Default)]
pub struct SurfaceOptions {
    /// World box of an object to remove (metres): its pixels carry the inpainted background,
    /// so the surface is reconstructed without it.
    pub remove_box: Option<Aabb>,
    /// Remove the object given by the views' own object masks (when `remove_box` is `None`).
    pub remove_masked: bool,
    /// Steps of the radiance field the SDF starts from (default: a third of the steps, at
    /// most [`INIT_STEPS_MAX`]); `Some(0)`: NeuS's sphere.
    pub init_steps: Option<usize>,
    /// Scoring against analytic geometry (`None`: no `geometry` in the report).
    pub truth: Option<SurfaceTruth>,
}

impl SurfaceOptions {
    /// Whether the job removes an object.
    pub fn removing(&self) -> bool {
        self.remove_box.is_some() || self.remove_masked
    }
}

/// `mesh` in metrics.json.
#[derive(Clone, Debug, Serialize)]
pub struct MeshReport {
    pub path: PathBuf,
    pub obj: PathBuf,
    pub picture: Option<PathBuf>,
    pub vertices: usize,
    pub triangles: usize,
    /// Edges with one triangle (where the surface meets the scene box).
    pub boundary_edges: usize,
    pub nonmanifold_edges: usize,
    /// Bounds of the vertices, world frame, metres (`None` for an empty mesh).
    pub bounds_min: Option<[f32; 3]>,
    pub bounds_max: Option<[f32; 3]>,
}

/// metrics.json of a surface job (the `cameras`, `command` and `renderer` fields are filled
/// by the job runner's conventions).
#[derive(Clone, Debug, Serialize)]
pub struct SurfaceReport {
    /// `"neus_sdf_grid"`.
    pub method: &'static str,
    /// Held-out PSNR of the SDF renderer: against the object-free truth where removing and
    /// the dataset has it, else against the captured views (outside the mask when removing).
    pub heldout_psnr_db: Option<f64>,
    pub heldout_ssim: Option<f64>,
    /// Wall seconds of training, the radiance-field start included.
    pub train_secs: f64,
    /// Wall seconds of the radiance-field start alone.
    pub init_secs: f64,
    pub init_steps: usize,
    pub steps: usize,
    pub grid_res: usize,
    pub final_voxel_m: f64,
    pub sharpness_per_voxel: f32,
    pub test_views: usize,
    /// Absent without removal (the report reads its presence as a removal run).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub removal_box: Option<Aabb>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub inpainter: Option<String>,
    pub mesh: MeshReport,
    /// Against the analytic surfaces ([`SurfaceOptions::truth`]).
    pub geometry: Option<GeometryReport>,
    pub renderer: &'static str,
}

/// The surface trainer's configuration for a job of `grid` vertices and `steps` steps.
pub fn surface_config(
    grid: usize,
    steps: usize,
    batch: usize,
    sh: ShDegree,
    init_steps: Option<usize>,
) -> Result<SurfaceConfig> {
    if grid < 4 {
        return Err(ReconError::Config(format!(
            "--grid {grid}: a surface needs at least 4 vertices per side"
        )));
    }
    let init = init_steps
        .unwrap_or(((steps as f64 * INIT_STEPS_SHARE).round() as usize).clamp(1, INIT_STEPS_MAX));
    Ok(SurfaceConfig {
        grid_res: grid,
        coarse_res: (grid / 2).max(4),
        upsample_steps: vec![steps / 6],
        steps,
        batch_rays: batch,
        sh,
        init: if init == 0 {
            SdfInit::Sphere
        } else {
            SdfInit::DensityField { steps: init }
        },
        ..Default::default()
    })
}

/// A pinhole camera with the pose and (first four) intrinsics of `cam`, `k` times larger.
fn scaled_pinhole(cam: &Camera, k: u32) -> Result<Camera> {
    let p = &cam.lens.params;
    if p.len() < 4 {
        return Err(ReconError::Config(format!(
            "camera has {} intrinsics, need fx fy cx cy",
            p.len()
        )));
    }
    let s = k as f64;
    Camera::pinhole(
        [
            p[0] * s,
            p[1] * s,
            (p[2] + 0.5) * s - 0.5,
            (p[3] + 0.5) * s - 0.5,
        ],
        cam.width * k,
        cam.height * k,
        cam.world_from_cam,
    )
}

fn bounds(mesh: &Mesh) -> Option<([f32; 3], [f32; 3])> {
    let first = *mesh.positions.first()?;
    Some(mesh.positions.iter().fold((first, first), |(lo, hi), p| {
        (
            [0, 1, 2].map(|k| lo[k].min(p[k])),
            [0, 1, 2].map(|k| hi[k].max(p[k])),
        )
    }))
}

/// Trains the SDF on `ds` and writes the mesh, renders and pictures under `out` (see the
/// module doc). `cfg` from [`surface_config`]; `inpainter` is used only when removing.
/// `render` writes one view's render (the job's PNG conventions).
pub fn run_surface(
    ds: &Dataset,
    cfg: SurfaceConfig,
    opts: &SurfaceOptions,
    inpainter: &dyn Inpainter,
    out: &Path,
    write_render: &dyn Fn(&Path, &str, &Rendered) -> Result<()>,
    log: &dyn Fn(&str),
) -> Result<(SurfaceReport, SurfaceTrainer)> {
    let removing = opts.removing();
    let (views, test_masks) = if removing {
        let prep = prepare(
            ds,
            opts.remove_box.as_ref(),
            inpainter,
            &MaskOptions::default(),
        )?;
        for (v, m) in ds
            .train
            .iter()
            .chain(&ds.test)
            .zip(prep.train_masks.iter().chain(&prep.test_masks))
        {
            write_png_unit(&out.join("masks").join(format!("{}.png", v.name)), m)?;
        }
        for (v, (rgb, _)) in ds.train.iter().zip(&prep.inpainted) {
            write_png_unit(&out.join("inpainted").join(format!("{}.png", v.name)), rgb)?;
        }
        (removal_train_views(ds, &prep), Some(prep.test_masks))
    } else {
        (ds.train.iter().map(TrainView::from_view).collect(), None)
    };
    if views.is_empty() {
        return Err(ReconError::Config("dataset has no training views".into()));
    }
    let init_steps = match cfg.init {
        SdfInit::DensityField { steps } => steps,
        SdfInit::Sphere => 0,
    };
    let steps = cfg.steps;
    let grid_res = cfg.grid_res;
    let t0 = Instant::now();
    let mut tr = SurfaceTrainer::new(cfg, ds.scene_box, views, ds.background);
    let init_secs = t0.elapsed().as_secs_f64();
    log(&format!(
        "surface: started from {} in {init_secs:.1} s",
        if init_steps > 0 {
            format!("a {init_steps}-step radiance field's level set")
        } else {
            "a sphere".into()
        }
    ));
    for s in 0..steps {
        let st = tr.train_step();
        if (s + 1) % LOG_EVERY == 0 || s + 1 == steps {
            log(&format!(
                "surface step {}: mse {:.5}, s {:.2} / voxel, {:.1} s",
                s + 1,
                st.rgb_mse,
                tr.field.ln_s.exp(),
                t0.elapsed().as_secs_f64()
            ));
        }
    }
    let train_secs = t0.elapsed().as_secs_f64();
    let (mut ps, mut ss) = (Vec::new(), Vec::new());
    for (i, v) in ds.test.iter().enumerate() {
        let r = tr.render(&v.camera, ds.background);
        let captured = v.composited(ds.background);
        let clean = v.clean_rgb.as_ref().filter(|_| removing);
        // Removing without an object-free truth (a recording): only outside the mask does the
        // captured view show what the surface should.
        let outside = match (&test_masks, clean) {
            (Some(m), None) => m.get(i).map(|m| {
                let mut o = m.clone();
                o.data.iter_mut().for_each(|x| *x = 1.0 - *x);
                o
            }),
            _ => None,
        };
        let gt = clean.unwrap_or(&captured);
        ps.push(psnr(&r.rgb, gt, outside.as_ref()));
        ss.push(ssim(&r.rgb, gt, outside.as_ref()));
        write_render(&out.join("renders"), &v.name, &r)?;
        write_png_unit(
            &out.join("heldout").join(format!("{}.png", v.name)),
            &captured,
        )?;
    }
    let mesh = extract_mesh(&tr.field, 1)?;
    let ply = out.join(MESH_PLY);
    let obj = out.join(MESH_OBJ);
    write_ply(&ply, &mesh)?;
    write_obj(&obj, &mesh)?;
    let (boundary_edges, nonmanifold_edges) = open_edges(&mesh);
    let picture = match ds.test.first().or(ds.train.first()) {
        Some(v) => {
            let k = MESH_PNG_MIN_WIDTH.div_ceil(v.camera.width.max(1)).max(1);
            let cam = scaled_pinhole(&v.camera, k)?;
            let p = out.join(MESH_PNG);
            write_png_unit(&p, &render_mesh(&mesh, &cam, ds.background))?;
            Some(p)
        }
        None => None,
    };
    let voxel = tr.field.final_voxel_m as f64;
    let geometry = opts.truth.as_ref().map(|t| {
        let cams: Vec<Camera> = ds.train.iter().map(|v| v.camera.clone()).collect();
        let truth = truth_points(
            &t.scene,
            t.with_removable,
            &cams,
            TRUTH_SPACING_VOX * voxel,
            CONCAVE_BAND_VOX * voxel,
        );
        geometry_report(&mesh, &truth, voxel, 0)
    });
    if let Some(g) = &geometry {
        log(&format!(
            "surface: Chamfer {:.3} voxel ({:.1} mm), normals {:.3}",
            g.chamfer_mean_vox,
            1e3 * g.chamfer_mean_m,
            g.normal_consistency
        ));
    }
    let b = bounds(&mesh);
    let report = SurfaceReport {
        method: "neus_sdf_grid",
        heldout_psnr_db: mean(ps),
        heldout_ssim: mean(ss),
        train_secs,
        init_secs,
        init_steps,
        steps,
        grid_res,
        final_voxel_m: voxel,
        sharpness_per_voxel: tr.field.ln_s.exp(),
        test_views: ds.test.len(),
        removal_box: opts.remove_box,
        inpainter: removing.then(|| inpainter.name().to_string()),
        mesh: MeshReport {
            path: ply,
            obj,
            picture,
            vertices: mesh.positions.len(),
            triangles: mesh.triangles.len(),
            boundary_edges,
            nonmanifold_edges,
            bounds_min: b.map(|b| b.0),
            bounds_max: b.map(|b| b.1),
        },
        geometry,
        renderer: "cpu",
    };
    Ok((report, tr))
}
