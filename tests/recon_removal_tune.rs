//! The removal options' tuning capture: the simulator room seen from an orbit of 7 rig
//! positions (other camera poses and other held-out views than the 8-position orbit the removal
//! goal is measured on, tests/recon_removal_room.rs). The removal defaults were chosen here
//! (recon/src/removal.rs). The test asserts the goal on this capture too and prints the
//! masked PSNR split into seen / unseen / seen-in-shadow pixels; the `TUNE_*` variables
//! override options (`TUNE_LDEPTH`, `TUNE_LDIST`, `TUNE_LREG`, `TUNE_ROUNDS`,
//! `TUNE_MVCHECK`, `TUNE_MVCOLOUR`, `TUNE_MVDROP`, `TUNE_MVUNSEEN`, `TUNE_SEED`, `TUNE_STEPS`,
//! `TUNE_FRAMESETS`, `TUNE_MODES=c|b|bc`, `TUNE_DUMP=DIR` for PNGs).
//! `cargo test --release --test recon_removal_tune -- --ignored --nocapture` (~1–3 min).

use std::path::PathBuf;

use parallax::cli::recon::{sim_room_orbit_scene, SIM_ROOM_WIDTH};
use parallax_core::ImageF32;
use parallax_recon::inpaint::PatchMatchInpainter;
use parallax_recon::io::write_png_unit;
use parallax_recon::removal::{
    inpaint_only, prepare, render_test, score, seen_from_other_views, shadowed_in_other_views,
    train_removal, RemovalMode,
};

fn env_f(name: &str) -> Option<f64> {
    std::env::var(name).ok().and_then(|s| s.parse().ok())
}

fn split(masks: &[ImageF32], seen: &[ImageF32], keep_seen: bool) -> Vec<ImageF32> {
    masks
        .iter()
        .zip(seen)
        .map(|(m, s)| {
            let mut o = m.clone();
            for (x, &v) in o.data.iter_mut().zip(&s.data) {
                if (v > 0.5) != keep_seen {
                    *x = 0.0;
                }
            }
            o
        })
        .collect()
}

/// The removal goal of issue 6, as in tests/recon_removal_room.rs.
const MIN_GAIN_OVER_INPAINT_DB: f64 = 2.0;

