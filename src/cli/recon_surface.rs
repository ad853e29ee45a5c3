//! `parallax recon --surface`: a NeuS-style SDF trained on the dataset (any kind `recon`
//! reads), meshed to OUT/mesh.ply (binary PLY) and OUT/mesh.obj in the dataset's world frame
//! and units, with OUT/metrics.json (held-out PSNR/SSIM of the SDF renderer, mesh statistics,
//! and Chamfer distance against the analytic surfaces on the procedural scenes) and OUT/mesh.png
//! (the mesh seen from the first held-out view). With `--remove-box` / `--remove`, masked pixels
//! carry the inpainted background, so the surface is reconstructed without the object.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use parallax_recon::camera::Camera;
use parallax_recon::dataset::{Aabb, Dataset};
use parallax_recon::field::ShDegree;
use parallax_recon::io::write_png_unit;
use parallax_recon::metrics::{mean, psnr, ssim};
use parallax_recon::removal::{prepare, removal_train_views};
use parallax_recon::scene::ProceduralScene;
use parallax_recon::surface::bench::{CONCAVE_BAND_VOX, TRUTH_SPACING_VOX};
use parallax_recon::surface::eval::{geometry_report, truth_points};
use parallax_recon::surface::extract_mesh;
use parallax_recon::surface::mesh::{open_edges, write_obj, write_ply};
use parallax_recon::surface::raster::render_mesh;
use parallax_recon::surface::train::{SurfaceConfig, SurfaceTrainer};
use parallax_recon::train::TrainView;

use super::recon::ReconArgs;

/// Grid of the SDF when `--grid` is absent: 64 vertices along the longest side.
pub const SURFACE_GRID: usize = 64;
/// The mesh picture is at least this wide (small views are scaled up).
const MESH_PNG_MIN_WIDTH: u32 = 256;

/// A pinhole camera with the pose and (first four) intrinsics of `cam`, scaled by `k`.
fn scaled_pinhole(cam: &Camera, k: u32) -> Result<Camera> {
    let p = &cam.lens.params;
    if p.len() < 4 {
        bail!("camera has {} intrinsics, need fx fy cx cy", p.len());
    }
    let s = k as f64;
    Ok(Camera::pinhole(
        [
            p[0] * s,
            p[1] * s,
            (p[2] + 0.5) * s - 0.5,
            (p[3] + 0.5) * s - 0.5,
        ],
        cam.width * k,
        cam.height * k,
        cam.world_from_cam,
    )?)
}

