//! X-junction (saddle point) candidates and their sub-pixel refinement.
//!
//! Response: −det(Hessian) of the smoothed image, which is positive at saddles, zero along
//! straight edges and negative on blobs. Candidates must pass a ring test: on a circle around
//! the point the intensity changes between dark and light exactly four times; the four
//! crossings give the two edge directions, which the grid growth follows.
//!
//! Refinement: a chessboard corner is point-symmetric, I(c + d) = I(c − d), whatever the blur
//! and the angle between the edges. A quadratic fitted on a window centred on c therefore has
//! zero linear terms exactly at the true corner; iterating "fit, move to the stationary point,
//! resample around it" converges there.

use super::GrayImage;

/// Samples on the ring test's circle: 32 resolves the edge angles to ~5° on small squares.
const RING_SAMPLES: usize = 32;
/// Fraction of opposite ring samples that must share their colour: the crossings are
/// ±1 sample off under blur and foreshortening, so up to 4 of 16 pairs may disagree.
const MIN_SYMMETRY_FRAC: f64 = 0.75;
/// A colour arc shorter than this many ring samples is noise, not a square.
const MIN_ARC_SAMPLES: usize = 2;

/// A saddle candidate.
#[derive(Clone, Copy, Debug)]
pub struct Candidate {
    /// Pixel position.
    pub q: [f64; 2],
    /// Saddle strength (−det H of the smoothed image).
    pub response: f32,
    /// The two edge directions through the point, radians in [0, π).
    pub edges: [f64; 2],
}

/// −det(Hessian) at every pixel of `s` (a smoothed image), 0 on the one-pixel border, into
/// `r` (resized; a caller's buffer kept between images saves the page faults of a fresh one).
pub fn saddle_response_into(s: &GrayImage, r: &mut Vec<f32>) {
    let (w, h) = (s.width as usize, s.height as usize);
    r.clear();
    r.resize(w * h, 0.0);
    let d = &s.data;
    for y in 1..h.saturating_sub(1) {
        for x in 1..w - 1 {
            let i = y * w + x;
            let ixx = d[i - 1] - 2.0 * d[i] + d[i + 1];
            let iyy = d[i - w] - 2.0 * d[i] + d[i + w];
            let ixy = 0.25 * (d[i + w + 1] - d[i + w - 1] - d[i - w + 1] + d[i - w - 1]);
            r[i] = ixy * ixy - ixx * iyy;
        }
    }
}

/// Local maxima of `resp` above `threshold` within a (2·radius+1)² window.
pub fn local_maxima(resp: &[f32], w: usize, h: usize, radius: usize, threshold: f32) -> Vec<usize> {
    let mut out = Vec::new();
    for y in radius..h.saturating_sub(radius) {
        'px: for x in radius..w - radius {
            let v = resp[y * w + x];
            if v <= threshold {
                continue;
            }
            // Most pixels above the threshold sit on a response ridge: the 3x3 test rejects
            // them before the full window is read.
            for yy in y - 1..=y + 1 {
                for xx in x - 1..=x + 1 {
                    let u = resp[yy * w + xx];
                    if u > v || (u == v && (yy * w + xx) < y * w + x) {
                        continue 'px;
                    }
                }
            }
            for yy in y - radius..=y + radius {
                for xx in x - radius..=x + radius {
                    let u = resp[yy * w + xx];
                    // Ties resolve to the first pixel in raster order.
                    if u > v || (u == v && (yy * w + xx) < y * w + x) {
                        continue 'px;
                    }
                }
            }
            out.push(y * w + x);
        }
    }
    out
}

