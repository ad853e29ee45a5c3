//! Dynamic-object removal for a calibrated array (after the view-selection + inpainting
//! pipeline of "Enhancing Multimedia Applications by Removing Dynamic Objects in Neural
//! Radiance Fields", with its learned parts replaced by geometry): no detector and no learned
//! quality model, only the multi-view and temporal inconsistency of what moves.
//!
//! 1. **Masks.** A frame's moving objects are where it disagrees with a robust estimate of the
//!    static background:
//!    * *temporal*: a camera that did not move over ≥ [`DynamicOptions::min_stack`] frames has
//!      a per-pixel, per-channel median over its frames as background (exact while each pixel
//!      is free in more than half of them);
//!    * *field residual*: other frames (a moving rig, single shots) are compared with renders
//!      of a radiance field trained on all frames with a Cauchy loss (moving objects are
//!      outliers of the multi-view consensus and lose weight), pixels already masked
//!      temporally excluded.
//!
//!    The residual `max_c |I - B|` is median-filtered (3×3), thresholded at
//!    `max(min_residual, median + k · 1.4826 · MAD)` of the frame's residuals, optionally
//!    opened (specks), closed and grown.
//! 2. **Quality-scored view selection.** Per frame: sharpness (variance of the Laplacian), a
//!    no-reference noise estimate (Immerkær's), the multi-view residual outside the mask and the
//!    masked share, each scored relative to the median of the same camera's frames (or of all
//!    frames); frames scoring below [`DynamicOptions::min_score_ratio`] × the median are
//!    dropped (motion-blurred, noisy or inconsistent frames).
//! 3. **Removal.** The kept frames train the field with the masked pixels excluded (the
//!    background is seen at other times or from other views), or, as for static objects,
//!    inpainted and trained with confidence-based view selection ([`crate::removal`]).
//! 4. **Scoring.** Mask IoU against the frames' true moving-object masks; on held-out views,
//!    PSNR against the static ground truth inside the region any position of the moving object
//!    covers in that view (where a naive field leaves ghosts), and full frame.

use glam::DVec3;
use parallax_core::ImageF32;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, View};
use crate::error::Result;
use crate::inpaint::Inpainter;
use crate::masks::{dilate, erode, iou};
use crate::removal::{score, train_removal, Prepared, RemovalConfig, RemovalMetrics, RemovalMode};
use crate::train::{Rendered, TrainConfig, TrainView, Trainer};

/// How masks were found for a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskMethod {
    /// Temporal median of a static camera's frames where possible, field residual elsewhere.
    Auto,
    /// Temporal median only (frames without a static stack get no mask).
    Temporal,
    /// Residual against a robustly trained field for every frame.
    FieldResidual,
}

/// What fills the masked pixels during the final training.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DynamicFill {
    /// Masked pixels do not supervise (the background is observed elsewhere).
    Exclude,
    /// Masked pixels carry inpainted colour/depth; training with view selection.
    Inpaint,
}

/// Options of dynamic-object detection and removal.
#[derive(Clone, Debug)]
pub struct DynamicOptions {
    pub method: MaskMethod,
    /// Smallest colour residual (after the 3×3 median) that counts as motion.
    pub min_residual: f32,
    /// Residuals more than this many robust standard deviations above the frame's median count
    /// as motion (whichever threshold is larger).
    pub noise_k: f32,
    /// Opening radius (px): removes specks and thin residue along edges.
    pub open_px: u32,
    /// Closing radius (px): fills holes inside objects.
    pub close_px: u32,
    /// Final growth (px) against soft object borders.
    pub grow_px: u32,
    /// Frames of one static camera needed for a temporal median.
    pub min_stack: usize,
    /// Training of the robust field (field-residual masks); `robust_c` should be set.
    pub robust_train: TrainConfig,
    /// Frames scoring below this share of the median score are dropped (0 = keep all).
    pub min_score_ratio: f64,
    pub fill: DynamicFill,
}

/// Threshold floor: the smallest contrast of a moving object we promise to detect. Shading and
/// texture of the static scene agree between frames to far better than this (exactly, without
/// noise); sensor noise is handled by the MAD term.
pub const MIN_RESIDUAL: f32 = 0.1;
/// Robust-σ multiplier of the adaptive threshold (a Gaussian tail of ~1e-9 per pixel).
pub const NOISE_K: f32 = 6.0;
/// MAD → σ for Gaussian noise.
const MAD_TO_SIGMA: f32 = 1.4826;
/// Two frames are the same static camera when their centres agree to this (m) ...
const SAME_POSE_M: f64 = 1e-6;
/// ... and their rotation matrices element-wise to this.
const SAME_ROT: f64 = 1e-9;
/// Cauchy scale of the robust pass: an RMS colour error of 0.1 halves a ray's weight; a moving
/// object (contrast ≳ 0.3) keeps ≲ 10 %.
pub const ROBUST_C: f32 = 0.1;
/// Frames below 85 % of the median quality are dropped: a 5-px shake halves the Laplacian
/// variance and costs about 20 %; the moving object alone costs a few %.
pub const MIN_SCORE_RATIO: f64 = 0.85;
/// Residual floor in the consistency score (noise-free renders have ~0 residual).
const RESIDUAL_FLOOR: f64 = 2e-3;
/// Weights of sharpness, noise, multi-view consistency and unmasked share in the score.
const SCORE_WEIGHTS: [f64; 4] = [0.25, 0.25, 0.25, 0.25];
/// A splatted moving-object point is visible in a view when it is at most this far behind the
/// view's static surface (metres).
const SPLAT_OCCLUSION_TOL_M: f64 = 0.02;
/// Closing of splatted evaluation masks (px): points from other views leave 1-px gaps.
const SPLAT_CLOSE_PX: u32 = 1;

