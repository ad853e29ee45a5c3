//! The HCI reader against the benchmark's own conventions, on ../shared/bench/lightfield
//! (CC BY-NC-SA: read in place, never copied). Skips when the data is absent; fails then
//! under PARALLAX_REQUIRE_TOOLS=1.

use parallax_core::ImageF32;
use parallax_recon::lightfield::hci::{read_pfm, read_scene, CENTRE_VIEW, EVAL_BORDER_PX};
use parallax_recon::lightfield::{bilinear_rgb, crop_mask, map_pixel};
use parallax_recon::metrics::psnr;
use std::path::PathBuf;

fn data_dir() -> Option<PathBuf> {
    let d =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/bench/lightfield/backgammon");
    if d.join("gt_disp_lowres.pfm").exists() {
        return Some(d);
    }
    assert!(
        std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
        "PARALLAX_REQUIRE_TOOLS=1 but {} is missing",
        d.display()
    );
    eprintln!("skipped: {} not found", d.display());
    None
}

/// REFERENCE.md: backward warp of the left / right neighbour into the centre with the GT
/// disparity gives 38.83 / 38.87 dB, the unwarped neighbour 31.6 dB. Our reader, PFM row
/// order and disparity sign must reproduce that (within the bilinear details, 0.3 dB).
const GT_WARP_DB: f64 = 38.83;
const GT_WARP_TOL_DB: f64 = 0.3;

#[test]
fn gt_warp_of_the_left_neighbour_matches_the_reference() {
    let Some(dir) = data_dir() else { return };
    let scene = read_scene(&dir).unwrap();
    let lf = &scene.light_field;
    let (w, h, gt) = read_pfm(&dir.join("gt_disp_lowres.pfm")).unwrap();
    assert_eq!((w, h), (lf.width(), lf.height()));
    let c = lf.index_of(CENTRE_VIEW).unwrap();
    let left = lf.index_of(CENTRE_VIEW - 1).unwrap();
    let dl = [-1.0, 0.0, 0.0];
    let mut warped = ImageF32::new(w, h, 3);
    for y in 0..h as usize {
        for x in 0..w as usize {
            let d = gt[y * w as usize + x] as f64;
            let (xs, ys, _) = map_pixel(&lf.geometry, x as f64, y as f64, d, dl).unwrap();
            if let Some(v) = bilinear_rgb(&lf.views[left].rgb, xs, ys) {
                let i = (y * w as usize + x) * 3;
                warped.data[i..i + 3].copy_from_slice(&v);
            }
        }
    }
    let mask = crop_mask(w, h, EVAL_BORDER_PX);
    let p = psnr(&warped, &lf.views[c].rgb, Some(&mask)).unwrap();
    assert!(
        (p - GT_WARP_DB).abs() <= GT_WARP_TOL_DB,
        "GT warp {p:.2} dB vs reference {GT_WARP_DB} ± {GT_WARP_TOL_DB}"
    );
    let range = scene.disparity_range();
    assert_eq!(range, (-1.7, 0.7), "parameters.cfg disp range");
}