/// The ring test at `q` with radius `r`: `Some((edge angles, contrast))` when the ring sees
/// exactly four dark/light changes with arcs of at least `MIN_ARC_SAMPLES`.
pub fn ring_test(s: &GrayImage, q: [f64; 2], r: f64) -> Option<([f64; 2], f32)> {
    let mut v = [0.0f32; RING_SAMPLES];
    let mut lo = f32::INFINITY;
    let mut hi = f32::NEG_INFINITY;
    for (vk, dir) in v.iter_mut().zip(ring_directions()) {
        *vk = s.sample(q[0] + r * dir[0], q[1] + r * dir[1]);
        lo = lo.min(*vk);
        hi = hi.max(*vk);
    }
    let mid = 0.5 * (lo + hi);
    let sign: Vec<bool> = v.iter().map(|&x| x > mid).collect();
    let mut changes = Vec::new();
    for k in 0..RING_SAMPLES {
        let k1 = (k + 1) % RING_SAMPLES;
        if sign[k] != sign[k1] {
            // Sub-sample crossing angle by linear interpolation.
            let t = ((mid - v[k]) / (v[k1] - v[k])) as f64;
            changes
                .push((k as f64 + t.clamp(0.0, 1.0)) * std::f64::consts::TAU / RING_SAMPLES as f64);
        }
    }
    if changes.len() != 4 {
        return None;
    }
    // An X-junction is point-symmetric (affine maps keep that): opposite ring samples share
    // their colour. T- and L-junctions at a board's border pass the four-change test but
    // not this one.
    let half = RING_SAMPLES / 2;
    let symmetric = (0..half).filter(|&k| sign[k] == sign[k + half]).count();
    if (symmetric as f64) < MIN_SYMMETRY_FRAC * half as f64 {
        return None;
    }
    let step = std::f64::consts::TAU / RING_SAMPLES as f64;
    for k in 0..4 {
        let mut arc = changes[(k + 1) % 4] - changes[k];
        if arc < 0.0 {
            arc += std::f64::consts::TAU;
        }
        if arc < MIN_ARC_SAMPLES as f64 * step {
            return None;
        }
    }
    // Opposite crossings lie on one edge line: average their directions (mod π).
    let line = |a: f64, b: f64| {
        let (a, b) = (
            a.rem_euclid(std::f64::consts::PI),
            b.rem_euclid(std::f64::consts::PI),
        );
        let (ca, sa) = (
            (2.0 * a).cos() + (2.0 * b).cos(),
            (2.0 * a).sin() + (2.0 * b).sin(),
        );
        (0.5 * sa.atan2(ca)).rem_euclid(std::f64::consts::PI)
    };
    Some((
        [line(changes[0], changes[2]), line(changes[1], changes[3])],
        hi - lo,
    ))
}

/// Unit vectors of the ring samples (computed once: the ring test runs on every candidate).
fn ring_directions() -> &'static [[f64; 2]; RING_SAMPLES] {
    static DIRS: std::sync::OnceLock<[[f64; 2]; RING_SAMPLES]> = std::sync::OnceLock::new();
    DIRS.get_or_init(|| {
        std::array::from_fn(|k| {
            let a = k as f64 * std::f64::consts::TAU / RING_SAMPLES as f64;
            [a.cos(), a.sin()]
        })
    })
}

/// A fixed sampling pattern for the iterated quadratic fit: offsets, and the 6×N matrix
/// (AᵀWA)⁻¹AᵀW mapping samples to [a, b, c, d, e, f] of a + bx + cy + dx² + exy + fy².
pub struct SaddleFit {
    offsets: Vec<[f64; 2]>,
    solve: Vec<[f64; 6]>,
}

/// Refinement stops when the step falls below this (px): far below the noise floor.
const REFINE_CONVERGED_PX: f64 = 1e-4;
/// A refinement that drifts further than this fraction of the window radius from its start
/// has locked onto something else.
pub(crate) const REFINE_MAX_DRIFT_FRAC: f64 = 0.75;
/// Iterations of fit-and-resample; convergence is geometric, usually < 6.
const REFINE_MAX_ITERS: usize = 20;