impl Default for DynamicOptions {
    fn default() -> Self {
        DynamicOptions {
            method: MaskMethod::Auto,
            min_residual: MIN_RESIDUAL,
            noise_k: NOISE_K,
            open_px: 0,
            close_px: 1,
            grow_px: 1,
            min_stack: 3,
            robust_train: TrainConfig {
                robust_c: ROBUST_C,
                steps: 400,
                upsample_steps: vec![60],
                ..Default::default()
            },
            min_score_ratio: MIN_SCORE_RATIO,
            fill: DynamicFill::Exclude,
        }
    }
}

fn same_pose(a: &View, b: &View) -> bool {
    let (pa, pb) = (&a.camera.world_from_cam, &b.camera.world_from_cam);
    (pa.translation - pb.translation).length() <= SAME_POSE_M
        && pa.matrix3.abs_diff_eq(pb.matrix3, SAME_ROT)
        && a.camera.lens.kind == b.camera.lens.kind
        && a.camera.lens.params == b.camera.lens.params
        && (a.camera.width, a.camera.height) == (b.camera.width, b.camera.height)
}

/// Groups of frames taken by one camera that did not move (each frame in exactly one group).
pub fn static_stacks(views: &[View]) -> Vec<Vec<usize>> {
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for (i, v) in views.iter().enumerate() {
        let g = groups.iter_mut().find(|g| {
            let r = &views[g[0]];
            r.camera_id == v.camera_id && same_pose(r, v)
        });
        match g {
            Some(g) => g.push(i),
            None => groups.push(vec![i]),
        }
    }
    groups
}

/// Groups by physical camera (`camera_id`), falling back to the static stacks.
fn camera_groups(views: &[View]) -> Vec<Vec<usize>> {
    if views.iter().all(|v| v.camera_id.is_some()) {
        let mut groups: Vec<Vec<usize>> = Vec::new();
        for (i, v) in views.iter().enumerate() {
            match groups
                .iter_mut()
                .find(|g| views[g[0]].camera_id == v.camera_id)
            {
                Some(g) => g.push(i),
                None => groups.push(vec![i]),
            }
        }
        groups
    } else {
        static_stacks(views)
    }
}

fn median_f32(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let k = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *m
}

/// Per-pixel, per-channel median of same-sized images.
pub fn median_image(imgs: &[&ImageF32]) -> ImageF32 {
    let mut out = imgs[0].clone();
    let mut buf = Vec::with_capacity(imgs.len());
    for i in 0..out.data.len() {
        buf.clear();
        buf.extend(imgs.iter().map(|im| im.data[i]));
        out.data[i] = median_f32(&mut buf);
    }
    out
}

/// `max_c |a - b|` per pixel, median-filtered 3×3: isolated noisy pixels and 1-px lines
/// (aliasing, edges of a slightly misregistered background) vanish while object borders stay
/// where they are.
pub fn residual_map(a: &ImageF32, b: &ImageF32) -> ImageF32 {
    let (w, h, c) = (a.width as usize, a.height as usize, a.channels as usize);
    let raw: Vec<f32> = (0..w * h)
        .map(|i| {
            (0..c)
                .map(|k| (a.data[i * c + k] - b.data[i * c + k]).abs())
                .fold(0.0, f32::max)
        })
        .collect();
    let mut out = ImageF32::new(a.width, a.height, 1);
    let mut win = Vec::with_capacity(9);
    for y in 0..h {
        for x in 0..w {
            win.clear();
            for yy in y.saturating_sub(1)..(y + 2).min(h) {
                for xx in x.saturating_sub(1)..(x + 2).min(w) {
                    win.push(raw[yy * w + xx]);
                }
            }
            out.data[y * w + x] = median_f32(&mut win);
        }
    }
    out
}

/// The adaptive threshold of a residual map.
pub fn residual_threshold(res: &ImageF32, opts: &DynamicOptions) -> f32 {
    let mut v = res.data.clone();
    let med = median_f32(&mut v);
    let mut dev: Vec<f32> = res.data.iter().map(|r| (r - med).abs()).collect();
    let mad = median_f32(&mut dev);
    opts.min_residual
        .max(med + opts.noise_k * MAD_TO_SIGMA * mad)
}

