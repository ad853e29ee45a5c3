//! Masks of the object to remove, after Weder et al.: a world-frame 3-D box gives a coarse mask
//! per view (pixels whose ray crosses the box), refined by depth — a pixel stays when a
//! depth point inside the box (its own, or one back-projected from another view and not
//! occluded here) lands on it — then cleaned by closing (dilate, erode) and grown by a margin
//! against sensor-noise leakage.

use glam::DVec3;
use parallax_core::ImageF32;

use crate::dataset::{Aabb, View};

/// Options of the box-mask refinement.
#[derive(Clone, Copy, Debug)]
pub struct MaskOptions {
    /// Box padding (metres) when testing whether a depth point belongs to the object.
    pub box_margin_m: f64,
    /// A splatted point is visible in a view if its depth is at most this much behind the
    /// view's own depth (metres).
    pub occlusion_tol_m: f64,
    /// Closing radius (pixels) to fill pinholes.
    pub close_px: u32,
    /// Final dilation (pixels).
    pub grow_px: u32,
}

impl Default for MaskOptions {
    fn default() -> Self {
        MaskOptions {
            box_margin_m: 0.01,
            occlusion_tol_m: 0.02,
            close_px: 1,
            grow_px: 1,
        }
    }
}

fn binary(w: u32, h: u32) -> ImageF32 {
    ImageF32::new(w, h, 1)
}

/// Pixels whose ray intersects the box (the coarse mask).
pub fn box_mask(view: &View, bx: &Aabb) -> ImageF32 {
    let cam = &view.camera;
    let mut m = binary(cam.width, cam.height);
    for y in 0..cam.height {
        for x in 0..cam.width {
            if let Some(r) = cam.ray(x as f64, y as f64) {
                if bx.intersect(r.origin, r.dir).is_some() {
                    m.set(x, y, 0, 1.0);
                }
            }
        }
    }
    m
}

/// World points of a view's depth that fall inside the box.
fn points_in_box(view: &View, bx: &Aabb) -> Vec<DVec3> {
    let Some(d) = &view.depth_m else {
        return Vec::new();
    };
    let cam = &view.camera;
    let mut out = Vec::new();
    for y in 0..cam.height {
        for x in 0..cam.width {
            let z = d.get(x, y, 0) as f64;
            if z <= 0.0 {
                continue;
            }
            if let Some(r) = cam.ray(x as f64, y as f64) {
                let p = r.origin + r.dir * (z / r.z_per_t);
                if bx.contains(p) {
                    out.push(p);
                }
            }
        }
    }
    out
}

/// Morphological dilation (square structuring element of radius `r`).
pub fn dilate(m: &ImageF32, r: u32) -> ImageF32 {
    morph(m, r, true)
}

/// Morphological erosion (square structuring element of radius `r`).
pub fn erode(m: &ImageF32, r: u32) -> ImageF32 {
    morph(m, r, false)
}

fn morph(m: &ImageF32, r: u32, dil: bool) -> ImageF32 {
    let (w, h) = (m.width as i64, m.height as i64);
    let r = r as i64;
    let mut out = m.clone();
    for y in 0..h {
        for x in 0..w {
            let mut v = !dil;
            'win: for dy in -r..=r {
                for dx in -r..=r {
                    let (xx, yy) = ((x + dx).clamp(0, w - 1), (y + dy).clamp(0, h - 1));
                    let on = m.data[(yy * w + xx) as usize] > 0.5;
                    if dil && on {
                        v = true;
                        break 'win;
                    }
                    if !dil && !on {
                        v = false;
                        break 'win;
                    }
                }
            }
            out.data[(y * w + x) as usize] = v as u8 as f32;
        }
    }
    out
}