impl SaddleFit {
    /// A window of radius `r` px (integer offsets) with Gaussian
    /// weights of σ = r/2 so the fit is dominated by the saddle's core.
    pub fn new(r: f64) -> Self {
        let n = r.ceil() as i32;
        let sigma = (0.5 * r).max(0.5);
        let mut offsets = Vec::new();
        let mut weights = Vec::new();
        for y in -n..=n {
            for x in -n..=n {
                let d2 = (x * x + y * y) as f64;
                if d2 <= r * r + 1e-9 {
                    offsets.push([x as f64, y as f64]);
                    weights.push((-d2 / (2.0 * sigma * sigma)).exp());
                }
            }
        }
        let basis = |o: [f64; 2]| [1.0, o[0], o[1], o[0] * o[0], o[0] * o[1], o[1] * o[1]];
        let mut ata = [[0.0f64; 6]; 6];
        for (o, &wt) in offsets.iter().zip(&weights) {
            let b = basis(*o);
            for i in 0..6 {
                for j in 0..6 {
                    ata[i][j] += wt * b[i] * b[j];
                }
            }
        }
        let inv = invert6(ata).unwrap_or([[0.0; 6]; 6]);
        let solve = offsets
            .iter()
            .zip(&weights)
            .map(|(o, &wt)| {
                let b = basis(*o);
                let mut col = [0.0; 6];
                for (i, c) in col.iter_mut().enumerate() {
                    *c = wt * (0..6).map(|j| inv[i][j] * b[j]).sum::<f64>();
                }
                col
            })
            .collect();
        SaddleFit { offsets, solve }
    }

    /// One fit on the integer-offset window around pixel (x, y) (no interpolation: the
    /// candidate search runs this on every response maximum): the stationary point of the
    /// quadratic, `None` when it is not a saddle or lies more than a pixel away.
    pub fn step_at_pixel(&self, s: &GrayImage, x: usize, y: usize) -> Option<[f64; 2]> {
        let (w, h) = (s.width as isize, s.height as isize);
        let mut c = [0.0f64; 6];
        for (o, col) in self.offsets.iter().zip(&self.solve) {
            let xx = (x as isize + o[0] as isize).clamp(0, w - 1) as usize;
            let yy = (y as isize + o[1] as isize).clamp(0, h - 1) as usize;
            let v = s.data[yy * w as usize + xx] as f64;
            for k in 0..6 {
                c[k] += col[k] * v;
            }
        }
        let (b, cc, d, e, f) = (c[1], c[2], c[3], c[4], c[5]);
        let det = 4.0 * d * f - e * e;
        if !(det < 0.0) {
            return None;
        }
        let dx = (-b * 2.0 * f + cc * e) / det;
        let dy = (-cc * 2.0 * d + b * e) / det;
        (dx.abs() <= 1.0 && dy.abs() <= 1.0).then_some([x as f64 + dx, y as f64 + dy])
    }

    /// Refines a saddle near `q0` in `s`. `None` when the fit is not a saddle, leaves the
    /// image, or drifts away.
    pub fn refine(&self, s: &GrayImage, q0: [f64; 2], radius: f64) -> Option<[f64; 2]> {
        let mut q = q0;
        let margin = radius.ceil() + 1.0;
        for _ in 0..REFINE_MAX_ITERS {
            if !s.inside(q[0], q[1], margin) {
                return None;
            }
            let mut c = [0.0f64; 6];
            for (o, col) in self.offsets.iter().zip(&self.solve) {
                let v = s.sample_cubic(q[0] + o[0], q[1] + o[1]) as f64;
                for k in 0..6 {
                    c[k] += col[k] * v;
                }
            }
            let (b, cc, d, e, f) = (c[1], c[2], c[3], c[4], c[5]);
            // Stationary point of the quadratic: [2d e; e 2f] x = −[b; c].
            let det = 4.0 * d * f - e * e;
            if !(det < 0.0) {
                return None;
            }
            let dx = (-b * 2.0 * f + cc * e) / det;
            let dy = (-cc * 2.0 * d + b * e) / det;
            // Damp steps larger than half the window: far from the centre the fit is poor.
            let len = (dx * dx + dy * dy).sqrt();
            let scale = if len > 0.5 * radius {
                0.5 * radius / len
            } else {
                1.0
            };
            q = [q[0] + dx * scale, q[1] + dy * scale];
            let drift = ((q[0] - q0[0]).powi(2) + (q[1] - q0[1]).powi(2)).sqrt();
            if drift > REFINE_MAX_DRIFT_FRAC * radius.max(2.0) {
                return None;
            }
            if len < REFINE_CONVERGED_PX {
                return Some(q);
            }
        }
        Some(q)
    }
}

