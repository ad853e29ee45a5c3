//! Admissible observation volume of a planar array (seed 003 §9.5.2): the target positions
//! that need no extrapolation. Every extreme point P of the scene volume defines a pyramid
//! with apex P through the array's convex outline (the camera centres); a target inside all
//! of them sees every scene point through the array. The intersection is an H-polytope: one
//! half-space per (scene point, outline edge).
//!
//! Frame: any right-handed metric frame; the array outline must be planar and the scene on
//! one side of it.

use crate::error::{ReconError, Result};
use glam::DVec3;

/// Half-space `n · p ≤ c`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HalfSpace {
    pub n: [f64; 3],
    pub c: f64,
}

/// The admissible observation volume as an intersection of half-spaces.
#[derive(Clone, Debug)]
pub struct AdmissibleVolume {
    pub half_spaces: Vec<HalfSpace>,
}

/// Points this close to a plane (metres) count as inside: rounding, not geometry.
const INSIDE_EPS_M: f64 = 1e-9;

/// Convex hull (counter-clockwise in the (u, v) basis) of 2-D points, monotone chain.
fn hull_2d(mut p: Vec<(f64, f64, usize)>) -> Vec<usize> {
    p.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let cross = |o: (f64, f64, usize), a: (f64, f64, usize), b: (f64, f64, usize)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut lower: Vec<(f64, f64, usize)> = Vec::new();
    for &q in &p {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], q) <= 0.0 {
            lower.pop();
        }
        lower.push(q);
    }
    let mut upper: Vec<(f64, f64, usize)> = Vec::new();
    for &q in p.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], q) <= 0.0 {
            upper.pop();
        }
        upper.push(q);
    }
    lower.pop();
    upper.pop();
    lower.into_iter().chain(upper).map(|q| q.2).collect()
}

impl AdmissibleVolume {
    /// The volume for cameras at `centres` (≥ 3, not collinear, planar) and a scene given by
    /// its extreme points (all on one side of the array plane).
    pub fn new(centres: &[[f64; 3]], scene_points: &[[f64; 3]]) -> Result<Self> {
        if centres.len() < 3 || scene_points.is_empty() {
            return Err(ReconError::Config(format!(
                "admissible volume: need ≥ 3 camera centres and ≥ 1 scene point, got {} and {}",
                centres.len(),
                scene_points.len()
            )));
        }
        let c: Vec<DVec3> = centres.iter().map(|&p| DVec3::from(p)).collect();
        let mean = c.iter().copied().sum::<DVec3>() / c.len() as f64;
        // Plane normal: the largest cross product of spans from the first centre.
        let mut normal = DVec3::ZERO;
        for a in &c {
            for b in &c {
                let n = (*a - c[0]).cross(*b - c[0]);
                if n.length() > normal.length() {
                    normal = n;
                }
            }
        }
        let span = c.iter().map(|p| (*p - mean).length()).fold(0.0, f64::max);
        if !(normal.length() > 1e-12 * span.max(1e-12).powi(2)) {
            return Err(ReconError::Config(
                "admissible volume: camera centres are collinear".into(),
            ));
        }
        let normal = normal.normalize();
        let off_plane = c
            .iter()
            .map(|p| (*p - mean).dot(normal).abs())
            .fold(0.0, f64::max);
        if off_plane > 1e-3 * span {
            return Err(ReconError::Config(format!(
                "admissible volume: camera centres are not planar ({off_plane:.4} m off their plane)"
            )));
        }
        let side: Vec<f64> = scene_points
            .iter()
            .map(|&p| (DVec3::from(p) - mean).dot(normal))
            .collect();
        if !(side.iter().all(|&s| s > 0.0) || side.iter().all(|&s| s < 0.0)) {
            return Err(ReconError::Config(
                "admissible volume: scene points must all lie on one side of the array plane, off it".into(),
            ));
        }
        let u = (c.iter().map(|p| *p - mean).fold(DVec3::ZERO, |a, b| {
            if b.length() > a.length() {
                b
            } else {
                a
            }
        }))
        .normalize();
        let v = normal.cross(u);
        let outline = hull_2d(
            c.iter()
                .enumerate()
                .map(|(i, p)| ((*p - mean).dot(u), (*p - mean).dot(v), i))
                .collect(),
        );
        let mut half_spaces = Vec::new();
        for &sp in scene_points {
            let apex = DVec3::from(sp);
            for e in 0..outline.len() {
                let (a, b) = (c[outline[e]], c[outline[(e + 1) % outline.len()]]);
                let mut n = (a - apex).cross(b - apex);
                if n.length() <= 0.0 {
                    continue;
                }
                n = n.normalize();
                // Orient so the array's centroid is inside.
                if n.dot(mean - apex) > 0.0 {
                    n = -n;
                }
                half_spaces.push(HalfSpace {
                    n: n.to_array(),
                    c: n.dot(apex),
                });
            }
        }
        Ok(AdmissibleVolume { half_spaces })
    }

