//! Rendered chessboard corners sit where the true lens projects them: a saddle-point fit on the
//! rendered (blurred, vignetted, 8-bit) image lands within 0.02 px of the projected truth, for a
//! pinhole and for a distorted (OPENCV8) lens; and renders are reproducible from the seed.

use parallax_calib::{Lens, LensModelKind, Target};
use parallax_core::{ImageF32, ImageU8, Rt};
use parallax_sim::dance::{project_points, DanceCamera};
use parallax_sim::render::imaging::gaussian_blur;
use parallax_sim::render::{BoardLook, BoardRenderer, BoardWarp, Imaging, RayMap};
use parallax_sim::session::{SimSession, SimSessionOptions};

/// The brief's bar for rendered corner positions.
const CORNER_TOL_PX: f64 = 0.02;
/// Fit window half-width (px) and Gaussian weight σ (px) of the saddle fit: the blurred corner
/// is close to quadratic within ~1.5 blur widths; the weight keeps the fit symmetric about the
/// current estimate so odd-order terms cancel.
const FIT_RADIUS: i64 = 3;
const FIT_SIGMA_PX: f64 = 2.0;
/// Saddle iterations stop when the update is below this (px).
const FIT_CONVERGED_PX: f64 = 1e-5;
/// Corners closer than this to the image border are not fitted (window must fit).
const BORDER_PX: f64 = 8.0;

