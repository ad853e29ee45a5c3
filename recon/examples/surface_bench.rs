//! Surface measurements without building the CLI: the procedural scene (SDF mesh and the
//! radiance field's density level set against the analytic surfaces, Chamfer against training
//! seconds) and lego (held-out PSNR of the SDF renderer, a picture of the mesh).
//!
//! `cargo run --release -p parallax-recon --example surface_bench -- OUT [procedural|lego|all]
//! [grid] [steps] [eval_every]`
//!
//! Ablations without rebuilding: `SURFACE_LAMBDA_EIK`, `SURFACE_LAMBDA_CURV`,
//! `SURFACE_S_FLOOR_VOX`, `SURFACE_REFINE`, `SURFACE_INIT_STEPS` (0 = sphere),
//! `SURFACE_LR_SDF_VOX`, `SURFACE_CURV_ANNEAL`, `SURFACE_S_INIT_VOX`, `SURFACE_S_ANNEAL`,
//! `SURFACE_STEP_RATIO`, `SURFACE_BATCH`, `SURFACE_LR_LN_S`, `SURFACE_INIT_RADIUS` override
//! the SDF trainer's defaults. `SURFACE_BOWL=0` measures on the scene without the bowl.

use std::path::PathBuf;

use parallax_recon::dataset::load_dataset;
use parallax_recon::field::ShDegree;
use parallax_recon::io::write_png_unit;
use parallax_recon::surface::bench::{procedural_truth, run_density, run_sdf};
use parallax_recon::surface::mesh::{write_obj, write_ply};
use parallax_recon::surface::raster::render_mesh;
use parallax_recon::surface::train::{SdfInit, SurfaceConfig};
use parallax_recon::surface::{density_level_set, extract_mesh};
use parallax_recon::train::TrainConfig;

/// The trainer's defaults with the ablation variables of the module doc applied.
fn with_overrides(mut c: SurfaceConfig) -> SurfaceConfig {
    let var = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(v) = var("SURFACE_LAMBDA_EIK") {
        c.lambda_eikonal = v as f32;
    }
    if let Some(v) = var("SURFACE_LAMBDA_CURV") {
        c.lambda_curvature = Some(v as f32);
    }
    if let Some(v) = var("SURFACE_CURV_ANNEAL") {
        c.curvature_anneal_share = v as f32;
    }
    if let Some(v) = var("SURFACE_S_INIT_VOX") {
        c.s_init_vox = v as f32;
    }
    if let Some(v) = var("SURFACE_S_ANNEAL") {
        c.s_anneal_share = v as f32;
    }
    if let Some(v) = var("SURFACE_STEP_RATIO") {
        c.step_ratio = v as f32;
    }
    if let Some(v) = var("SURFACE_BATCH") {
        c.batch_rays = v as usize;
    }
    if let Some(v) = var("SURFACE_LR_LN_S") {
        c.lr_ln_s = v as f32;
    }
    if let Some(v) = var("SURFACE_INIT_RADIUS") {
        c.init_radius_share = v;
    }
    if let Some(v) = var("SURFACE_S_FLOOR_VOX") {
        c.s_floor_final_vox = v as f32;
    }
    if let Some(v) = var("SURFACE_REFINE") {
        c.refine = v as usize;
    }
    if let Some(v) = var("SURFACE_LR_SDF_VOX") {
        c.lr_sdf_vox = v as f32;
    }
    if let Some(v) = var("SURFACE_INIT_STEPS") {
        c.init = match v as usize {
            0 => SdfInit::Sphere,
            n => SdfInit::DensityField { steps: n },
        };
    }
    c
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(args.get(1).cloned().unwrap_or_else(|| "out/surface".into()));
    let what = args.get(2).cloned().unwrap_or_else(|| "all".into());
    let grid: usize = args.get(3).map_or(Ok(64), |s| s.parse())?;
    let steps: usize = args.get(4).map_or(Ok(900), |s| s.parse())?;
    let ev: usize = args.get(5).map_or(Ok(100), |s| s.parse())?;
    std::fs::create_dir_all(&out)?;
    let log = |s: &str| eprintln!("{s}");
    let mut rows = Vec::new();
    if what == "procedural" || what == "all" || what == "density" {
        let t0 = std::time::Instant::now();
        let bowl = std::env::var("SURFACE_BOWL").map_or(true, |v| v != "0");
        let (ds, truth, voxel) = procedural_truth(64, grid, bowl)?;
        eprintln!("truth in {:.1} s", t0.elapsed().as_secs_f64());
        eprintln!(
            "{} true points, {} in creases, {} on the dent, voxel {:.1} mm",
            truth.len(),
            truth.iter().filter(|t| t.concave).count(),
            truth.iter().filter(|t| t.dent).count(),
            voxel * 1e3
        );
        if what != "density" {
            let cfg = with_overrides(SurfaceConfig {
                grid_res: grid,
                coarse_res: grid / 2,
                upsample_steps: vec![steps / 6],
                steps,
                ..Default::default()
            });
            eprintln!("{cfg:?}");
            let (row, tr) = run_sdf("procedural_sdf", &ds, cfg, Some(&truth), ev, &log)?;
            let mesh = extract_mesh(&tr.field, 1)?;
            write_ply(&out.join("procedural_mesh.ply"), &mesh)?;
            let cam = &ds.test[0].camera;
            let big = parallax_recon::camera::Camera::pinhole(
                {
                    let p = &cam.lens.params;
                    [
                        p[0] * 4.0,
                        p[1] * 4.0,
                        (p[2] + 0.5) * 4.0 - 0.5,
                        (p[3] + 0.5) * 4.0 - 0.5,
                    ]
                },
                cam.width * 4,
                cam.height * 4,
                cam.world_from_cam,
            )?;
            write_png_unit(
                &out.join("procedural_mesh.png"),
                &render_mesh(&mesh, &big, [1.0; 3]),
            )?;
            rows.push(row);
        }
        if what != "procedural" {
            let cfg = TrainConfig {
                grid_res: grid,
                coarse_res: grid / 2,
                upsample_steps: vec![steps / 6],
                steps,
                ..Default::default()
            };
            let (row, tr) = run_density("procedural_density", &ds, cfg, &truth, ev, &log)?;
            rows.push(row);
            write_ply(
                &out.join("procedural_density.ply"),
                &density_level_set(&tr.field, 1)?,
            )?;
        }
    }
    if what == "lego" || what == "all" {
        let dir = PathBuf::from(
            std::env::var("LEGO").unwrap_or_else(|_| "../shared/bench/nerf/lego_100".into()),
        );
        let ds = load_dataset(&dir)?;
        let cfg = SurfaceConfig {
            grid_res: grid,
            coarse_res: grid / 2,
            upsample_steps: vec![steps / 6],
            steps,
            sh: ShDegree::One,
            ..Default::default()
        };
        let (row, tr) = run_sdf("lego_sdf", &ds, cfg, None, ev, &log)?;
        let mesh = extract_mesh(&tr.field, 1)?;
        write_ply(&out.join("lego_mesh.ply"), &mesh)?;
        write_obj(&out.join("lego_mesh.obj"), &mesh)?;
        let cam = &ds.test[0].camera;
        write_png_unit(
            &out.join("lego_mesh.png"),
            &render_mesh(&mesh, cam, [1.0; 3]),
        )?;
        write_png_unit(
            &out.join("lego_sdf_render.png"),
            &tr.render(cam, ds.background).rgb,
        )?;
        rows.push(row);
    }
    println!("{}", serde_json::to_string_pretty(&rows)?);
    Ok(())
}