/// Gauss–Jordan inverse of a 6×6 matrix; `None` if singular.
fn invert6(mut a: [[f64; 6]; 6]) -> Option<[[f64; 6]; 6]> {
    let mut inv = [[0.0; 6]; 6];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..6 {
        let piv = (col..6).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        inv.swap(col, piv);
        let p = a[col][col];
        for j in 0..6 {
            a[col][j] /= p;
            inv[col][j] /= p;
        }
        for i in 0..6 {
            if i != col {
                let f = a[i][col];
                if f != 0.0 {
                    for j in 0..6 {
                        a[i][j] -= f * a[col][j];
                        inv[i][j] -= f * inv[col][j];
                    }
                }
            }
        }
    }
    Some(inv)
}

/// Gradient-orthogonality refinement (the principle of OpenCV's `cornerSubPix`): at the true
/// corner c every edge pixel's gradient g is perpendicular to (p − c), so c solves
/// Σ w g gᵀ (p − c) = 0 over a window around c. Samples are pixel centres (no interpolation),
/// and a smooth illumination gradient adds the same vector to every g, which only pulls c
/// towards the window's centre, where it already is; the quadratic saddle fit, in contrast,
/// shifts by H⁻¹·∇illumination, alternating with corner polarity. `grad` holds the smoothed
/// image's central-difference gradients `(gx, gy)` per pixel.
pub fn refine_gradient(
    grad: &[[f32; 2]],
    w: usize,
    h: usize,
    q0: [f64; 2],
    radius: f64,
) -> Option<[f64; 2]> {
    let mut q = q0;
    let n = radius.ceil() as isize + 1;
    let sigma = (0.5 * radius).max(0.5);
    for _ in 0..REFINE_MAX_ITERS {
        let (cx, cy) = (q[0].round() as isize, q[1].round() as isize);
        if cx - n < 1 || cy - n < 1 || cx + n >= w as isize - 1 || cy + n >= h as isize - 1 {
            return None;
        }
        let (mut a00, mut a01, mut a11, mut b0, mut b1) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
        for y in cy - n..=cy + n {
            for x in cx - n..=cx + n {
                let (dx, dy) = (x as f64 - q[0], y as f64 - q[1]);
                let d2 = dx * dx + dy * dy;
                if d2 > radius * radius {
                    continue;
                }
                let wt = (-d2 / (2.0 * sigma * sigma)).exp();
                let g = grad[y as usize * w + x as usize];
                let (gx, gy) = (g[0] as f64, g[1] as f64);
                let (gxx, gxy, gyy) = (wt * gx * gx, wt * gx * gy, wt * gy * gy);
                a00 += gxx;
                a01 += gxy;
                a11 += gyy;
                b0 += gxx * x as f64 + gxy * y as f64;
                b1 += gxy * x as f64 + gyy * y as f64;
            }
        }
        let det = a00 * a11 - a01 * a01;
        // Both edge directions must be present: a lone edge leaves the system singular.
        if !(det > MIN_STRUCTURE_RATIO * (a00 + a11).powi(2)) {
            return None;
        }
        let nq = [(a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det];
        let step = (nq[0] - q[0]).hypot(nq[1] - q[1]);
        q = nq;
        if (q[0] - q0[0]).hypot(q[1] - q0[1]) > REFINE_MAX_DRIFT_FRAC * radius.max(2.0) {
            return None;
        }
        if step < REFINE_CONVERGED_PX {
            break;
        }
    }
    Some(q)
}

/// det/trace² of the gradient structure tensor below which the window holds one edge only
/// (an X-junction with edges ≥ 20° apart gives > 0.02).
const MIN_STRUCTURE_RATIO: f64 = 0.01;

/// Central-difference gradients of `s` (zero on the border).
pub fn gradients(s: &GrayImage) -> Vec<[f32; 2]> {
    let (w, h) = (s.width as usize, s.height as usize);
    let mut g = vec![[0.0f32; 2]; w * h];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w - 1 {
            let i = y * w + x;
            g[i] = [
                0.5 * (s.data[i + 1] - s.data[i - 1]),
                0.5 * (s.data[i + w] - s.data[i - w]),
            ];
        }
    }
    g
}

