//! Detector timing on the bench's views (800x600, 9x6 board, 1 px blur, 20° tilt), for
//! profiling. Never asserts time; it does assert that every board is found with right ids, so
//! a speed-up that breaks detection fails here too.
//!
//! Run: `cargo test --release -p parallax-calib --test detect_speed -- --ignored --nocapture`
//! (with `PARALLAX_DETECT_SPEED_REPS=N` to repeat the detection N times for `perf record`).

use parallax_calib::detect::synth::SynthView;
use parallax_calib::detect::{ChessboardDetector, CornerRefinement, Detector};
use parallax_calib::Target;
use parallax_core::Rng;
use std::time::Instant;

/// A right id puts a corner within this of its truth; a wrong one is a square away.
const ID_MATCH_PX: f64 = 0.5;

#[test]
#[ignore = "timing harness: run with --release -- --ignored --nocapture"]
fn chessboard_detection_time_per_image() {
    let target = Target::Chessboard {
        rows: 6,
        cols: 9,
        square_m: 0.03,
    };
    let (w, h) = (800u32, 600u32);
    let mut rng = Rng::new(7);
    let views: Vec<_> = (0..6)
        .map(|_| {
            let f = 0.9 * w as f64;
            let dist = 0.30 * f / (0.5 * w as f64) * rng.range(0.9, 1.2);
            let mut v = SynthView::looking_at(
                &target,
                w,
                h,
                f,
                dist,
                rng.range(5.0, 50.0),
                rng.range(0.0, 180.0),
                rng.range(-20.0, 20.0),
                false,
            );
            v.seed = rng.next_u64();
            let img = v.render(&target);
            // Quantise as the bench does (PNG u8).
            let mut img = img;
            img.data
                .iter_mut()
                .for_each(|x| *x = (x.clamp(0.0, 1.0) * 255.0).round() / 255.0);
            (img, v.truth(&target))
        })
        .collect();
    let reps: usize = std::env::var("PARALLAX_DETECT_SPEED_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    for refinement in [CornerRefinement::Gradient, CornerRefinement::Symmetry] {
        let det = ChessboardDetector {
            refinement,
            ..Default::default()
        };
        let t0 = Instant::now();
        let (mut ss, mut n) = (0.0, 0usize);
        for _ in 0..reps {
            for (img, truth) in &views {
                let o = det.detect(img, &target).unwrap().expect("board found");
                assert_eq!(o.points.len(), 54, "{refinement:?}: corners found");
                for p in &o.points {
                    let t = truth[p.id].expect("visible");
                    let d2 = (p.q[0] - t[0]).powi(2) + (p.q[1] - t[1]).powi(2);
                    assert!(
                        d2.sqrt() < ID_MATCH_PX,
                        "{refinement:?}: id {} at {:?} truth {t:?} tol={ID_MATCH_PX}",
                        p.id,
                        p.q
                    );
                    ss += 0.5 * d2;
                    n += 1;
                }
            }
        }
        let ms = 1e3 * t0.elapsed().as_secs_f64() / (reps * views.len()) as f64;
        eprintln!(
            "{refinement:?}: {ms:.2} ms/image, rms {:.4} px",
            (ss / n as f64).sqrt()
        );
    }
}
