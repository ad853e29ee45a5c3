use parallax_recon::metrics::psnr;
use parallax_recon::scene::{ProceduralScene, SceneOptions};
use parallax_recon::train::{TrainConfig, TrainView, Trainer};
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |k: &str, d: f64| -> f64 {
        args.iter()
            .position(|a| a == k)
            .map(|i| args[i + 1].parse().unwrap())
            .unwrap_or(d)
    };
    let w = get("--w", 64.0) as u32;
    let scene = ProceduralScene::new(0);
    let opts = SceneOptions {
        width: w,
        height: w,
        train_views: 40,
        test_views: 10,
        supersample: get("--ss", 2.0) as u32,
        ..Default::default()
    };
    let ds = scene.dataset(&opts).unwrap();
    let views = ds.train.iter().map(TrainView::from_view).collect();
    let steps = get("--steps", 600.0) as usize;
    let cfg = TrainConfig {
        grid_res: get("--res", 48.0) as usize,
        coarse_res: get("--coarse", 24.0) as usize,
        upsample_steps: vec![get("--up", 150.0) as usize],
        steps,
        batch_rays: get("--batch", 4096.0) as usize,
        lr_density: get("--lrd", 0.2) as f32,
        lr_colour: get("--lrc", 0.2) as f32,
        lambda_dist: get("--dist", 0.0) as f32,
        lambda_tv: get("--tv", 0.0) as f32,
        alpha_init: get("--ainit", 1e-3) as f32,
        step_ratio: get("--sr", 0.5) as f32,
        occupancy_alpha: get("--occa", 1e-2) as f32,
        lr_final_ratio: get("--lrf", 0.2) as f32,
        ..Default::default()
    };
    let mut tr = Trainer::new(cfg, ds.scene_box, views, ds.background);
    let t0 = Instant::now();
    let mut train_secs = 0.0;
    for s in 0..steps {
        let ts = Instant::now();
        let st = tr.train_step();
        train_secs += ts.elapsed().as_secs_f64();
        if (s + 1) % 100 == 0 || s == 0 {
            let p: f64 = ds
                .test
                .iter()
                .map(|v| {
                    let r = tr.render(&v.camera, ds.background);
                    psnr(&r.rgb, &v.composited(ds.background), None).unwrap()
                })
                .sum::<f64>()
                / ds.test.len() as f64;
            let mut d: Vec<f32> = tr
                .field
                .data
                .iter()
                .step_by(tr.field.stride)
                .cloned()
                .collect();
            d.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
            println!(
                "raw q05 {:.2} q25 {:.2} q50 {:.2} q75 {:.2} q95 {:.2} shift {:.2}",
                q(0.05),
                q(0.25),
                q(0.5),
                q(0.75),
                q(0.95),
                tr.field.density_shift
            );
            println!(
                "step {} train_s {:.2} wall {:.2} mse {:.5} spr {:.1} occ {:.3} heldout {:.2} dB",
                s + 1,
                train_secs,
                t0.elapsed().as_secs_f64(),
                st.rgb_mse,
                st.samples as f64 / st.rays as f64,
                tr.occupancy.fill_ratio(),
                p
            );
        }
    }
    for (i, v) in ds.test.iter().enumerate().take(3) {
        let r = tr.render(&v.camera, ds.background);
        let gt = v.composited(ds.background);
        let mut both = parallax_core::ImageF32::new(gt.width * 3, gt.height, 3);
        for y in 0..gt.height {
            for x in 0..gt.width {
                for c in 0..3 {
                    both.set(x, y, c, gt.get(x, y, c));
                    both.set(x + gt.width, y, c, r.rgb.get(x, y, c));
                    both.set(
                        x + 2 * gt.width,
                        y,
                        c,
                        0.5 + 2.0 * (r.rgb.get(x, y, c) - gt.get(x, y, c)),
                    );
                }
            }
        }
        parallax_recon::io::write_png_unit(
            std::path::Path::new(&format!("/tmp/tune_{i}.png")),
            &both,
        )
        .unwrap();
        println!("view {i} psnr {:.2}", psnr(&r.rgb, &gt, None).unwrap());
    }
}