    /// Whether `p` needs no extrapolation.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let p = DVec3::from(p);
        self.half_spaces
            .iter()
            .all(|h| DVec3::from(h.n).dot(p) <= h.c + INSIDE_EPS_M)
    }

    /// The parameter interval `[t0, t1]` of the line `origin + t·dir` inside the volume;
    /// `None` where the line misses it. Unbounded ends are ±∞.
    pub fn line_interval(&self, origin: [f64; 3], dir: [f64; 3]) -> Option<(f64, f64)> {
        let (o, d) = (DVec3::from(origin), DVec3::from(dir));
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        for h in &self.half_spaces {
            let n = DVec3::from(h.n);
            let (a, b) = (n.dot(d), h.c - n.dot(o));
            if a.abs() < 1e-15 {
                if b < -INSIDE_EPS_M {
                    return None;
                }
            } else if a > 0.0 {
                t1 = t1.min(b / a);
            } else {
                t0 = t0.max(b / a);
            }
        }
        (t0 <= t1).then_some((t0, t1))
    }
}

/// A scene volume in front of the array as in seed Fig. 9.5: a box-like prism standing on the
/// floor, `height` tall, `depth` deep, `front_width` wide at `distance` from the array plane
/// and `back_width` wide at its back, centred on the array's vertical axis. Frame: x right,
/// y up (floor at y = 0), z forward from the array plane. Its 8 extreme points.
pub fn trapezoid_scene(
    height: f64,
    depth: f64,
    front_width: f64,
    back_width: f64,
    distance: f64,
) -> Vec<[f64; 3]> {
    let mut p = Vec::with_capacity(8);
    for (z, wd) in [(distance, front_width), (distance + depth, back_width)] {
        for y in [0.0, height] {
            for x in [-0.5 * wd, 0.5 * wd] {
                p.push([x, y, z]);
            }
        }
    }
    p
}

/// Centres of a `rows × cols` grid at `pitch` in the plane z = 0, centred on x = 0 at height
/// `centre_height` (same frame as [`trapezoid_scene`]).
pub fn grid_centres(rows: usize, cols: usize, pitch: f64, centre_height: f64) -> Vec<[f64; 3]> {
    let mut c = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for k in 0..cols {
            c.push([
                (k as f64 - 0.5 * (cols as f64 - 1.0)) * pitch,
                centre_height + (r as f64 - 0.5 * (rows as f64 - 1.0)) * pitch,
                0.0,
            ]);
        }
    }
    c
}

