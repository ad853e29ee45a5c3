//! End-to-end solves on small synthetic rigs with exact truth (fast in debug).

use parallax_calib::calibration::{calibrate, truth, CalibrateOptions};
use parallax_calib::dataset::synth::{generate, SynthOptions};
use parallax_calib::lens::{Lens, LensModelKind};

/// Narrow pinhole rig: f = 1400 px keeps the seed pinhole (half-diagonal FOV < 35°).
fn pinhole_opts(cameras: usize, frames: usize, noise: f64) -> SynthOptions {
    SynthOptions {
        cameras,
        grid_cols: 2,
        frames,
        lens: Lens::new(LensModelKind::Pinhole, vec![1400.0, 1400.0, 639.5, 479.5]).unwrap(),
        noise_px: noise,
        seed: 7,
        ..Default::default()
    }
}

fn truth_of(
    t: &parallax_calib::dataset::synth::SynthTruth,
    ds: &parallax_calib::dataset::Dataset,
) -> truth::Truth {
    truth::Truth {
        cameras: ds
            .cameras
            .iter()
            .enumerate()
            .map(|(c, spec)| truth::TruthCamera {
                id: spec.id,
                lens: t.lenses[c].clone(),
                rt_cam_from_rig: t.rt_cam_from_rig[c],
            })
            .collect(),
        warp: [0.0; 2],
    }
}

/// Noise-free data: the solve must reach the truth to solver precision.
const NOISEFREE_DIFF_PX: f64 = 1e-4;
const NOISEFREE_ROT_DEG: f64 = 1e-6;

#[test]
fn noisefree_rig_is_recovered_exactly() {
    let (ds, t) = generate(&pinhole_opts(2, 12, 0.0));
    let opts = CalibrateOptions {
        lens_model: Some(LensModelKind::Pinhole),
        ..Default::default()
    };
    let cal = calibrate(&ds, &opts).unwrap();
    let s = truth::score(&ds, &truth_of(&t, &ds), &cal.models);
    eprintln!("{}", cal.summary());
    assert!(
        s.diff_fit_worst_px < NOISEFREE_DIFF_PX,
        "diff worst {} tol {NOISEFREE_DIFF_PX:e}",
        s.diff_fit_worst_px
    );
    let rot = s.rot_err_deg.unwrap();
    assert!(
        rot < NOISEFREE_ROT_DEG,
        "rot err {rot} tol {NOISEFREE_ROT_DEG:e}"
    );
    assert_eq!(cal.report.n_outliers, 0, "no outliers in noise-free data");
}

/// 0.3 px noise, 4 cameras × 20 frames: focal to 0.2 % and extrinsics to 0.05° / 0.5 mm
/// (a few σ of what 8 000 corners determine).
const NOISY_FOCAL_PCT: f64 = 0.2;
const NOISY_ROT_DEG: f64 = 0.05;
const NOISY_TRANS_MM: f64 = 0.5;

#[test]
fn noisy_rig_with_outliers() {
    let (mut ds, t) = generate(&pinhole_opts(4, 20, 0.3));
    // Inject 20 gross outliers (±15 px) deterministically.
    let mut rng = parallax_core::Rng::new(3);
    let mut injected = 0;
    while injected < 20 {
        let k = rng.below(ds.observations.len() as u64) as usize;
        let j = rng.below(100) as usize;
        if let Some(q) = ds.observations[k].corners[j].as_mut() {
            q[0] += if rng.uniform() < 0.5 { -15.0 } else { 15.0 };
            injected += 1;
        }
    }
    let opts = CalibrateOptions {
        lens_model: Some(LensModelKind::Pinhole),
        ..Default::default()
    };
    let cal = calibrate(&ds, &opts).unwrap();
    eprintln!("{}", cal.summary());
    let s = truth::score(&ds, &truth_of(&t, &ds), &cal.models);
    assert!(
        s.focal_err_pct < NOISY_FOCAL_PCT,
        "focal {} tol {NOISY_FOCAL_PCT}",
        s.focal_err_pct
    );
    let (r, tr) = (s.rot_err_deg.unwrap(), s.trans_err_mm.unwrap());
    assert!(r < NOISY_ROT_DEG, "rot {r} tol {NOISY_ROT_DEG}");
    assert!(tr < NOISY_TRANS_MM, "trans {tr} tol {NOISY_TRANS_MM}");
    let n = cal.report.n_outliers;
    assert!((20..=24).contains(&n), "rejected {n} for 20 injected");
}
