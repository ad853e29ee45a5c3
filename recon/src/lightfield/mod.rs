//! Light-field processing of a planar camera array after Keinert et al. (seed 003, §9.3–9.6):
//! disparity per rectified view, merging across neighbours, refinement, depth-image-based
//! rendering (DIBR) and the admissible observation volume.
//!
//! * [`disparity`] — census + AD matching cost along the exact epipolar mapping of each pair,
//!   block matching (fast rung) and semi-global matching (accurate rung), sub-pixel parabola,
//!   left-right check, per-pixel confidence.
//! * [`merge`] — per-pixel merging of the pair estimates of one view (an occluded pair is
//!   outvoted by the others, seed §9.3 "disparity merging").
//! * [`refine`] — colour-guided weighted median and background hole filling.
//! * [`dibr`] — forward warp of disparity (z-buffer), backward warp of colour, Gaussian
//!   blending with depth-conflict handling (seed §9.6.1).
//! * `gpu` (feature `gpu`) — the same render as WGSL kernels on wgpu/Vulkan
//!   (`shaders/dibr.wgsl`), parity-tested against [`dibr`].
//! * [`volume`] — admissible observation volume as an H-polytope (seed §9.5.2).
//! * [`hci`] — HCI 4D light-field benchmark I/O (`input_CamNNN.png`, `parameters.cfg`, PFM).
//! * [`stage`] — the stage on a rectified recording (`parallax rectify` output): every
//!   camera's disparity, novel views, a held-out camera scored; what the demo calls.
//!
//! ## Geometry and disparity convention
//! Every view is a pinhole camera with the common rectified orientation (x right, y down,
//! z forward) and a common focal length `f_px` and principal point. View centres are given in
//! units of the array pitch in that frame. The disparity `d` of a pixel of view k is
//! `f_px · pitch / Z` (pixels per one grid step; `Z` = depth in front of view k), so a pixel
//! `(x, y)` of view k appears in view j at
//!
//! `x_j = cx + ((x − cx) − d·δx) / (1 − d·δz/f_px)`, `y_j = cy + ((y − cy) − d·δy) / (1 − d·δz/f_px)`
//!
//! with `δ = c_j − c_k`. With δz = 0 (the HCI convention, whose shifted sensors put d = 0 at
//! the focus plane) this is the plain shift `x_j = x − δx·d`, `y_j = y − δy·d`.
//!
//! **Residual vertical disparity.** A common rectification of a real array leaves centres off
//! their row (δy ≠ 0 for a row pair) and off the array plane (δz ≠ 0): at finite depth the
//! match then lies off the image row. Matching here never assumes a 1-D row: every cost sample
//! is taken (bilinearly) at the mapped position above, with the calibrated centre offsets, so
//! the search follows the true epipolar line of the pair — a 2-D search constrained to the one
//! curve the geometry allows, instead of a rectangular window.

pub mod dibr;
pub mod disparity;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod hci;
pub mod merge;
pub mod refine;
pub mod stage;
pub mod volume;

use crate::error::{ReconError, Result};
use parallax_core::ImageF32;

/// The common pinhole of the rectified views.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArrayGeometry {
    /// 1 / focal length (1/px); 0 where depth is not metric (HCI: shifted sensors).
    pub inv_f_px: f64,
    pub cx: f64,
    pub cy: f64,
    /// Grid pitch in metres, where known (converts disparity to depth).
    pub pitch_m: Option<f64>,
}

/// One rectified view.
#[derive(Clone, Debug)]
pub struct LfView {
    pub id: u32,
    /// Centre in the rectified frame, units of the grid pitch (x right, y down, z forward).
    pub centre: [f64; 3],
    /// Colour, 3 channels in [0, 1].
    pub rgb: ImageF32,
}

/// A rectified planar array: views of one frameset with the same size and pinhole.
#[derive(Clone, Debug)]
pub struct LightField {
    pub geometry: ArrayGeometry,
    pub views: Vec<LfView>,
}

