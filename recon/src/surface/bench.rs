//! Surface rows of `parallax bench recon`: on the procedural scene (analytic geometry), the
//! Chamfer distance and normal consistency of the SDF's mesh against the true visible surfaces,
//! and of the radiance field's density level set measured the same way, both as curves against
//! training seconds; on Blender lego, the SDF renderer's held-out PSNR.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::dataset::{load_dataset, Dataset};
use crate::error::Result;
use crate::metrics::{mean, psnr, ssim};
use crate::scene::{ProceduralScene, SceneOptions};
use crate::train::{TrainConfig, TrainView, Trainer};

use super::eval::{geometry_report, geometry_report_at, truth_points, GeometryReport, TruthPoint};
use super::train::{SurfaceConfig, SurfaceTrainer};
use super::{density_level_set, extract_mesh};

/// One checkpoint of a geometry curve.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SurfacePoint {
    pub step: usize,
    pub train_secs: f64,
    pub chamfer_mean_vox: Option<f64>,
    pub heldout_psnr_db: Option<f64>,
}

/// One surface run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SurfaceRow {
    pub name: String,
    /// `sdf` (NeuS mesh) or `density` (the radiance field's level set).
    pub method: String,
    pub width: u32,
    pub grid_res: usize,
    pub steps: usize,
    /// Seconds of training, the SDF's radiance-field start ([`SurfaceRow::init_secs`])
    /// included; every curve point's seconds include it too.
    pub train_secs: f64,
    /// Seconds of the SDF's start (0 for the density rows).
    #[serde(default)]
    pub init_secs: f64,
    pub heldout_psnr_db: f64,
    pub heldout_ssim: f64,
    /// Learned sharpness, per final voxel (sdf only).
    pub s_per_voxel: Option<f64>,
    pub mesh_triangles: usize,
    /// Edges with one triangle (the mesh meets the grid border there).
    pub boundary_edges: usize,
    pub geometry: Option<GeometryReport>,
    pub curve: Vec<SurfacePoint>,
}

/// All surface rows.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SurfaceBench {
    pub rows: Vec<SurfaceRow>,
}

/// True-surface sample spacing, in final voxels (fine enough that nearest-point distances are
/// within a few hundredths of a voxel of point-to-surface distances).
pub const TRUTH_SPACING_VOX: f64 = 0.1;
/// Curve checkpoints use every this-many-th true point and a mesh sampled this coarsely
/// (voxels): a tenth of the work, a few hundredths of a voxel of bias.
pub const CURVE_TRUTH_STRIDE: usize = 10;
pub const CURVE_MESH_SPACING_VOX: f64 = 0.25;

fn curve_chamfer(mesh: &super::mesh::Mesh, truth: &[TruthPoint], voxel: f64) -> f64 {
    let sub: Vec<TruthPoint> = truth.iter().step_by(CURVE_TRUTH_STRIDE).copied().collect();
    geometry_report_at(mesh, &sub, voxel, CURVE_MESH_SPACING_VOX, 0).chamfer_mean_vox
}

/// A true point is in a concave crease when a second solid is within this many voxels.
pub const CONCAVE_BAND_VOX: f64 = 2.0;

fn heldout<F: Fn(&crate::camera::Camera, [f32; 3]) -> crate::train::Rendered>(
    ds: &Dataset,
    render: F,
) -> (f64, f64) {
    let mut p = Vec::new();
    let mut s = Vec::new();
    for v in &ds.test {
        let r = render(&v.camera, ds.background);
        let gt = v
            .clean_rgb
            .clone()
            .unwrap_or_else(|| v.composited(ds.background));
        p.push(psnr(&r.rgb, &gt, None));
        s.push(ssim(&r.rgb, &gt, None));
    }
    (mean(p).unwrap_or(f64::NAN), mean(s).unwrap_or(f64::NAN))
}