/// Threshold + opening + closing + growth of a residual map; also returns the mask before the
/// growth (the detection proper).
pub fn mask_from_residual(res: &ImageF32, opts: &DynamicOptions) -> (ImageF32, ImageF32) {
    let thr = residual_threshold(res, opts);
    let mut m = res.clone();
    m.data
        .iter_mut()
        .for_each(|v| *v = if *v > thr { 1.0 } else { 0.0 });
    let opened = dilate(&erode(&m, opts.open_px), opts.open_px);
    let closed = erode(&dilate(&opened, opts.close_px), opts.close_px);
    let grown = dilate(&closed, opts.grow_px);
    (closed, grown)
}

/// Masks of moving objects in every training frame.
#[derive(Clone, Debug)]
pub struct DynamicMasks {
    /// Final masks (grown), 1 = moving.
    pub masks: Vec<ImageF32>,
    /// Masks before the growth.
    pub detected: Vec<ImageF32>,
    /// Residual maps the masks came from.
    pub residuals: Vec<ImageF32>,
    /// Which method produced each frame's mask.
    pub method: Vec<MaskMethod>,
    /// Training steps spent in the robust field pass (0 if none was needed).
    pub robust_steps: usize,
}

/// Trains a field with the Cauchy loss on `views`, excluding `exclude`d pixels.
fn robust_field(ds: &Dataset, exclude: &[Option<ImageF32>], cfg: &TrainConfig) -> Trainer {
    let views = ds
        .train
        .iter()
        .zip(exclude)
        .map(|(v, m)| {
            let mut tv = TrainView::from_view(v);
            if let Some(m) = m {
                apply_exclusion(&mut tv, m);
            }
            tv
        })
        .collect();
    let mut tr = Trainer::new(cfg.clone(), ds.scene_box, views, ds.background);
    for _ in 0..cfg.steps {
        tr.train_step();
    }
    tr
}

/// Marks masked pixels as not supervising.
fn apply_exclusion(tv: &mut TrainView, mask: &ImageF32) {
    let valid = tv.valid.get_or_insert_with(|| vec![1.0; mask.data.len()]);
    for (v, m) in valid.iter_mut().zip(&mask.data) {
        if *m > 0.5 {
            *v = 0.0;
        }
    }
}

/// Finds the moving objects of every training frame of `ds`.
pub fn detect_dynamic(ds: &Dataset, opts: &DynamicOptions) -> DynamicMasks {
    let n = ds.train.len();
    let comp: Vec<ImageF32> = ds
        .train
        .par_iter()
        .map(|v| v.composited(ds.background))
        .collect();
    let mut residuals: Vec<Option<ImageF32>> = vec![None; n];
    let mut method = vec![MaskMethod::FieldResidual; n];
    if opts.method != MaskMethod::FieldResidual {
        for stack in static_stacks(&ds.train) {
            if stack.len() < opts.min_stack {
                continue;
            }
            let imgs: Vec<&ImageF32> = stack.iter().map(|&i| &comp[i]).collect();
            let bg = median_image(&imgs);
            for &i in &stack {
                residuals[i] = Some(residual_map(&comp[i], &bg));
                method[i] = MaskMethod::Temporal;
            }
        }
    }
    let masks_of = |r: &ImageF32| mask_from_residual(r, opts);
    let mut out: Vec<Option<(ImageF32, ImageF32)>> = residuals
        .par_iter()
        .map(|r| r.as_ref().map(masks_of))
        .collect();
    let need_field = opts.method != MaskMethod::Temporal && residuals.iter().any(|r| r.is_none());
    let mut robust_steps = 0;
    if need_field {
        let exclude: Vec<Option<ImageF32>> = out
            .iter()
            .map(|m| m.as_ref().map(|m| m.1.clone()))
            .collect();
        let tr = robust_field(ds, &exclude, &opts.robust_train);
        robust_steps = opts.robust_train.steps;
        for i in 0..n {
            if residuals[i].is_some() {
                continue;
            }
            let r = tr.render(&ds.train[i].camera, ds.background);
            let res = residual_map(&comp[i], &r.rgb);
            out[i] = Some(masks_of(&res));
            residuals[i] = Some(res);
        }
    }
    let empty = |v: &View| ImageF32::new(v.camera.width, v.camera.height, 1);
    let (mut masks, mut detected, mut res_out) = (Vec::new(), Vec::new(), Vec::new());
    for (i, v) in ds.train.iter().enumerate() {
        match (out[i].take(), residuals[i].take()) {
            (Some((d, g)), Some(r)) => {
                detected.push(d);
                masks.push(g);
                res_out.push(r);
            }
            _ => {
                detected.push(empty(v));
                masks.push(empty(v));
                res_out.push(empty(v));
            }
        }
    }
    DynamicMasks {
        masks,
        detected,
        residuals: res_out,
        method,
        robust_steps,
    }
}