impl LightField {
    /// Checks that there are views, that they share one size and have 3 channels.
    pub fn new(geometry: ArrayGeometry, views: Vec<LfView>) -> Result<Self> {
        let Some(first) = views.first() else {
            return Err(ReconError::Config("light field: no views".into()));
        };
        let (w, h) = (first.rgb.width, first.rgb.height);
        for v in &views {
            if v.rgb.width != w || v.rgb.height != h || v.rgb.channels != 3 {
                return Err(ReconError::Config(format!(
                    "light field: view {} is {}x{}x{}, view {} is {w}x{h}x3",
                    v.id, v.rgb.width, v.rgb.height, v.rgb.channels, first.id
                )));
            }
        }
        Ok(LightField { geometry, views })
    }

    pub fn width(&self) -> u32 {
        self.views[0].rgb.width
    }
    pub fn height(&self) -> u32 {
        self.views[0].rgb.height
    }
    /// Index of the view with this id.
    pub fn index_of(&self, id: u32) -> Option<usize> {
        self.views.iter().position(|v| v.id == id)
    }
}

/// Centres closer than this (pitch units) along the cross axis count as one row / column: a
/// mounting tolerance of a few mm against a pitch of many cm.
const SAME_LINE_PITCH: f64 = 0.3;

/// Matching partners of view `k`: the nearest view on each side along its row and along its
/// column (at most four), among the views not in `exclude`.
pub fn line_neighbours(views: &[LfView], k: usize, exclude: &[usize]) -> Vec<usize> {
    let c = views[k].centre;
    let mut best: [Option<(f64, usize)>; 4] = [None; 4];
    for j in (0..views.len()).filter(|&j| j != k && !exclude.contains(&j)) {
        let d = views[j].centre;
        let (dx, dy) = (d[0] - c[0], d[1] - c[1]);
        let slot = if dy.abs() < SAME_LINE_PITCH && dx.abs() >= SAME_LINE_PITCH {
            usize::from(dx > 0.0)
        } else if dx.abs() < SAME_LINE_PITCH && dy.abs() >= SAME_LINE_PITCH {
            2 + usize::from(dy > 0.0)
        } else {
            continue;
        };
        let dist = dx.hypot(dy);
        let closer = match best[slot] {
            Some((b, _)) => dist < b,
            None => true,
        };
        if closer {
            best[slot] = Some((dist, j));
        }
    }
    best.iter().flatten().map(|&(_, j)| j).collect()
}

/// Every view on the row and on the column of view `k` (not in `exclude`), nearest first:
/// the longer baselines measure the same disparity more finely, and a pixel occluded from the
/// near views on one side is often seen by the others.
pub fn line_views(views: &[LfView], k: usize, exclude: &[usize]) -> Vec<usize> {
    let c = views[k].centre;
    let mut out: Vec<(f64, usize)> = (0..views.len())
        .filter(|&j| j != k && !exclude.contains(&j))
        .filter_map(|j| {
            let d = views[j].centre;
            let (dx, dy) = (d[0] - c[0], d[1] - c[1]);
            let on_row = dy.abs() < SAME_LINE_PITCH && dx.abs() >= SAME_LINE_PITCH;
            let on_col = dx.abs() < SAME_LINE_PITCH && dy.abs() >= SAME_LINE_PITCH;
            (on_row || on_col).then(|| (dx.hypot(dy), j))
        })
        .collect();
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    out.into_iter().map(|(_, j)| j).collect()
}

/// Maps pixel `(x, y)` of a view with disparity `d` to the view offset by `delta` (pitch
/// units): the position there and the disparity it has there (see the module docs). `None`
/// when the point would lie behind that view.
#[inline]
pub fn map_pixel(
    g: &ArrayGeometry,
    x: f64,
    y: f64,
    d: f64,
    delta: [f64; 3],
) -> Option<(f64, f64, f64)> {
    let s = 1.0 - d * delta[2] * g.inv_f_px;
    if !(s > 1e-6) {
        return None;
    }
    let inv = 1.0 / s;
    Some((
        g.cx + ((x - g.cx) - d * delta[0]) * inv,
        g.cy + ((y - g.cy) - d * delta[1]) * inv,
        d * inv,
    ))
}

/// Centre offset `to − from` (pitch units).
pub fn delta(from: [f64; 3], to: [f64; 3]) -> [f64; 3] {
    [to[0] - from[0], to[1] - from[1], to[2] - from[2]]
}