/// Trains the SDF on `ds`, with checkpoints every `eval_every` steps (geometry when `truth`).
pub fn run_sdf(
    name: &str,
    ds: &Dataset,
    cfg: SurfaceConfig,
    truth: Option<&[TruthPoint]>,
    eval_every: usize,
    log: &dyn Fn(&str),
) -> Result<(SurfaceRow, SurfaceTrainer)> {
    let views = ds.train.iter().map(TrainView::from_view).collect();
    let t_init = Instant::now();
    let mut tr = SurfaceTrainer::new(cfg.clone(), ds.scene_box, views, ds.background);
    let init_secs = t_init.elapsed().as_secs_f64();
    let mut secs = init_secs;
    let mut curve = Vec::new();
    let voxel = tr.field.final_voxel_m as f64;
    for s in 0..cfg.steps {
        let t0 = Instant::now();
        tr.train_step();
        secs += t0.elapsed().as_secs_f64();
        if (s + 1) % eval_every.max(1) == 0 || s + 1 == cfg.steps {
            let chamfer = match truth {
                Some(t) => Some(curve_chamfer(&extract_mesh(&tr.field, 1)?, t, voxel)),
                None => None,
            };
            let psnr_now = if truth.is_none() {
                Some(heldout(ds, |c, bg| tr.render(c, bg)).0)
            } else {
                None
            };
            log(&format!(
                "  {name} step {}: {secs:.1} s, Chamfer {chamfer:?} vox, PSNR {psnr_now:?}, s {:.2}/voxel",
                s + 1,
                tr.field.ln_s.exp()
            ));
            curve.push(SurfacePoint {
                step: s + 1,
                train_secs: secs,
                chamfer_mean_vox: chamfer,
                heldout_psnr_db: psnr_now,
            });
        }
    }
    let mesh = extract_mesh(&tr.field, 1)?;
    let (p, q) = heldout(ds, |c, bg| tr.render(c, bg));
    let geometry = truth.map(|t| geometry_report(&mesh, t, voxel, 0));
    let row = SurfaceRow {
        name: name.to_string(),
        method: "sdf".into(),
        width: ds.train.first().map_or(0, |v| v.camera.width),
        grid_res: cfg.grid_res,
        steps: cfg.steps,
        train_secs: secs,
        init_secs,
        heldout_psnr_db: p,
        heldout_ssim: q,
        s_per_voxel: Some(tr.field.ln_s.exp() as f64),
        mesh_triangles: mesh.triangles.len(),
        boundary_edges: super::mesh::open_edges(&mesh).0,
        geometry,
        curve,
    };
    Ok((row, tr))
}

/// Trains the radiance field on `ds` and measures its density level set.
pub fn run_density(
    name: &str,
    ds: &Dataset,
    cfg: TrainConfig,
    truth: &[TruthPoint],
    eval_every: usize,
    log: &dyn Fn(&str),
) -> Result<(SurfaceRow, Trainer)> {
    let views = ds.train.iter().map(TrainView::from_view).collect();
    let mut tr = Trainer::new(cfg.clone(), ds.scene_box, views, ds.background);
    let mut secs = 0.0;
    let mut curve = Vec::new();
    let voxel = tr.field.density_scale.recip() as f64;
    for s in 0..cfg.steps {
        let t0 = Instant::now();
        tr.train_step();
        secs += t0.elapsed().as_secs_f64();
        if (s + 1) % eval_every.max(1) == 0 || s + 1 == cfg.steps {
            let c = curve_chamfer(&density_level_set(&tr.field, 1)?, truth, voxel);
            log(&format!(
                "  {name} step {}: {secs:.1} s, Chamfer {c:.3} vox",
                s + 1
            ));
            curve.push(SurfacePoint {
                step: s + 1,
                train_secs: secs,
                chamfer_mean_vox: Some(c),
                heldout_psnr_db: None,
            });
        }
    }
    let mesh = density_level_set(&tr.field, 1)?;
    let (p, q) = heldout(ds, |c, bg| tr.render(c, bg));
    let row = SurfaceRow {
        name: name.to_string(),
        method: "density".into(),
        width: ds.train.first().map_or(0, |v| v.camera.width),
        grid_res: cfg.grid_res,
        steps: cfg.steps,
        train_secs: secs,
        init_secs: 0.0,
        heldout_psnr_db: p,
        heldout_ssim: q,
        s_per_voxel: None,
        mesh_triangles: mesh.triangles.len(),
        boundary_edges: super::mesh::open_edges(&mesh).0,
        geometry: Some(geometry_report(&mesh, truth, voxel, 0)),
        curve,
    };
    Ok((row, tr))
}