#[test]
#[ignore]
fn view_selection_beats_all_views_and_inpainting_on_the_tuning_orbit() {
    let fs = env_f("TUNE_FRAMESETS").unwrap_or(7.0) as usize;
    let dir = std::env::temp_dir().join(format!("parallax_tune_{fs}"));
    let _ = std::fs::remove_dir_all(&dir);
    let mut sc = sim_room_orbit_scene(&dir, SIM_ROOM_WIDTH, fs).unwrap();
    let cfg = &mut sc.config;
    if let Some(v) = env_f("TUNE_ROUNDS") {
        cfg.rounds = v as usize;
    }
    if let Some(v) = env_f("TUNE_LDEPTH") {
        cfg.train.lambda_depth = v as f32;
    }
    if let Some(v) = env_f("TUNE_LDIST") {
        cfg.train.lambda_dist = v as f32;
    }
    if let Some(v) = env_f("TUNE_LREG") {
        cfg.train.lambda_reg = v as f32;
    }
    if let Some(v) = env_f("TUNE_MVCHECK") {
        cfg.multiview_check = v > 0.5;
    }
    if let Some(v) = env_f("TUNE_MVCOLOUR") {
        cfg.multiview_colour = v > 0.5;
    }
    if let Some(v) = env_f("TUNE_MVDROP") {
        cfg.multiview_drop_contradicted = v > 0.5;
    }
    if let Some(v) = env_f("TUNE_MVUNSEEN") {
        cfg.multiview_unseen_always = v > 0.5;
    }
    if let Some(v) = env_f("TUNE_SEED") {
        cfg.train.seed = v as u64;
    }
    if let Some(v) = env_f("TUNE_STEPS") {
        cfg.train.steps = v as usize;
    }
    let ds = &sc.dataset;
    let inp = PatchMatchInpainter::default();
    let prep = prepare(ds, Some(&sc.removal_box), &inp, &cfg.mask).unwrap();
    let seen = seen_from_other_views(ds, &prep.test_masks);
    let (sm, um) = (
        split(&prep.test_masks, &seen, true),
        split(&prep.test_masks, &seen, false),
    );
    let shadow = shadowed_in_other_views(ds, &prep.test_masks);
    let (shm, litm) = (split(&sm, &shadow, true), split(&sm, &shadow, false));
    let cnt = |v: &[ImageF32]| {
        v.iter()
            .map(|m| m.data.iter().filter(|&&x| x > 0.5).count())
            .sum::<usize>()
    };
    eprintln!(
        "TUNE masked px {} seen {} shadowed {}",
        cnt(&prep.test_masks),
        cnt(&sm),
        cnt(&shm)
    );
    let dump: Option<PathBuf> = std::env::var("TUNE_DUMP").ok().map(PathBuf::from);
    let report = |tag: &str, preds: &[(ImageF32, Option<ImageF32>)]| -> f64 {
        let m = score(&ds.test, preds, &prep.test_masks).unwrap();
        let s = score(&ds.test, preds, &sm).unwrap();
        let u = score(&ds.test, preds, &um).unwrap();
        let sh = score(&ds.test, preds, &shm).unwrap();
        let li = score(&ds.test, preds, &litm).unwrap();
        eprintln!(
            "TUNE {tag}: lit {:.3} shadow {:.3}",
            li.psnr_masked_db.unwrap_or(f64::NAN),
            sh.psnr_masked_db.unwrap_or(f64::NAN)
        );
        eprintln!(
            "TUNE {tag}: masked {:.3} seen {:.3} unseen {:.3} full {:.3} depthL1 {:.3}",
            m.psnr_masked_db.unwrap_or(f64::NAN),
            s.psnr_masked_db.unwrap_or(f64::NAN),
            u.psnr_masked_db.unwrap_or(f64::NAN),
            m.psnr_full_db.unwrap_or(f64::NAN),
            m.depth_l1_masked_m.unwrap_or(f64::NAN)
        );
        if let Some(d) = &dump {
            std::fs::create_dir_all(d).unwrap();
            for (i, ((rgb, _), v)) in preds.iter().zip(&ds.test).enumerate().take(4) {
                write_png_unit(&d.join(format!("{tag}_{i}.png")), rgb).unwrap();
                if let Some(g) = &v.clean_rgb {
                    write_png_unit(&d.join(format!("truth_{i}.png")), g).unwrap();
                }
            }
        }
        m.psnr_masked_db.unwrap()
    };
    let a = inpaint_only(ds, &prep.test_masks, &inp).unwrap();
    let a_db = report("a", &a);
    let modes: Vec<RemovalMode> = match std::env::var("TUNE_MODES").as_deref() {
        Ok("c") => vec![RemovalMode::ViewSelection],
        Ok("b") => vec![RemovalMode::AllViews],
        _ => vec![RemovalMode::AllViews, RemovalMode::ViewSelection],
    };
    let mut got = Vec::new();
    for mode in modes {
        let t0 = std::time::Instant::now();
        let (tr, log) = train_removal(ds, &prep, cfg, mode);
        let secs = t0.elapsed().as_secs_f64();
        let preds: Vec<_> = render_test(&tr, ds)
            .into_iter()
            .map(|r| (r.rgb, Some(r.depth_m)))
            .collect();
        eprintln!(
            "{mode:?}: {secs:.1} s, kept {:?}",
            log.kept.iter().map(|k| k.len()).collect::<Vec<_>>()
        );
        got.push((mode, report(&format!("{mode:?}"), &preds)));
    }
    let db = |m: RemovalMode| got.iter().find(|g| g.0 == m).map(|g| g.1);
    if let Some(c) = db(RemovalMode::ViewSelection) {
        assert!(
            c >= a_db + MIN_GAIN_OVER_INPAINT_DB,
            "(c) view selection {c:.2} dB < (a) inpaint-only {a_db:.2} dB + {MIN_GAIN_OVER_INPAINT_DB} dB"
        );
        if let Some(b) = db(RemovalMode::AllViews) {
            assert!(
                c >= b,
                "(c) view selection {c:.2} dB < (b) all views {b:.2} dB"
            );
        }
    }
}