/// Runs `parallax recon --surface`. `bx`: the removal box (or `args.remove` with user masks).
pub fn run_recon_surface(
    args: &ReconArgs,
    ds: &Dataset,
    bx: Option<Aabb>,
    cameras: serde_json::Value,
) -> Result<()> {
    if args.remove_dynamic {
        bail!("--surface cannot be combined with --remove-dynamic");
    }
    let grid = args.grid.unwrap_or(SURFACE_GRID);
    if grid < 4 {
        bail!("--grid {grid}: need at least 4 vertices per side");
    }
    let cfg = SurfaceConfig {
        grid_res: grid,
        coarse_res: (grid / 2).max(4),
        upsample_steps: vec![args.steps() / 6],
        steps: args.steps(),
        batch_rays: args.batch,
        sh: args.sh_degree()?.unwrap_or(ShDegree::Zero),
        ..Default::default()
    };
    let removing = bx.is_some() || args.remove;
    let views: Vec<TrainView> = if removing {
        let inp = super::recon::make_inpainter(args)?;
        let prep = prepare(
            ds,
            bx.as_ref(),
            inp.as_ref(),
            &parallax_recon::masks::MaskOptions::default(),
        )?;
        removal_train_views(ds, &prep)
    } else {
        ds.train.iter().map(TrainView::from_view).collect()
    };
    if views.is_empty() {
        bail!("dataset has no training views");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let t0 = Instant::now();
    let mut tr = SurfaceTrainer::new(cfg, ds.scene_box, views, ds.background);
    for s in 0..args.steps() {
        let st = tr.train_step();
        if (s + 1) % 100 == 0 {
            tracing::info!(
                "surface step {}: mse {:.5}, s {:.2} / voxel",
                s + 1,
                st.rgb_mse,
                tr.field.ln_s.exp()
            );
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let (mut ps, mut ss) = (Vec::new(), Vec::new());
    let renders_dir = args.out.join("renders");
    for v in &ds.test {
        let r = tr.render(&v.camera, ds.background);
        let gt = v
            .clean_rgb
            .clone()
            .filter(|_| removing)
            .unwrap_or_else(|| v.composited(ds.background));
        ps.push(psnr(&r.rgb, &gt, None));
        ss.push(ssim(&r.rgb, &gt, None));
        write_png_unit(&renders_dir.join(format!("{}.png", v.name)), &r.rgb)?;
    }
    let mesh = extract_mesh(&tr.field, 1)?;
    let ply = args.out.join("mesh.ply");
    write_ply(&ply, &mesh)?;
    write_obj(&args.out.join("mesh.obj"), &mesh)?;
    let (boundary, nonmanifold) = open_edges(&mesh);
    if let Some(v) = ds.test.first().or(ds.train.first()) {
        let k = MESH_PNG_MIN_WIDTH.div_ceil(v.camera.width).max(1);
        let cam = scaled_pinhole(&v.camera, k)?;
        write_png_unit(
            &args.out.join("mesh.png"),
            &render_mesh(&mesh, &cam, ds.background),
        )?;
    }
    let voxel = tr.field.final_voxel_m as f64;
    let geometry = if args.dataset == "procedural" || args.dataset == "procedural-removal" {
        let with_removable = args.dataset == "procedural-removal" && !removing;
        let cams: Vec<Camera> = ds.train.iter().map(|v| v.camera.clone()).collect();
        let truth = truth_points(
            &ProceduralScene::new(0),
            with_removable,
            &cams,
            TRUTH_SPACING_VOX * voxel,
            CONCAVE_BAND_VOX * voxel,
        );
        Some(geometry_report(&mesh, &truth, voxel, 0))
    } else {
        None
    };
    let metrics = serde_json::json!({
        "command": parallax_core::command::current(),
        "method": "neus_sdf_grid",
        "heldout_psnr_db": mean(ps),
        "heldout_ssim": mean(ss),
        "train_secs": secs,
        "steps": args.steps(),
        "grid_res": grid,
        "final_voxel_m": voxel,
        "sharpness_per_voxel": tr.field.ln_s.exp(),
        "test_views": ds.test.len(),
        "removal_box": bx,
        "mesh": {
            "path": ply,
            "vertices": mesh.positions.len(),
            "triangles": mesh.triangles.len(),
            "boundary_edges": boundary,
            "nonmanifold_edges": nonmanifold,
        },
        "geometry": geometry,
        "cameras": cameras,
    });
    std::fs::write(
        args.out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)?,
    )
    .with_context(|| format!("writing {}", args.out.join("metrics.json").display()))?;
    println!("{}", serde_json::to_string_pretty(&metrics)?);
    Ok(())
}

/// The surface rows of `parallax bench recon` as text.
pub fn print_surface_rows(sf: &parallax_recon::surface::bench::SurfaceBench) {
    for r in &sf.rows {
        let geo = r.geometry.as_ref().map_or(String::new(), |g| {
            format!(
                "  Chamfer {:.3} vox ({:.1} mm; p95 {:.2} vox)  normals {:.3}  concave {:.1} mm",
                g.chamfer_mean_vox,
                1e3 * g.chamfer_mean_m,
                g.chamfer_p95_vox,
                g.normal_consistency,
                1e3 * g.concave_comp_mean_m
            )
        });
        println!(
            "{:<20} {:<7} {}px grid {:>3}: {:6.2} dB  {:6.1} s  {} steps{geo}",
            r.name, r.method, r.width, r.grid_res, r.heldout_psnr_db, r.train_secs, r.steps
        );
    }
}