/// The procedural dataset of the surface rows and its true visible surface points; `bowl`
/// adds the dented block ([`ProceduralScene::with_bowl`]), whose dent is reported apart.
pub fn procedural_truth(
    size: u32,
    grid_res: usize,
    bowl: bool,
) -> Result<(Dataset, Vec<TruthPoint>, f64)> {
    let scene = if bowl {
        ProceduralScene::new(0).with_bowl(0)
    } else {
        ProceduralScene::new(0)
    };
    let ds = scene.dataset(&SceneOptions {
        width: size,
        height: size,
        ..Default::default()
    })?;
    let res = crate::field::res_for_box(&ds.scene_box, grid_res);
    let voxel = (ds.scene_box.max[0] - ds.scene_box.min[0]) / (res[0] - 1) as f64;
    let cams: Vec<_> = ds.train.iter().map(|v| v.camera.clone()).collect();
    let truth = truth_points(
        &scene,
        false,
        &cams,
        TRUTH_SPACING_VOX * voxel,
        CONCAVE_BAND_VOX * voxel,
    );
    Ok((ds, truth, voxel))
}

/// The surface rows: procedural SDF and density level set, lego SDF (when `lego_dir` holds it).
pub fn run_surface_bench(
    quick: bool,
    lego_dir: Option<&std::path::Path>,
    eval_every: usize,
    log: &dyn Fn(&str),
) -> Result<SurfaceBench> {
    let mut rows = Vec::new();
    let (size, grid, steps) = if quick { (32, 32, 200) } else { (64, 64, 900) };
    let (ds, truth, _) = procedural_truth(size, grid, true)?;
    log(&format!(
        "surface: {} true points ({} in creases, {} on the bowl's dent)",
        truth.len(),
        truth.iter().filter(|t| t.concave).count(),
        truth.iter().filter(|t| t.dent).count()
    ));
    let cfg = SurfaceConfig {
        grid_res: grid,
        coarse_res: grid / 2,
        upsample_steps: vec![steps / 6],
        steps,
        ..Default::default()
    };
    let ev = eval_every.max(1);
    let (row, _) = run_sdf(
        &format!("{size}px_g{grid}_sdf"),
        &ds,
        cfg,
        Some(&truth),
        ev,
        log,
    )?;
    rows.push(row);
    let rf = TrainConfig {
        grid_res: grid,
        coarse_res: grid / 2,
        upsample_steps: vec![steps / 6],
        steps,
        ..Default::default()
    };
    rows.push(
        run_density(
            &format!("{size}px_g{grid}_density"),
            &ds,
            rf,
            &truth,
            ev,
            log,
        )?
        .0,
    );
    if let Some(dir) = lego_dir.filter(|d| d.join("transforms_train.json").is_file()) {
        let ds = load_dataset(dir)?;
        let steps = if quick { 100 } else { 1500 };
        let cfg = SurfaceConfig {
            grid_res: if quick { 48 } else { 128 },
            coarse_res: if quick { 24 } else { 64 },
            upsample_steps: vec![steps / 6],
            steps,
            sh: crate::field::ShDegree::One,
            ..Default::default()
        };
        let (row, _) = run_sdf("lego_100_sdf", &ds, cfg, None, ev.max(steps / 6), log)?;
        rows.push(row);
    }
    Ok(SurfaceBench { rows })
}