/// Refined object masks of `views` from a box (see the module doc). Views without depth get
/// the coarse box mask.
pub fn refined_box_masks(views: &[View], bx: &Aabb, opts: &MaskOptions) -> Vec<ImageF32> {
    let padded = bx.padded(opts.box_margin_m);
    let cloud: Vec<DVec3> = views
        .iter()
        .flat_map(|v| points_in_box(v, &padded))
        .collect();
    views
        .iter()
        .map(|v| {
            let coarse = box_mask(v, &padded);
            let Some(depth) = &v.depth_m else {
                return coarse;
            };
            let cam = &v.camera;
            let mut m = binary(cam.width, cam.height);
            for p in &cloud {
                let Some((q, z)) = cam.project(*p) else {
                    continue;
                };
                if !cam.in_image(q) {
                    continue;
                }
                let (x, y) = (q[0].round() as u32, q[1].round() as u32);
                let zv = depth.get(x, y, 0) as f64;
                // Visible here: not behind this view's surface (no depth = nothing in front).
                if zv <= 0.0 || z <= zv + opts.occlusion_tol_m {
                    m.set(x, y, 0, 1.0);
                }
            }
            let r = opts.close_px;
            let closed = erode(&dilate(&m, r), r);
            let grown = dilate(&closed, opts.grow_px);
            // Never outside the box's own silhouette.
            let mut out = grown;
            for (o, c) in out.data.iter_mut().zip(&coarse.data) {
                *o *= *c;
            }
            out
        })
        .collect()
}

/// Intersection-over-union of two binary masks.
pub fn iou(a: &ImageF32, b: &ImageF32) -> f64 {
    let (mut i, mut u) = (0usize, 0usize);
    for (x, y) in a.data.iter().zip(&b.data) {
        let (x, y) = (*x > 0.5, *y > 0.5);
        i += (x && y) as usize;
        u += (x || y) as usize;
    }
    if u == 0 {
        1.0
    } else {
        i as f64 / u as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{ProceduralScene, SceneOptions};

    /// Refined masks (without the safety growth) must overlap the exact object silhouette
    /// well; points splatted from other views round onto a 1-px boundary band, which on an
    /// object ~20 px across costs ~20 % IoU.
    const MIN_IOU_REFINED: f64 = 0.75;
    /// The test box's bottom sits 1.5 cm above the floor and cuts the object's lowest sliver.
    const MAX_MISSED_SHARE: f64 = 0.02;

    #[test]
    fn refined_masks_track_the_object_better_than_the_box() {
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 80,
            height: 80,
            train_views: 6,
            test_views: 0,
            with_removable: true,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        // A loose box (as a user would draw it) around the object, bottom 1.5 cm above the floor
        // (points of the floor inside a box are indistinguishable from the object's).
        let mut loose = scene.removable_box().padded(0.08);
        loose.min[2] = 0.015;
        let mopts = MaskOptions {
            grow_px: 0,
            ..Default::default()
        };
        let masks = refined_box_masks(&ds.train, &loose, &mopts);
        for (v, m) in ds.train.iter().zip(&masks) {
            let gt = v.object_mask.as_ref().unwrap();
            if gt.data.iter().all(|&x| x < 0.5) {
                continue;
            }
            let coarse = iou(&box_mask(v, &loose), gt);
            let refined = iou(m, gt);
            assert!(
                refined >= MIN_IOU_REFINED,
                "{}: refined IoU {refined} < {MIN_IOU_REFINED}",
                v.name
            );
            assert!(
                refined > coarse,
                "{}: refined IoU {refined} <= coarse {coarse}",
                v.name
            );
            // (Almost) every object pixel is covered.
            let n_obj = gt.data.iter().filter(|g| **g > 0.5).count();
            let missed = gt
                .data
                .iter()
                .zip(&m.data)
                .filter(|(g, m)| **g > 0.5 && **m < 0.5)
                .count();
            let share = missed as f64 / n_obj as f64;
            assert!(
                share <= MAX_MISSED_SHARE,
                "{}: {missed} of {n_obj} object pixels outside the mask",
                v.name
            );
        }
    }
}