/// Grey value of an RGB image.
fn grey(img: &ImageF32) -> Vec<f32> {
    img.data
        .chunks_exact(img.channels as usize)
        .map(|p| {
            if p.len() >= 3 {
                (p[0] + p[1] + p[2]) / 3.0
            } else {
                p[0]
            }
        })
        .collect()
}

/// Variance of the 4-neighbour Laplacian of the grey image (interior pixels): high for sharp
/// frames, low for blurred ones.
pub fn laplacian_variance(img: &ImageF32) -> f64 {
    let (w, h) = (img.width as usize, img.height as usize);
    if w < 3 || h < 3 {
        return 0.0;
    }
    let g = grey(img);
    let (mut s, mut s2, mut n) = (0.0f64, 0.0f64, 0.0f64);
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let l = (g[i - 1] + g[i + 1] + g[i - w] + g[i + w] - 4.0 * g[i]) as f64;
            s += l;
            s2 += l * l;
            n += 1.0;
        }
    }
    s2 / n - (s / n) * (s / n)
}

/// Immerkær's fast noise estimate (σ of additive noise, grey levels in [0,1]): the mean
/// absolute response to the difference of two Laplacians, which cancels linear structure.
pub fn noise_sigma(img: &ImageF32) -> f64 {
    let (w, h) = (img.width as usize, img.height as usize);
    if w < 3 || h < 3 {
        return 0.0;
    }
    let g = grey(img);
    const K: [[f32; 3]; 3] = [[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]];
    let mut s = 0.0f64;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let mut acc = 0.0f32;
            for (dy, row) in K.iter().enumerate() {
                for (dx, k) in row.iter().enumerate() {
                    acc += k * g[(y + dy - 1) * w + x + dx - 1];
                }
            }
            s += acc.abs() as f64;
        }
    }
    (std::f64::consts::FRAC_PI_2).sqrt() * s / (6.0 * ((w - 2) * (h - 2)) as f64)
}

/// Quality of one training frame.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct FrameQuality {
    pub name: String,
    pub laplacian_var: f64,
    pub noise_sigma: f64,
    /// Mean residual outside the dynamic mask (against the background estimate).
    pub residual_outside: f64,
    /// Share of the frame inside the dynamic mask.
    pub masked_share: f64,
    /// Weighted score in [0, 1] (relative to the frame's camera group).
    pub score: f64,
    pub kept: bool,
}