/// How far behind the array plane (most negative z) an eye at `eye` (x, y) can go inside the
/// volume, for the array height that maximises it (seed §9.5.2: "the vertical position of
/// the camera array has been set in such a way that an observer whose eye height equals
/// 180 cm can move in negative z-direction as far as possible"). Searches the array's centre
/// height over the scene's vertical extent; returns (z, best centre height).
pub fn deepest_eye_position(
    rows: usize,
    cols: usize,
    pitch: f64,
    scene: &[[f64; 3]],
    eye: [f64; 2],
) -> Result<(f64, f64)> {
    let (lo, hi) = scene
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p[1]), b.max(p[1]))
        });
    let depth_at = |hc: f64| -> Result<f64> {
        let vol = AdmissibleVolume::new(&grid_centres(rows, cols, pitch, hc), scene)?;
        Ok(
            match vol.line_interval([eye[0], eye[1], 0.0], [0.0, 0.0, 1.0]) {
                Some((t0, t1)) if t0 <= 0.0 && t1 >= 0.0 => t0,
                _ => f64::INFINITY,
            },
        )
    };
    // Coarse scan, then golden-section on the bracket (the depth is unimodal in the height:
    // the eye ray must pass inside the outline, whose slack peaks once).
    const SCAN: usize = 200;
    let mut best = (f64::INFINITY, lo);
    for i in 0..=SCAN {
        let hc = lo + (hi - lo) * i as f64 / SCAN as f64;
        let z = depth_at(hc)?;
        if z < best.0 {
            best = (z, hc);
        }
    }
    if !best.0.is_finite() {
        return Err(ReconError::Config(
            "admissible volume: the eye position is never admissible".into(),
        ));
    }
    let step = (hi - lo) / SCAN as f64;
    let (mut a, mut b) = (best.1 - step, best.1 + step);
    let gr = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..60 {
        let (c, d) = (b - gr * (b - a), a + gr * (b - a));
        if depth_at(c)? < depth_at(d)? {
            b = d;
        } else {
            a = c;
        }
    }
    let hc = 0.5 * (a + b);
    let z = depth_at(hc)?;
    Ok(if z < best.0 { (z, hc) } else { best })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The seed reads "−27 cm" off its Fig. 9.5b; the issue asks for it within 2 cm.
    const FIG95_Z_M: f64 = -0.27;
    const FIG95_TOL_M: f64 = 0.02;

    /// Seed Fig. 9.5 with these assumptions (the text gives only the sizes): the scene volume
    /// stands on the floor (y = 0 … 2 m), is centred on the array's vertical axis, its front
    /// face (1.4 m wide) at z = 2 m and back face (3 m wide) at z = 5 m, its 8 corners are its
    /// extreme points; the array is 3 × 10 camera centres at 12 cm (outline 1.08 × 0.24 m) in
    /// the plane z = 0; the eye is on the array's axis (x = 0) at 1.80 m.
    #[test]
    fn seed_fig_9_5_example_gives_minus_27_cm() {
        let scene = trapezoid_scene(2.0, 3.0, 1.4, 3.0, 2.0);
        let (z, hc) = deepest_eye_position(3, 10, 0.12, &scene, [0.0, 1.8]).unwrap();
        assert!(
            (z - FIG95_Z_M).abs() <= FIG95_TOL_M,
            "deepest eye z = {z:.4} m (array centre at {hc:.3} m), seed {FIG95_Z_M} ± {FIG95_TOL_M}"
        );
        // Analytically (x = 0 plane): the binding rays come from the front corners, z* = 2 − 4/1.76.
        let analytic = 2.0 - 4.0 / 1.76;
        assert!((z - analytic).abs() < 1e-3, "z={z} analytic={analytic}");
        // A point further back, or beside the array far out, is refused.
        let vol = AdmissibleVolume::new(&grid_centres(3, 10, 0.12, hc), &scene).unwrap();
        assert!(vol.contains([0.0, 1.8, z + 0.01]));
        assert!(!vol.contains([0.0, 1.8, z - 0.01]));
        assert!(!vol.contains([2.0, hc, -0.05]));
        // Between the array and the scene the pyramids widen: the array centre is inside.
        assert!(vol.contains([0.0, hc, 0.0]));
    }

    #[test]
    fn degenerate_inputs_are_refused() {
        let line = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        assert!(AdmissibleVolume::new(&line, &[[0.0, 0.0, 1.0]]).is_err());
        let sq = grid_centres(2, 2, 0.1, 0.0);
        assert!(AdmissibleVolume::new(&sq, &[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]).is_err());
    }
}