/// Solves a dense n×n system by Gaussian elimination with partial pivoting.
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Option<Vec<f64>> {
    let n = b.len();
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-12 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        let pivot = a[c].clone();
        for r in c + 1..n {
            let f = a[r][c] / pivot[c];
            for (x, p) in a[r].iter_mut().zip(&pivot).skip(c) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let s: f64 = (r + 1..n).map(|k| a[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    Some(x)
}

/// Monomials dx^i dy^j with i + j ≤ 4 (15 terms): the blurred X-junction is even about the
/// corner, so its quartic terms are what biases a plain quadratic fit whose window centre is
/// off the corner; fitting them (and the odd cubic terms the offset creates) removes that bias.
const ORDER: usize = 4;
fn monomials(dx: f64, dy: f64) -> Vec<f64> {
    let mut f = Vec::with_capacity(15);
    for d in 0..=ORDER {
        for j in 0..=d {
            f.push(dx.powi((d - j) as i32) * dy.powi(j as i32));
        }
    }
    f
}

/// Gradient and Hessian of the fitted polynomial at (x, y).
fn grad_hess(c: &[f64], x: f64, y: f64) -> ([f64; 2], [[f64; 2]; 2]) {
    let (mut g, mut h) = ([0.0; 2], [[0.0; 2]; 2]);
    let mut k = 0;
    for d in 0..=ORDER {
        for j in 0..=d {
            let i = d - j;
            let (fi, fj) = (i as f64, j as f64);
            let p = |e: i32, v: f64| if e < 0 { 0.0 } else { v.powi(e) };
            g[0] += c[k] * fi * p(i as i32 - 1, x) * p(j as i32, y);
            g[1] += c[k] * fj * p(i as i32, x) * p(j as i32 - 1, y);
            h[0][0] += c[k] * fi * (fi - 1.0) * p(i as i32 - 2, x) * p(j as i32, y);
            h[1][1] += c[k] * fj * (fj - 1.0) * p(i as i32, x) * p(j as i32 - 2, y);
            h[0][1] += c[k] * fi * fj * p(i as i32 - 1, x) * p(j as i32 - 1, y);
            k += 1;
        }
    }
    h[1][0] = h[0][1];
    (g, h)
}

/// Saddle point of a Gaussian-weighted quartic fit to `img` around `start` (the test's
/// independent corner locator), iterated with the window recentred on the estimate.
fn saddle(img: &ImageF32, start: [f64; 2]) -> Option<[f64; 2]> {
    let mut est = start;
    for _ in 0..20 {
        let (cx, cy) = (est[0].round() as i64, est[1].round() as i64);
        let nt = monomials(0.0, 0.0).len();
        let mut ata = vec![vec![0.0; nt]; nt];
        let mut atb = vec![0.0; nt];
        for y in cy - FIT_RADIUS..=cy + FIT_RADIUS {
            for x in cx - FIT_RADIUS..=cx + FIT_RADIUS {
                if x < 0 || y < 0 || x >= img.width as i64 || y >= img.height as i64 {
                    return None;
                }
                let (dx, dy) = (x as f64 - est[0], y as f64 - est[1]);
                let w = (-(dx * dx + dy * dy) / (2.0 * FIT_SIGMA_PX * FIT_SIGMA_PX)).exp();
                let f = monomials(dx, dy);
                let v = img.get(x as u32, y as u32, 0) as f64;
                for i in 0..nt {
                    for j in 0..nt {
                        ata[i][j] += w * f[i] * f[j];
                    }
                    atb[i] += w * f[i] * v;
                }
            }
        }
        let c = solve(ata, atb)?;
        // Newton on ∇ = 0 from the window centre.
        let mut s = [0.0f64; 2];
        for _ in 0..10 {
            let (g, h) = grad_hess(&c, s[0], s[1]);
            let det = h[0][0] * h[1][1] - h[0][1] * h[1][0];
            if !(det < 0.0) {
                return None; // not a saddle
            }
            let dx = (-g[0] * h[1][1] + g[1] * h[0][1]) / det;
            let dy = (-g[1] * h[0][0] + g[0] * h[1][0]) / det;
            s = [s[0] + dx, s[1] + dy];
        }
        est = [est[0] + s[0], est[1] + s[1]];
        if s[0].hypot(s[1]) < FIT_CONVERGED_PX {
            return Some(est);
        }
    }
    Some(est)
}

/// The fit's own pre-smoothing σ (px): a symmetric kernel keeps the X-junction point-symmetric
/// (so the saddle does not move) and makes it close to quadratic over the fit window.
const PRE_BLUR_PX: f64 = 4.0;

/// Flat-field correction (divide by the known exposure × vignetting gain) then the fit's
/// smoothing. Without the correction the smooth gain g moves the saddle of the smoothed image by
/// ≈ I·∇g / H, which the wide smoothing (small Hessian H) inflates to a few hundredths of a pixel.
fn smoothed(img: &ImageU8, imaging: &Imaging) -> ImageF32 {
    let mut f = img.to_f32();
    for y in 0..f.height {
        for x in 0..f.width {
            let g = imaging.vignette(x as f64, y as f64, f.width, f.height);
            let v = f.get(x, y, 0) / g;
            f.set(x, y, 0, v);
        }
    }
    gaussian_blur(&mut f, PRE_BLUR_PX);
    f
}

fn check_corners(lens: Lens, name: &str, poses: &[Rt]) {
    let (w, h) = (480, 360);
    let rays = RayMap::new(&lens, w, h, false);
    let target = board_target();
    let board = BoardRenderer::new(target, BoardWarp::default(), BoardLook::default());
    let imaging = Imaging {
        exposure_gain: 1.0,
        vignetting: 0.3,
        blur_sigma_px: 0.8,
        read_noise: 0.0,
        shot_noise: 0.0,
    };
    let cam = DanceCamera {
        lens: &lens,
        width: w,
        height: h,
        cam_from_rig: Rt::IDENTITY,
    };
    let (mut worst, mut n, mut sum2) = (0.0f64, 0usize, 0.0);
    for pose in poses {
        let mut radiance = board.render_radiance(&rays, pose, &imaging, false);
        let img = imaging.develop(&mut radiance, 0, 0);
        let img = smoothed(&img, &imaging);
        for q in project_points(&board, &cam, pose).into_iter().flatten() {
            if q[0] < BORDER_PX
                || q[1] < BORDER_PX
                || q[0] > w as f64 - 1.0 - BORDER_PX
                || q[1] > h as f64 - 1.0 - BORDER_PX
            {
                continue;
            }
            let start = [q[0].round(), q[1].round()];
            let s = saddle(&img, start).unwrap_or_else(|| panic!("{name}: no saddle near {q:?}"));
            let d = (s[0] - q[0]).hypot(s[1] - q[1]);
            worst = worst.max(d);
            sum2 += d * d;
            n += 1;
            if d > CORNER_TOL_PX {
                eprintln!("{name}: pose {pose:?}: corner fit={s:?} truth={q:?} |d|={d:.4} tol={CORNER_TOL_PX}");
            }
        }
    }
    assert!(n >= 40, "{name}: only {n} corners fitted");
    assert!(
        worst <= CORNER_TOL_PX,
        "{name}: worst {worst} tol {CORNER_TOL_PX}"
    );
    eprintln!(
        "{name}: {n} corners, rms {:.4} px, worst {worst:.4} px (tol {CORNER_TOL_PX})",
        (sum2 / n as f64).sqrt()
    );
}

fn board_target() -> Target {
    Target::Chessboard {
        rows: 5,
        cols: 7,
        square_m: 0.04,
    }
}

/// A pose with rotation `r` whose board centre sits `dist_m` in front of the camera, offset
/// `(ox, oy)` metres.
fn pose(r: [f64; 3], ox: f64, oy: f64, dist_m: f64) -> Rt {
    let rot = Rt { r, t: [0.0; 3] };
    let c = rot.transform(glam::DVec3::new(0.12, 0.08, 0.0));
    Rt {
        r,
        t: [ox - c.x, oy - c.y, dist_m - c.z],
    }
}

/// Tilted, rolled and off-centre poses (squares ≳ 30 px so the fit's smoothing does not reach
/// the neighbouring edges).
fn test_poses(dist_m: f64) -> Vec<Rt> {
    vec![
        pose([0.35, -0.25, 0.12], 0.01, 0.0, dist_m),
        pose([-0.5, 0.3, -0.4], -0.02, 0.01, dist_m),
        pose([0.05, 0.6, 0.3], 0.02, -0.01, dist_m),
        pose([0.0, 0.0, 0.7], 0.0, 0.0, dist_m),
    ]
}

#[test]
fn pinhole_corners_at_projected_truth() {
    let lens = Lens::new(LensModelKind::Pinhole, vec![465.0, 466.0, 240.3, 179.6]).unwrap();
    check_corners(lens, "PINHOLE", &test_poses(0.45));
}

#[test]
fn distorted_corners_at_projected_truth() {
    // The bench's array lens scaled to 320 px: ~9 % barrel at the corner.
    let s = 480.0 / 2048.0;
    let lens = Lens::new(
        LensModelKind::OpenCv8,
        vec![
            1450.0 * s,
            1450.0 * s,
            1024.0 * s,
            768.0 * s,
            -0.12,
            0.05,
            2e-4,
            -1e-4,
            -0.005,
            0.02,
            0.004,
            0.0005,
        ],
    )
    .unwrap();
    check_corners(lens, "OPENCV8", &test_poses(0.3));
}

fn small_session(seed: u64) -> SimSession {
    let lens = Lens::new(LensModelKind::Pinhole, vec![150.0, 150.0, 79.5, 59.5]).unwrap();
    let mut o = SimSessionOptions::mono(lens, 160, 120);
    o.target = Target::Chessboard {
        rows: 4,
        cols: 5,
        square_m: 0.04,
    };
    o.dance.n_poses = 3;
    o.seed = seed;
    SimSession::new(o).unwrap()
}

#[test]
fn same_seed_same_bytes_different_seed_different_noise() {
    let a = small_session(7);
    let b = small_session(7);
    let rays = a.ray_map(0);
    let ia = a.render(0, 1, &rays);
    let ib = b.render(0, 1, &rays);
    assert_eq!(ia.data, ib.data, "same seed must give the same image bytes");
    let ja = serde_json::to_string(&a.dataset_file()).unwrap();
    let jb = serde_json::to_string(&b.dataset_file()).unwrap();
    assert_eq!(ja, jb, "same seed must give the same observations");

    // Same poses, different image noise: change only the seed used for noise by re-rendering
    // the same pose with another session seed's image stream.
    let mut c = small_session(7);
    c.options.seed = 8;
    let ic = c.render(0, 1, &rays);
    let n_diff = ia.data.iter().zip(&ic.data).filter(|(x, y)| x != y).count();
    assert!(
        n_diff > ia.data.len() / 4,
        "a different seed must give different noise: only {n_diff} of {} pixels differ",
        ia.data.len()
    );
    // With noise off the images are identical (the difference above is noise only).
    c.options.imaging.read_noise = 0.0;
    c.options.imaging.shot_noise = 0.0;
    let mut d = small_session(7);
    d.options.imaging.read_noise = 0.0;
    d.options.imaging.shot_noise = 0.0;
    assert_eq!(c.render(0, 1, &rays).data, d.render(0, 1, &rays).data);
}