/// A disparity map (pixels per grid step; NaN = unknown) with a confidence in [0, 1].
#[derive(Clone, Debug)]
pub struct DisparityMap {
    pub width: u32,
    pub height: u32,
    pub disparity: Vec<f32>,
    pub confidence: Vec<f32>,
}

impl DisparityMap {
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        DisparityMap {
            width,
            height,
            disparity: vec![f32::NAN; n],
            confidence: vec![0.0; n],
        }
    }
    /// Fraction of pixels with a finite disparity.
    pub fn coverage(&self) -> f64 {
        let n = self.disparity.len().max(1);
        self.disparity.iter().filter(|d| d.is_finite()).count() as f64 / n as f64
    }
}

/// Rec. 601 luma of an RGB image, row-major.
pub fn luma(rgb: &ImageF32) -> Vec<f32> {
    rgb.data
        .chunks_exact(rgb.channels as usize)
        .map(|p| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2])
        .collect()
}

/// Bilinear sample of a single-channel row-major image; `None` outside `[0, w−1]×[0, h−1]`.
#[inline]
pub fn bilinear(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> Option<f32> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let a = img[y0 * w + x0] * (1.0 - fx) + img[y0 * w + x1] * fx;
    let b = img[y1 * w + x0] * (1.0 - fx) + img[y1 * w + x1] * fx;
    Some(a * (1.0 - fy) + b * fy)
}