/// Point-symmetry refinement: a chessboard corner c satisfies I(c + d) = I(c − d) for every
/// offset d, whatever the blur and the angle between the edges (an affine view keeps this).
/// Gauss–Newton on c and an illumination gradient g minimises
/// Σ w(d) [I(c+d) − I(c−d) − 2 g·d]² over a disc of `radius`: a linear shading is odd in d
/// and goes into g instead of biasing c (the quadratic saddle fit shifts by H⁻¹·∇shading,
/// alternating with corner polarity, ~0.5 px on real boards), and the window is symmetric
/// about c by construction (gradient-orthogonality, as in cornerSubPix, is not: it is biased
/// by strong foreshortening).
pub struct SymmetryFit {
    /// Half the disc on the half-pixel lattice: one offset `(i, j)` (in half pixels) of
    /// each ±d pair, with its weight.
    pairs: Vec<([i32; 2], f64)>,
    radius: f64,
    /// Lattice half-extent in half pixels: the disc plus one sample for the derivatives.
    half: i32,
}

impl SymmetryFit {
    pub fn new(radius: f64) -> Self {
        let n = radius.ceil() as i32;
        let sigma = (0.5 * radius).max(0.5);
        let mut pairs = Vec::new();
        // Half-pixel lattice: twice the samples of integer offsets, still cheap.
        for y in 0..=2 * n {
            for x in -2 * n..=2 * n {
                let (dx, dy) = (0.5 * x as f64, 0.5 * y as f64);
                if y == 0 && x <= 0 {
                    continue;
                }
                let d2 = dx * dx + dy * dy;
                if d2 <= radius * radius {
                    pairs.push(([x, y], (-d2 / (2.0 * sigma * sigma)).exp()));
                }
            }
        }
        SymmetryFit {
            pairs,
            radius,
            half: 2 * n + 1,
        }
    }

    /// Refines near `q0` in the smoothed image `s`. `None` when the fit is degenerate,
    /// leaves the image or drifts away.
    ///
    /// Each iteration resamples `s` (Catmull-Rom, as [`GrayImage::sample_cubic`]) on the
    /// half-pixel lattice around c, separably: every lattice point shares one of two
    /// fractional phases per axis, so this costs a few multiply-adds per sample instead of a
    /// 16-tap interpolation with its own weights. The Jacobian uses central differences on
    /// that lattice; it steers Gauss–Newton only, the fixed point is set by the residual.
    #[allow(clippy::needless_range_loop)] // index loops mirror the normal equations
    pub fn refine(&self, s: &GrayImage, q0: [f64; 2]) -> Option<[f64; 2]> {
        let (mut c, mut g) = (q0, [0.0f64; 2]);
        let margin = self.radius.ceil() + 3.0;
        let m = self.half;
        let side = (2 * m + 1) as usize;
        let mut lattice = vec![0.0f32; side * side];
        let mut rows = Vec::new();
        for _ in 0..REFINE_MAX_ITERS {
            if !s.inside(c[0], c[1], margin) {
                return None;
            }
            resample_half_pixel(s, c, m, &mut rows, &mut lattice);
            let at = |i: i32, j: i32| lattice[((j + m) as usize) * side + (i + m) as usize] as f64;
            let mut a = [[0.0f64; 4]; 4];
            let mut b = [0.0f64; 4];
            for &([i, j], w) in &self.pairs {
                let d = [0.5 * i as f64, 0.5 * j as f64];
                let r = at(i, j) - at(-i, -j) - 2.0 * (g[0] * d[0] + g[1] * d[1]);
                // d/dc of I(c+d) − I(c−d); lattice spacing ½ px, so the central difference
                // over two neighbours is already per pixel.
                let jx = (at(i + 1, j) - at(i - 1, j)) - (at(1 - i, -j) - at(-1 - i, -j));
                let jy = (at(i, j + 1) - at(i, j - 1)) - (at(-i, 1 - j) - at(-i, -1 - j));
                let jac = [jx, jy, -2.0 * d[0], -2.0 * d[1]];
                for k in 0..4 {
                    b[k] -= w * jac[k] * r;
                    for l in k..4 {
                        a[k][l] += w * jac[k] * jac[l];
                    }
                }
            }
            for k in 0..4 {
                for l in 0..k {
                    a[k][l] = a[l][k];
                }
            }
            let delta = solve4(a, b)?;
            let len = delta[0].hypot(delta[1]);
            let scale = if len > 0.5 * self.radius {
                0.5 * self.radius / len
            } else {
                1.0
            };
            c = [c[0] + scale * delta[0], c[1] + scale * delta[1]];
            g = [g[0] + scale * delta[2], g[1] + scale * delta[3]];
            if (c[0] - q0[0]).hypot(c[1] - q0[1]) > REFINE_MAX_DRIFT_FRAC * self.radius.max(2.0) {
                return None;
            }
            if len < REFINE_CONVERGED_PX {
                break;
            }
        }
        Some(c)
    }
}