fn median_f64(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Scores every training frame and marks those to keep.
pub fn score_frames(ds: &Dataset, dm: &DynamicMasks, opts: &DynamicOptions) -> Vec<FrameQuality> {
    let mut q: Vec<FrameQuality> = ds
        .train
        .par_iter()
        .enumerate()
        .map(|(i, v)| {
            let img = v.composited(ds.background);
            let m = &dm.masks[i];
            let (mut s, mut n) = (0.0f64, 0usize);
            for (r, mv) in dm.residuals[i].data.iter().zip(&m.data) {
                if *mv <= 0.5 {
                    s += *r as f64;
                    n += 1;
                }
            }
            FrameQuality {
                name: v.name.clone(),
                laplacian_var: laplacian_variance(&img),
                noise_sigma: noise_sigma(&img),
                residual_outside: s / n.max(1) as f64,
                masked_share: 1.0 - n as f64 / m.data.len().max(1) as f64,
                score: 0.0,
                kept: true,
            }
        })
        .collect();
    let all: Vec<usize> = (0..q.len()).collect();
    for g in camera_groups(&ds.train) {
        // A camera with a single frame is compared with all frames.
        let refs = if g.len() >= 2 { &g } else { &all };
        let med_sharp = median_f64(refs.iter().map(|&i| q[i].laplacian_var).collect());
        let med_noise = median_f64(refs.iter().map(|&i| q[i].noise_sigma).collect());
        let med_res = median_f64(refs.iter().map(|&i| q[i].residual_outside).collect());
        for &i in &g {
            let f = &q[i];
            let ratio = |num: f64, den: f64| if den > 0.0 { (num / den).min(1.0) } else { 1.0 };
            let s_sharp = ratio(f.laplacian_var, med_sharp);
            let s_noise = ratio(med_noise, f.noise_sigma);
            let s_cons = ratio(
                med_res.max(RESIDUAL_FLOOR),
                f.residual_outside.max(RESIDUAL_FLOOR),
            );
            let s_free = 1.0 - f.masked_share;
            let w = SCORE_WEIGHTS;
            q[i].score = w[0] * s_sharp + w[1] * s_noise + w[2] * s_cons + w[3] * s_free;
        }
    }
    if opts.min_score_ratio > 0.0 {
        let med = median_f64(q.iter().map(|f| f.score).collect());
        for f in &mut q {
            f.kept = f.score >= opts.min_score_ratio * med;
        }
    }
    q
}

/// Evaluation masks of held-out views: every position the moving objects take in any training
/// frame, seen from the test camera (true masks of the training frames back-projected through
/// their depth, splatted into the view and kept where not behind its static surface), united
/// with the view's own true mask. Views without the needed data fall back to their own mask.
pub fn swept_masks(ds: &Dataset) -> Vec<ImageF32> {
    let mut cloud: Vec<DVec3> = Vec::new();
    for v in &ds.train {
        let (Some(m), Some(d)) = (&v.dynamic_mask, &v.depth_m) else {
            continue;
        };
        let cam = &v.camera;
        for y in 0..cam.height {
            for x in 0..cam.width {
                let z = d.get(x, y, 0) as f64;
                if m.get(x, y, 0) <= 0.5 || z <= 0.0 {
                    continue;
                }
                if let Some(r) = cam.ray(x as f64, y as f64) {
                    cloud.push(r.origin + r.dir * (z / r.z_per_t));
                }
            }
        }
    }
    ds.test
        .par_iter()
        .map(|v| {
            let cam = &v.camera;
            let mut m = v
                .dynamic_mask
                .clone()
                .unwrap_or_else(|| ImageF32::new(cam.width, cam.height, 1));
            let Some(depth) = v.clean_depth_m.as_ref().or(v.depth_m.as_ref()) else {
                return m;
            };
            let mut splat = ImageF32::new(cam.width, cam.height, 1);
            for p in &cloud {
                let Some((q, z)) = cam.project(*p) else {
                    continue;
                };
                if !cam.in_image(q) || z <= 0.0 {
                    continue;
                }
                let (x, y) = (q[0].round() as u32, q[1].round() as u32);
                let zs = depth.get(x, y, 0) as f64;
                if zs <= 0.0 || z <= zs + SPLAT_OCCLUSION_TOL_M {
                    splat.set(x, y, 0, 1.0);
                }
            }
            let closed = erode(&dilate(&splat, SPLAT_CLOSE_PX), SPLAT_CLOSE_PX);
            for (o, s) in m.data.iter_mut().zip(&closed.data) {
                *o = o.max(*s);
            }
            m
        })
        .collect()
}

/// Mean IoU of predicted masks against the frames' true masks (frames where either is
/// non-empty); `None` without truth.
pub fn mean_iou(views: &[View], masks: &[ImageF32]) -> Option<f64> {
    let mut v = Vec::new();
    for (view, m) in views.iter().zip(masks) {
        let Some(gt) = &view.dynamic_mask else {
            continue;
        };
        let any = |im: &ImageF32| im.data.iter().any(|&x| x > 0.5);
        if any(gt) || any(m) {
            v.push(iou(m, gt));
        }
    }
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The dataset restricted to the kept training frames.
pub fn select_frames(ds: &Dataset, keep: &[bool]) -> Dataset {
    Dataset {
        train: ds
            .train
            .iter()
            .zip(keep)
            .filter(|(_, &k)| k)
            .map(|(v, _)| v.clone())
            .collect(),
        ..ds.clone()
    }
}

/// Trains the final field on the kept frames with the dynamic masks excluded or inpainted.
pub fn train_dynamic_removal(
    ds: &Dataset,
    dm: &DynamicMasks,
    keep: &[bool],
    train: &TrainConfig,
    fill: DynamicFill,
    inpainter: &dyn Inpainter,
) -> Result<Trainer> {
    let sel = select_frames(ds, keep);
    let masks: Vec<ImageF32> = dm
        .masks
        .iter()
        .zip(keep)
        .filter(|(_, &k)| k)
        .map(|(m, _)| m.clone())
        .collect();
    match fill {
        DynamicFill::Exclude => {
            let views = sel
                .train
                .iter()
                .zip(&masks)
                .map(|(v, m)| {
                    let mut tv = TrainView::from_view(v);
                    apply_exclusion(&mut tv, m);
                    tv
                })
                .collect();
            let mut tr = Trainer::new(train.clone(), sel.scene_box, views, sel.background);
            for _ in 0..train.steps {
                tr.train_step();
            }
            Ok(tr)
        }
        DynamicFill::Inpaint => {
            let inpainted = sel
                .train
                .par_iter()
                .zip(&masks)
                .map(|(v, m)| {
                    inpainter.inpaint(&v.composited(sel.background), v.depth_m.as_ref(), m)
                })
                .collect::<Result<Vec<_>>>()?;
            let prep = Prepared {
                train_masks: masks,
                test_masks: Vec::new(),
                inpainted,
            };
            let cfg = RemovalConfig {
                train: train.clone(),
                // The dynamic bench's figures were measured with per-view selection alone; the
                // per-pixel check is tuned and measured on static-object removal only.
                multiview_check: false,
                ..Default::default()
            };
            Ok(train_removal(&sel, &prep, &cfg, RemovalMode::ViewSelection).0)
        }
    }
}

/// Trains on every frame as captured (the baseline the dynamic handling must beat).
pub fn train_naive(ds: &Dataset, train: &TrainConfig) -> Trainer {
    let views = ds.train.iter().map(TrainView::from_view).collect();
    let mut tr = Trainer::new(train.clone(), ds.scene_box, views, ds.background);
    for _ in 0..train.steps {
        tr.train_step();
    }
    tr
}

/// Scores a trained field's test renders against the static ground truth inside `eval_masks`.
pub fn score_field(tr: &Trainer, ds: &Dataset, eval_masks: &[ImageF32]) -> Result<RemovalMetrics> {
    let preds: Vec<(ImageF32, Option<ImageF32>)> = ds
        .test
        .iter()
        .map(|v| {
            let r: Rendered = tr.render(&v.camera, ds.background);
            (r.rgb, Some(r.depth_m))
        })
        .collect();
    score(&ds.test, &preds, eval_masks)
}

/// The dynamic-object comparison reported by `parallax bench recon` and `parallax recon
/// --remove-dynamic`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct DynamicReport {
    /// Masked PSNR (dB) of the field trained on all frames as captured.
    pub naive_db: Option<f64>,
    /// Masked PSNR (dB) with dynamic masks and quality selection (the configured fill).
    pub masked_db: Option<f64>,
    /// Mean IoU of the detected masks (before growth) against the true moving-object masks.
    pub iou: Option<f64>,
    /// Same, of the grown masks used for training.
    pub iou_grown: Option<f64>,
    pub naive: RemovalMetrics,
    pub masked: RemovalMetrics,
    pub fill: Option<DynamicFill>,
    /// Mask method asked for.
    pub method: Option<MaskMethod>,
    /// Frames per mask method.
    pub temporal_frames: usize,
    pub field_residual_frames: usize,
    pub frames_kept: usize,
    pub frames_total: usize,
    pub dropped: Vec<String>,
    pub quality: Vec<FrameQuality>,
    pub steps: usize,
    pub train_secs_naive: f64,
    pub train_secs_masked: f64,
    pub mask_secs: f64,
}

/// Everything `run_dynamic` produced.
pub struct DynamicRun {
    pub report: DynamicReport,
    pub masks: DynamicMasks,
    pub field: Trainer,
    /// Held-out renders of the final field.
    pub renders: Vec<Rendered>,
    pub eval_masks: Vec<ImageF32>,
}

/// The whole dynamic pipeline on `ds`: masks, quality selection, final training, and (when the
/// test views have static ground truth) scores of it and, with `naive`, of a field trained on
/// all frames as captured.
pub fn run_dynamic(
    ds: &Dataset,
    train: &TrainConfig,
    opts: &DynamicOptions,
    inpainter: &dyn Inpainter,
    naive: bool,
    log: &dyn Fn(&str),
) -> Result<DynamicRun> {
    use std::time::Instant;
    let mut report = DynamicReport {
        fill: Some(opts.fill),
        method: Some(opts.method),
        steps: train.steps,
        frames_total: ds.train.len(),
        ..Default::default()
    };
    let has_gt = !ds.test.is_empty() && ds.test.iter().all(|v| v.clean_rgb.is_some());
    let eval_masks = if has_gt { swept_masks(ds) } else { Vec::new() };
    if naive && has_gt {
        log("dynamic: naive training on every frame");
        let t0 = Instant::now();
        let tr = train_naive(ds, train);
        report.train_secs_naive = t0.elapsed().as_secs_f64();
        report.naive = score_field(&tr, ds, &eval_masks)?;
        report.naive_db = report.naive.psnr_masked_db;
    }
    log("dynamic: masks");
    let t0 = Instant::now();
    let dm = detect_dynamic(ds, opts);
    let quality = score_frames(ds, &dm, opts);
    report.mask_secs = t0.elapsed().as_secs_f64();
    report.iou = mean_iou(&ds.train, &dm.detected);
    report.iou_grown = mean_iou(&ds.train, &dm.masks);
    report.temporal_frames = dm
        .method
        .iter()
        .filter(|m| **m == MaskMethod::Temporal)
        .count();
    report.field_residual_frames = ds.train.len() - report.temporal_frames;
    let keep: Vec<bool> = quality.iter().map(|q| q.kept).collect();
    report.frames_kept = keep.iter().filter(|k| **k).count();
    report.dropped = quality
        .iter()
        .filter(|q| !q.kept)
        .map(|q| q.name.clone())
        .collect();
    report.quality = quality;
    log(&format!(
        "dynamic: IoU {:?}, {} of {} frames kept; training ({:?})",
        report.iou, report.frames_kept, report.frames_total, opts.fill
    ));
    let t0 = Instant::now();
    let tr = train_dynamic_removal(ds, &dm, &keep, train, opts.fill, inpainter)?;
    report.train_secs_masked = t0.elapsed().as_secs_f64();
    let renders: Vec<Rendered> = ds
        .test
        .iter()
        .map(|v| tr.render(&v.camera, ds.background))
        .collect();
    if has_gt {
        let preds: Vec<_> = renders
            .iter()
            .map(|r| (r.rgb.clone(), Some(r.depth_m.clone())))
            .collect();
        report.masked = score(&ds.test, &preds, &eval_masks)?;
        report.masked_db = report.masked.psnr_masked_db;
    }
    Ok(DynamicRun {
        report,
        masks: dm,
        field: tr,
        renders,
        eval_masks,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{ProceduralScene, SceneOptions};

    fn dynamic_ds(size: u32, cams: usize, times: usize, blur_every: usize) -> Dataset {
        ProceduralScene::new(0)
            .dataset(&SceneOptions {
                width: size,
                height: size,
                train_views: cams,
                test_views: 2,
                supersample: 1,
                times,
                with_moving: true,
                blur_every,
                ..Default::default()
            })
            .unwrap()
    }

    /// Temporal-median masks on noise-free 48² frames: the detected (ungrown) masks overlap
    /// the true silhouettes (centre-ray hits) this well; the cube is ~6 px across, so a
    /// 1-px disagreement along part of its border costs ~20 %.
    const MIN_TEMPORAL_IOU: f64 = 0.7;

    /// Field-residual masks at 32² (cube ~4 px): the field's own errors along texture edges
    /// and the cube's soft border keep the overlap lower than the temporal median's.
    const MIN_FIELD_IOU: f64 = 0.4;

    #[test]
    fn temporal_masks_find_the_moving_cube() {
        let ds = dynamic_ds(48, 4, 5, 0);
        assert_eq!(ds.train.len(), 20);
        let opts = DynamicOptions {
            method: MaskMethod::Temporal,
            ..Default::default()
        };
        let dm = detect_dynamic(&ds, &opts);
        assert!(dm.method.iter().all(|m| *m == MaskMethod::Temporal));
        let iou = mean_iou(&ds.train, &dm.detected).unwrap();
        assert!(iou >= MIN_TEMPORAL_IOU, "IoU {iou} < {MIN_TEMPORAL_IOU}");
        // The static scene never moves: no false positives far from the object.
        for (v, m) in ds.train.iter().zip(&dm.masks) {
            let near = dilate(v.dynamic_mask.as_ref().unwrap(), 3);
            let stray = m
                .data
                .iter()
                .zip(&near.data)
                .filter(|(m, n)| **m > 0.5 && **n < 0.5)
                .count();
            assert_eq!(
                stray, 0,
                "{}: {stray} mask pixels far from the object",
                v.name
            );
        }
    }

    /// The moving cube must cost a field trained on the frames as captured at least this much
    /// inside the swept region, against a field trained on object-free frames (measured 1.4 dB,
    /// mean of 3 seeds, at 32², 3 framesets: the cube is in a third of the frames) ...
    const MIN_GHOST_COST_DB: f64 = 1.0;
    /// ... and the dynamic handling must win back at least this share of it (measured 61 %,
    /// mean of 3 seeds; the detected masks reach 97 % of what the true masks give).
    const MIN_RECOVERED_SHARE: f64 = 0.5;

    /// Training seeds whose figures are averaged: one 400-step run on 32² views varies by
    /// ±0.5 dB inside the swept region from its random rays alone (seeds 0, 1, 2: masked 20.35,
    /// 21.53, 21.34 dB), more than the gain being tested.
    const SEEDS: [u64; 3] = [0, 1, 2];

    #[test]
    fn dynamic_removal_beats_naive_training() {
        let ds = dynamic_ds(32, 12, 3, 0);
        // The same cameras without the moving object: the ceiling of any removal.
        let clean = ProceduralScene::new(0)
            .dataset(&SceneOptions {
                width: 32,
                height: 32,
                train_views: 12,
                test_views: 2,
                supersample: 1,
                times: 3,
                ..Default::default()
            })
            .unwrap();
        let mut clean_test = ds.clone();
        clean_test.train = clean.train;
        let inp = crate::inpaint::PatchMatchInpainter::default();
        let (mut naive, mut masked, mut ceiling) = (0.0, 0.0, 0.0);
        let mut last = None;
        for seed in SEEDS {
            let train = TrainConfig {
                grid_res: 32,
                coarse_res: 16,
                upsample_steps: vec![60],
                steps: 400,
                batch_rays: 2048,
                seed,
                ..Default::default()
            };
            let run =
                run_dynamic(&ds, &train, &DynamicOptions::default(), &inp, true, &|_| {}).unwrap();
            let c = score_field(&train_naive(&clean_test, &train), &ds, &run.eval_masks)
                .unwrap()
                .psnr_masked_db
                .unwrap();
            let (n, m) = (run.report.naive_db.unwrap(), run.report.masked_db.unwrap());
            eprintln!("seed {seed}: naive {n:.2} / masked {m:.2} / object-free {c:.2} dB");
            naive += n / SEEDS.len() as f64;
            masked += m / SEEDS.len() as f64;
            ceiling += c / SEEDS.len() as f64;
            last = Some(run);
        }
        let run = last.unwrap();
        let r = &run.report;
        eprintln!(
            "mean: naive {naive:.2} / masked {masked:.2} / object-free {ceiling:.2} dB, IoU {:?}",
            r.iou
        );
        assert!(
            ceiling - naive >= MIN_GHOST_COST_DB,
            "the moving object costs the naive field only {:.2} dB",
            ceiling - naive
        );
        let share = (masked - naive) / (ceiling - naive);
        assert!(
            share >= MIN_RECOVERED_SHARE,
            "masked {masked:.2} dB vs naive {naive:.2} dB, object-free {ceiling:.2} dB: recovered {share:.2} < {MIN_RECOVERED_SHARE}"
        );
        assert_eq!(r.temporal_frames, 36);
        assert!(run
            .eval_masks
            .iter()
            .all(|m| m.data.iter().any(|&x| x > 0.5)));
    }

    #[test]
    fn field_residual_masks_find_the_moving_cube() {
        // No temporal stacks used: a robust (Cauchy) field is the background estimate.
        let ds = dynamic_ds(32, 12, 3, 0);
        let opts = DynamicOptions {
            method: MaskMethod::FieldResidual,
            robust_train: TrainConfig {
                grid_res: 32,
                coarse_res: 16,
                upsample_steps: vec![60],
                steps: 300,
                batch_rays: 2048,
                robust_c: ROBUST_C,
                ..Default::default()
            },
            ..Default::default()
        };
        let dm = detect_dynamic(&ds, &opts);
        assert!(dm.method.iter().all(|m| *m == MaskMethod::FieldResidual));
        let iou = mean_iou(&ds.train, &dm.detected).unwrap();
        eprintln!("field-residual IoU {iou:.3}");
        assert!(iou >= MIN_FIELD_IOU, "IoU {iou} < {MIN_FIELD_IOU}");
    }

    #[test]
    fn quality_selection_drops_shaken_frames() {
        // 3 cameras × 4 times, every 4th frame shaken (frames 2, 6, 10).
        let ds = dynamic_ds(32, 3, 4, 4);
        let dm = detect_dynamic(
            &ds,
            &DynamicOptions {
                method: MaskMethod::Temporal,
                ..Default::default()
            },
        );
        let q = score_frames(&ds, &dm, &DynamicOptions::default());
        let dropped: Vec<usize> = (0..q.len()).filter(|&i| !q[i].kept).collect();
        assert_eq!(
            dropped,
            vec![2, 6, 10],
            "scores {:?}",
            q.iter().map(|f| f.score).collect::<Vec<_>>()
        );
    }

    /// Immerkær's estimator on 38 × 28 interior pixels: ~4 % standard error.
    const NOISE_EST_TOL: f64 = 0.15;

    #[test]
    fn sharpness_and_noise_measures_respond() {
        // Immerkær's estimate is exact for noise on linear structure (the kernel cancels it).
        let mut ramp = ImageF32::new(40, 30, 3);
        for (i, v) in ramp.data.iter_mut().enumerate() {
            let (x, y) = ((i / 3) % 40, (i / 3) / 40);
            *v = 0.2 + 0.01 * x as f32 + 0.005 * y as f32;
        }
        assert!(
            noise_sigma(&ramp) < 1e-5,
            "ramp noise {}",
            noise_sigma(&ramp)
        );
        let mut rng = parallax_core::Rng::new(7);
        let sigma = 0.05;
        let mut noisy = ramp.clone();
        for px in noisy.data.chunks_exact_mut(3) {
            // Same noise in every channel: the grey image carries σ unchanged.
            let e = (sigma * rng.normal()) as f32;
            px.iter_mut().for_each(|v| *v += e);
        }
        let est = noise_sigma(&noisy);
        assert!(
            (est - sigma).abs() < NOISE_EST_TOL * sigma,
            "noise estimate {est} vs σ {sigma}"
        );
        let ds = dynamic_ds(32, 1, 1, 0);
        let img = ds.train[0].composited([1.0; 3]);
        // 3×3 box blur of the colour image.
        let blurred = {
            let (w, h) = (img.width as usize, img.height as usize);
            let mut b = img.clone();
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    for c in 0..3 {
                        let mut s = 0.0;
                        for dy in 0..3 {
                            for dx in 0..3 {
                                s += img.data[((y + dy - 1) * w + x + dx - 1) * 3 + c];
                            }
                        }
                        b.data[(y * w + x) * 3 + c] = s / 9.0;
                    }
                }
            }
            b
        };
        assert!(
            laplacian_variance(&blurred) < 0.5 * laplacian_variance(&img),
            "blur did not lower the Laplacian variance"
        );
    }
}