/// Bilinear sample of an RGB image; `None` outside.
#[inline]
pub fn bilinear_rgb(img: &ImageF32, x: f64, y: f64) -> Option<[f32; 3]> {
    let (w, h) = (img.width as usize, img.height as usize);
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let px = |xx: usize, yy: usize| {
        let i = (yy * w + xx) * 3;
        [img.data[i], img.data[i + 1], img.data[i + 2]]
    };
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    let mut out = [0.0f32; 3];
    for k in 0..3 {
        out[k] =
            (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy;
    }
    Some(out)
}

/// BadPix(t) (%) and MSE×100 of `est` against `gt` over pixels at least `border` px from the
/// edge where both are finite (HCI benchmark metrics); `None` when no pixel qualifies.
pub fn badpix_mse(
    est: &[f32],
    gt: &[f32],
    w: usize,
    h: usize,
    border: usize,
    t: f64,
) -> Option<(f64, f64)> {
    let (mut n, mut bad, mut se) = (0usize, 0usize, 0.0f64);
    for y in border..h.saturating_sub(border) {
        for x in border..w.saturating_sub(border) {
            let (e, g) = (est[y * w + x], gt[y * w + x]);
            if !e.is_finite() || !g.is_finite() {
                continue;
            }
            let d = (e - g) as f64;
            n += 1;
            bad += usize::from(d.abs() > t);
            se += d * d;
        }
    }
    (n > 0).then(|| (100.0 * bad as f64 / n as f64, 100.0 * se / n as f64))
}

/// Full per-view pipeline of one rung: pairs → merge → (optionally) refinement.
pub fn view_disparity(
    lf: &LightField,
    k: usize,
    exclude: &[usize],
    opts: &disparity::MatchOptions,
    refine_opts: Option<&refine::RefineOptions>,
) -> Result<DisparityMap> {
    let partners = match opts.partners {
        disparity::Partners::Nearest => line_neighbours(&lf.views, k, exclude),
        disparity::Partners::Line => line_views(&lf.views, k, exclude),
    };
    if partners.is_empty() {
        return Err(ReconError::Config(format!(
            "view {}: no row or column neighbour to match against",
            lf.views[k].id
        )));
    }
    let mut estimates = Vec::with_capacity(partners.len());
    for &j in &partners {
        estimates.push(disparity::pair_disparity(lf, k, j, opts)?);
    }
    let merged = merge::merge(&estimates, lf.width(), lf.height());
    Ok(match refine_opts {
        Some(r) => refine::refine(&merged, &lf.views[k].rgb, r),
        None => merged,
    })
}

/// A mask (1 inside) that leaves out `border` pixels on every side, for cropped metrics.
pub fn crop_mask(width: u32, height: u32, border: usize) -> ImageF32 {
    let mut m = ImageF32::new(width, height, 1);
    let (w, h) = (width as usize, height as usize);
    for y in border..h.saturating_sub(border) {
        for x in border..w.saturating_sub(border) {
            m.data[y * w + x] = 1.0;
        }
    }
    m
}

/// A planar array looking at the procedural scene ([`crate::scene::ProceduralScene`]) with
/// exact disparity: `rows × cols` pinhole views sharing one orientation, `pitch_m` apart,
/// optionally with seeded off-row / off-plane centre jitter (what a common rectification of
/// a real array leaves). Tests and benchmarks only need what it returns.
pub mod synthetic {
    use super::{ArrayGeometry, DisparityMap, LfView, LightField};
    use crate::camera::{look_at, Camera};
    use crate::error::Result;
    use crate::scene::ProceduralScene;
    use glam::{DAffine3, DVec3};

    /// Options of the synthetic array.
    #[derive(Clone, Debug)]
    pub struct SyntheticArray {
        pub rows: usize,
        pub cols: usize,
        pub width: u32,
        pub height: u32,
        pub pitch_m: f64,
        pub fov_x_deg: f64,
        /// Distance of the array centre to the scene centre, metres.
        pub distance_m: f64,
        /// Uniform centre jitter (metres) in each axis of the array frame.
        pub jitter_m: f64,
        pub seed: u64,
        pub supersample: u32,
    }

    impl Default for SyntheticArray {
        fn default() -> Self {
            SyntheticArray {
                rows: 3,
                cols: 3,
                width: 160,
                height: 120,
                pitch_m: 0.05,
                fov_x_deg: 50.0,
                distance_m: 2.3,
                jitter_m: 0.0,
                seed: 0,
                supersample: 2,
            }
        }
    }

    /// Renders the array: the light field and each view's true disparity (0 where the ray
    /// misses the scene: infinitely far).
    pub fn render(o: &SyntheticArray) -> Result<(LightField, Vec<DisparityMap>)> {
        let scene = ProceduralScene::new(o.seed);
        let f = 0.5 * o.width as f64 / (0.5 * o.fov_x_deg.to_radians()).tan();
        let (cx, cy) = ((o.width as f64 - 1.0) * 0.5, (o.height as f64 - 1.0) * 0.5);
        let target = DVec3::new(0.0, 0.0, 0.15);
        let el = 30f64.to_radians();
        let eye = target + o.distance_m * DVec3::new(0.0, -el.cos(), el.sin());
        let centre_pose: DAffine3 = look_at(eye, target, DVec3::Z);
        let mut rng = parallax_core::Rng::new(o.seed ^ 0x11F);
        let mut views = Vec::new();
        let mut maps = Vec::new();
        for r in 0..o.rows {
            for c in 0..o.cols {
                let grid = [
                    c as f64 - 0.5 * (o.cols as f64 - 1.0),
                    r as f64 - 0.5 * (o.rows as f64 - 1.0),
                ];
                let mut off = [grid[0] * o.pitch_m, grid[1] * o.pitch_m, 0.0];
                for v in off.iter_mut() {
                    *v += o.jitter_m * (2.0 * rng.uniform() - 1.0);
                }
                let pose = DAffine3::from_mat3_translation(
                    centre_pose.matrix3,
                    centre_pose.transform_point3(DVec3::from(off)),
                );
                let cam = Camera::pinhole([f, f, cx, cy], o.width, o.height, pose)?;
                let (rgb, _alpha, depth, _) = scene.render(&cam, false, o.supersample);
                let mut map = DisparityMap::new(o.width, o.height);
                for (d, z) in map.disparity.iter_mut().zip(&depth.data) {
                    *d = if *z > 0.0 {
                        (f * o.pitch_m / *z as f64) as f32
                    } else {
                        0.0
                    };
                }
                map.confidence.fill(1.0);
                views.push(LfView {
                    id: (r * o.cols + c) as u32,
                    centre: off.map(|v| v / o.pitch_m),
                    rgb,
                });
                maps.push(map);
            }
        }
        let geometry = ArrayGeometry {
            inv_f_px: 1.0 / f,
            cx,
            cy,
            pitch_m: Some(o.pitch_m),
        };
        Ok((LightField::new(geometry, views)?, maps))
    }
}