/// Catmull-Rom weights of the four taps around a sample at fraction `t` past its floor.
#[inline]
fn cubic_weights(t: f32) -> [f32; 4] {
    let (t2, t3) = (t * t, t * t * t);
    [
        -0.5 * t3 + t2 - 0.5 * t,
        1.5 * t3 - 2.5 * t2 + 1.0,
        -1.5 * t3 + 2.0 * t2 + 0.5 * t,
        0.5 * t3 - 0.5 * t2,
    ]
}

/// `out[(j + m)·(2m+1) + i + m] = s.sample_cubic(c + (i/2, j/2))` for |i|, |j| ≤ m, computed
/// separably (rows first into `rows`, then columns). Taps are clamped to the image.
fn resample_half_pixel(s: &GrayImage, c: [f64; 2], m: i32, rows: &mut Vec<f32>, out: &mut [f32]) {
    let (w, h) = (s.width as isize, s.height as isize);
    let side = (2 * m + 1) as usize;
    // Per lattice column: first tap and weights (two phases, but computing per column is
    // as cheap as looking them up).
    let taps = |c0: f64, i: i32| {
        let x = c0 + 0.5 * i as f64;
        let f = x.floor();
        (f as isize - 1, cubic_weights((x - f) as f32))
    };
    let xs: Vec<(isize, [f32; 4])> = (-m..=m).map(|i| taps(c[0], i)).collect();
    let ys: Vec<(isize, [f32; 4])> = (-m..=m).map(|j| taps(c[1], j)).collect();
    let y_lo = ys[0].0;
    let y_hi = ys[side - 1].0 + 3;
    let nrows = (y_hi - y_lo + 1) as usize;
    rows.clear();
    rows.resize(nrows * side, 0.0);
    for (r, yy) in (y_lo..=y_hi).enumerate() {
        let src = &s.data[yy.clamp(0, h - 1) as usize * w as usize..][..w as usize];
        let dst = &mut rows[r * side..(r + 1) * side];
        for (d, &(x0, wx)) in dst.iter_mut().zip(&xs) {
            let mut acc = 0.0;
            if x0 >= 0 && x0 + 3 < w {
                let px = &src[x0 as usize..x0 as usize + 4];
                for t in 0..4 {
                    acc += wx[t] * px[t];
                }
            } else {
                for (t, wt) in wx.iter().enumerate() {
                    acc += wt * src[(x0 + t as isize).clamp(0, w - 1) as usize];
                }
            }
            *d = acc;
        }
    }
    for (j, &(y0, wy)) in ys.iter().enumerate() {
        let base = (y0 - y_lo) as usize;
        let dst = &mut out[j * side..(j + 1) * side];
        dst.iter_mut().for_each(|d| *d = 0.0);
        for (t, &wt) in wy.iter().enumerate() {
            let src = &rows[(base + t) * side..(base + t + 1) * side];
            for (d, &v) in dst.iter_mut().zip(src) {
                *d += wt * v;
            }
        }
    }
}

/// Solves a 4×4 system by Gaussian elimination with partial pivoting.
#[allow(clippy::needless_range_loop)] // index loops mirror the maths
fn solve4(mut a: [[f64; 4]; 4], mut b: [f64; 4]) -> Option<[f64; 4]> {
    for col in 0..4 {
        let piv = (col..4).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if !(a[piv][col].abs() > 1e-15) {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for i in col + 1..4 {
            let f = a[i][col] / a[col][col];
            for j in col..4 {
                a[i][j] -= f * a[col][j];
            }
            b[i] -= f * b[col];
        }
    }
    let mut x = [0.0; 4];
    for i in (0..4).rev() {
        let s: f64 = (i + 1..4).map(|j| a[i][j] * x[j]).sum();
        x[i] = (b[i] - s) / a[i][i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An ideal blurred X-junction (4x4 supersampled, so edges are quantised to ~1/8 px) is
    /// refined to the goal by every refiner.
    const IDEAL_TOL_PX: f64 = 0.03;
    /// Gradient orthogonality is biased where the edges meet at 65° (measured 0.038 px).
    const GRADIENT_TOL_PX: f64 = 0.06;

    #[test]
    fn refines_a_skewed_blurred_x_junction() {
        // Edges at 10° and 75° through (20.3, 19.6), 4x supersampled then blurred.
        let (cx, cy) = (20.3, 19.6);
        let (a1, a2) = (10f64.to_radians(), 75f64.to_radians());
        let mut img = GrayImage::new(40, 40);
        let ss = 4;
        for y in 0..40 {
            for x in 0..40 {
                let mut acc = 0.0;
                for sy in 0..ss {
                    for sx in 0..ss {
                        let px = x as f64 + (sx as f64 + 0.5) / ss as f64 - 0.5 - cx;
                        let py = y as f64 + (sy as f64 + 0.5) / ss as f64 - 0.5 - cy;
                        let s1 = px * a1.sin() - py * a1.cos();
                        let s2 = px * a2.sin() - py * a2.cos();
                        acc += if (s1 > 0.0) == (s2 > 0.0) { 1.0 } else { 0.0 };
                    }
                }
                img.data[y * 40 + x] = acc / (ss * ss) as f32;
            }
        }
        let s = img.gaussian(1.0);
        let fit = SaddleFit::new(4.0);
        let q = fit.refine(&s, [21.0, 19.0], 4.0).unwrap();
        let qs = SymmetryFit::new(4.0).refine(&s, [21.0, 19.0]).unwrap();
        // The separable half-pixel resampling is the bicubic sample.
        let mut rows = Vec::new();
        let mut lat = vec![0.0f32; 9 * 9];
        resample_half_pixel(&s, [20.3, 19.6], 4, &mut rows, &mut lat);
        for j in -4..=4 {
            for i in -4..=4 {
                let want = s.sample_cubic(20.3 + 0.5 * i as f64, 19.6 + 0.5 * j as f64);
                let got = lat[((j + 4) * 9 + i + 4) as usize];
                assert!(
                    (got - want).abs() < 1e-5,
                    "({i},{j}): lattice={got} cubic={want}"
                );
            }
        }
        let qg = refine_gradient(&gradients(&s), 40, 40, [21.0, 19.0], 4.0).unwrap();
        for (name, r, tol) in [
            ("saddle", q, IDEAL_TOL_PX),
            ("symmetry", qs, IDEAL_TOL_PX),
            ("gradient", qg, GRADIENT_TOL_PX),
        ] {
            let err = ((r[0] - cx).powi(2) + (r[1] - cy).powi(2)).sqrt();
            assert!(
                err < tol,
                "{name}: refined={r:?} truth=({cx},{cy}) err={err:e} tol={tol:e}"
            );
        }
        let (edges, _) = ring_test(&s, q, 4.0).unwrap();
        let mut e = edges.map(|a| a.to_degrees());
        e.sort_by(f64::total_cmp);
        assert!(
            (e[0] - 10.0).abs() < 5.0 && (e[1] - 75.0).abs() < 5.0,
            "edges={e:?}"
        );
    }
}
