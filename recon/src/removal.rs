//! Object removal (Weder et al., "Removing Objects From Neural Radiance Fields"): masks from a
//! 3-D box (or user masks), per-view RGB-D inpainting, and a radiance field trained with the
//! inpainted pixels either from all views (ablation) or with confidence-based view
//! selection: per-view uncertainty `u_n` trained through the view-independent MV colour,
//! inpainted pixels weighted by `e^{-u_n}`, and rounds that drop the views whose confidence is
//! below the median from the inpainted set P (they keep supervising their unmasked pixels).
//!
//! Optionally, beyond the paper ([`RemovalConfig::multiview_check`], off by default): every
//! inpainted pixel's surface point is checked against the other training views
//! ([`multiview_check`]). Pixels no other view sees (the floor under the object) are exempt
//! from the median drops — selection exists to let real observations win over inconsistent
//! inpaintings, and there are none there, so all inpaintings are averaged.
//!
//! After each round the paper retrains from scratch on the updated P ([`RoundStart::Restart`]:
//! each selection round trains a fresh field for `round_steps`, then the final field trains
//! `steps` from scratch on the final P). [`RoundStart::Continue`] instead keeps training the
//! same field (and optimiser state) across rounds: cheaper, but what the dropped inpaintings
//! taught the field in the first round has to be unlearned.

use parallax_core::ImageF32;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::{Aabb, Dataset, View};
use crate::error::{ReconError, Result};
use crate::inpaint::Inpainter;
use crate::masks::{refined_box_masks, MaskOptions};
use crate::metrics::{depth_errors, mean, psnr, ssim};
use crate::train::{Rendered, TrainConfig, TrainView, Trainer};

/// How the inpainted pixels supervise the field.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RemovalMode {
    /// Every view's inpainting supervises its masked pixels (ablation (b)).
    AllViews,
    /// Confidence-based view selection (method (c)).
    ViewSelection,
}

/// What training does after a selection round.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoundStart {
    /// Keep training the same field: `steps` in all, split evenly over the rounds.
    Continue,
    /// Retrain from scratch after every round (Weder et al.): `rounds` fields of
    /// `round_steps` estimate the confidences, then the final field trains `steps`.
    Restart,
}

// Loss weights and multi-view options below were chosen on a tuning capture of the simulator
// room (the orbit with 7 rig positions: other poses and other held-out views than the 8-position
// orbit the removal goal is measured on), never on the goal's test views. Masked PSNR of (c)
// there (`cargo test --release --test recon_removal_tune -- --ignored --nocapture` with its
// `TUNE_*` overrides; (a) 30.34 dB). Without the check: λ_depth 0.1 / λ_dist 1e-3 (the earlier
// defaults) 33.29 (seed 1: 32.62); λ_depth 0.3: 33.51; λ_dist 1e-2: 33.73; both: 34.41 (seed 1:
// 34.23); 3 rounds (earlier λ): 33.33. With the check, unseen pixels in every round, both λ:
// 34.45 (seeds 1, 2: 34.23, 34.03; (b) 33.20); λ_depth 1.0: 33.59; one round: 34.26; dropping
// contradicted pixels too: 33.47; observed colour on seen pixels too: 32.30 (it reproduces the
// removed object's cast shadow, which the object-free truth lacks, most faithfully). The check
// ties overall (unseen part +1.0 dB, seen part −0.1 to −0.8 dB), so it stays an option and the
// published per-view selection is the default.

/// Depth-loss weight of removal: the inpainted depth carves the object's volume, which no
/// observed ray crosses (0.1 left floaters there: masked depth L1 0.23 vs 0.14 m).
pub const REMOVAL_LAMBDA_DEPTH: f32 = 0.3;
/// Distortion-loss weight of removal: concentrates each ray's weight on one surface, so the
/// inpainted rays through the object's volume do not smear colour over it.
pub const REMOVAL_LAMBDA_DIST: f32 = 1e-2;

/// Options of the removal pipeline.
#[derive(Clone, Debug)]
pub struct RemovalConfig {
    pub train: TrainConfig,
    /// Rounds that drop below-median-confidence views from P.
    pub rounds: usize,
    pub round_start: RoundStart,
    /// Steps of each selection round's field with [`RoundStart::Restart`].
    pub round_steps: usize,
    pub mask: MaskOptions,
    /// With view selection: check every inpainted pixel's surface point (through its inpainted
    /// depth) against the other training views' observed depth (see [`multiview_check`]).
    pub multiview_check: bool,
    /// With the check: `Seen` pixels take the seeing views' colour (else they stay inpainted
    /// and selectable). Off by default (see the tuning note above).
    pub multiview_colour: bool,
    /// With the check: `Contradicted` pixels stop supervising. Off by default.
    pub multiview_drop_contradicted: bool,
    /// With the check: `Unseen` pixels supervise in every round, whatever their view's
    /// confidence: no view can contradict them, and dropping them only leaves fewer
    /// inpaintings to average where nothing else is known (the floor under the object).
    pub multiview_unseen_always: bool,
}

impl Default for RemovalConfig {
    fn default() -> Self {
        RemovalConfig {
            train: TrainConfig {
                lambda_depth: REMOVAL_LAMBDA_DEPTH,
                lambda_dist: REMOVAL_LAMBDA_DIST,
                ..Default::default()
            },
            rounds: 2,
            round_start: RoundStart::Continue,
            round_steps: 300,
            mask: MaskOptions::default(),
            multiview_check: false,
            multiview_colour: false,
            multiview_drop_contradicted: false,
            multiview_unseen_always: true,
        }
    }
}

/// Masks and inpaintings of a dataset.
#[derive(Clone, Debug)]
pub struct Prepared {
    pub train_masks: Vec<ImageF32>,
    pub test_masks: Vec<ImageF32>,
    /// Per training view: inpainted colour (on the dataset background) and depth.
    pub inpainted: Vec<(ImageF32, Option<ImageF32>)>,
}

/// Object masks: refined box masks when a box is given, else the views' user masks.
pub fn object_masks(
    views: &[View],
    bx: Option<&Aabb>,
    opts: &MaskOptions,
) -> Result<Vec<ImageF32>> {
    if let Some(bx) = bx {
        return Ok(refined_box_masks(views, bx, opts));
    }
    views
        .iter()
        .map(|v| {
            v.object_mask.clone().ok_or_else(|| {
                ReconError::Config(format!(
                    "view {}: no removal box and no parallax_object_mask_path",
                    v.name
                ))
            })
        })
        .collect()
}

/// Computes masks for all views and inpaints every training view.
pub fn prepare(
    ds: &Dataset,
    bx: Option<&Aabb>,
    inpainter: &dyn Inpainter,
    opts: &MaskOptions,
) -> Result<Prepared> {
    let train_masks = object_masks(&ds.train, bx, opts)?;
    let test_masks = object_masks(&ds.test, bx, opts)?;
    let inpainted = ds
        .train
        .par_iter()
        .zip(&train_masks)
        .map(|(v, m)| inpainter.inpaint(&v.composited(ds.background), v.depth_m.as_ref(), m))
        .collect::<Result<Vec<_>>>()?;
    Ok(Prepared {
        train_masks,
        test_masks,
        inpainted,
    })
}

/// Training views whose masked pixels carry the inpainted colour and depth.
pub fn removal_train_views(ds: &Dataset, prep: &Prepared) -> Vec<TrainView> {
    ds.train
        .iter()
        .zip(&prep.train_masks)
        .zip(&prep.inpainted)
        .map(|((v, m), (rgb, depth))| {
            let mut tv = TrainView::from_view(v);
            let flags: Vec<bool> = m.data.iter().map(|&x| x > 0.5).collect();
            for (i, &f) in flags.iter().enumerate() {
                if !f {
                    continue;
                }
                tv.rgb_premul[3 * i..3 * i + 3].copy_from_slice(&rgb.data[3 * i..3 * i + 3]);
                if let (Some(dz), Some(d)) = (&mut tv.depth_z, depth) {
                    dz[i] = d.data[i];
                }
            }
            tv.inpainted = Some(flags);
            tv
        })
        .collect()
}

/// What the other training views say about an inpainted pixel's surface point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FillEvidence {
    /// No other view sees the point (it is hidden or masked everywhere else): only the
    /// inpainter knows what is there.
    Unseen,
    /// Another view observes a surface at the point's depth: the inpainted depth is confirmed
    /// and that view's observed colour replaces the inpainted one.
    Seen,
    /// Another view sees through the point (its observed surface lies well behind it): the
    /// inpainted depth is wrong.
    Contradicted,
}

/// Per training view and pixel: the multi-view evidence on its inpainting (`None` outside the
/// mask or without inpainted depth), and for `Seen` pixels the mean observed colour of the
/// views that see the point.
pub struct MultiviewEvidence {
    pub evidence: Vec<Vec<Option<FillEvidence>>>,
    pub observed_rgb: Vec<Vec<[f32; 3]>>,
}

/// Bilinear colour of a composited image at `q`, if its four taps are outside `mask`.
fn sample_unmasked(img: &ImageF32, mask: &ImageF32, q: [f64; 2]) -> Option<[f32; 3]> {
    let (w, h) = (img.width as i64, img.height as i64);
    let (x0, y0) = (q[0].floor() as i64, q[1].floor() as i64);
    let (fx, fy) = ((q[0] - x0 as f64) as f32, (q[1] - y0 as f64) as f32);
    let mut out = [0f32; 3];
    for (dx, dy, wt) in [
        (0, 0, (1.0 - fx) * (1.0 - fy)),
        (1, 0, fx * (1.0 - fy)),
        (0, 1, (1.0 - fx) * fy),
        (1, 1, fx * fy),
    ] {
        let (x, y) = (
            (x0 + dx).clamp(0, w - 1) as u32,
            (y0 + dy).clamp(0, h - 1) as u32,
        );
        if mask.get(x, y, 0) > 0.5 {
            return None;
        }
        for (c, o) in out.iter_mut().enumerate() {
            *o += wt * img.get(x, y, c as u32);
        }
    }
    Some(out)
}

/// Checks every inpainted pixel of every training view against the other views (Weder et al.
/// select whole views by confidence; this refines that per pixel where depth allows): its
/// surface point, through the inpainted depth, is projected into each other training view
/// with observed depth; where it lands outside that view's mask, the observed depth there
/// either agrees with the point's (within [`SEEN_DEPTH_REL_TOL`]: `Seen`), lies beyond it
/// (the view sees through the point: `Contradicted`, which wins), or in front (occluded: no
/// evidence).
pub fn multiview_check(ds: &Dataset, prep: &Prepared) -> MultiviewEvidence {
    let composited: Vec<ImageF32> = ds
        .train
        .iter()
        .map(|v| v.composited(ds.background))
        .collect();
    type Row = (Vec<Option<FillEvidence>>, Vec<[f32; 3]>);
    let rows: Vec<Row> = ds
        .train
        .par_iter()
        .enumerate()
        .map(|(n, v)| {
            let cam = &v.camera;
            let npx = (cam.width * cam.height) as usize;
            let mut ev = vec![None; npx];
            let mut rgb = vec![[0f32; 3]; npx];
            let (m, Some(depth)) = (&prep.train_masks[n], &prep.inpainted[n].1) else {
                return (ev, rgb);
            };
            for y in 0..cam.height {
                for x in 0..cam.width {
                    let i = (y * cam.width + x) as usize;
                    let z = depth.get(x, y, 0) as f64;
                    if m.data[i] <= 0.5 || z <= 0.0 {
                        continue;
                    }
                    let Some(r) = cam.ray(x as f64, y as f64) else {
                        continue;
                    };
                    let p = r.origin + r.dir * (z / r.z_per_t);
                    let (mut seen, mut acc, mut contradicted) = (0u32, [0f32; 3], false);
                    for (k, t) in ds.train.iter().enumerate() {
                        if k == n {
                            continue;
                        }
                        let Some(d) = &t.depth_m else { continue };
                        let Some((q, zc)) = t.camera.project(p) else {
                            continue;
                        };
                        if zc <= 0.0 || !t.camera.in_image(q) {
                            continue;
                        }
                        let (qx, qy) = (q[0].round() as u32, q[1].round() as u32);
                        let mk = &prep.train_masks[k];
                        let zo = d.get(qx, qy, 0) as f64;
                        if mk.get(qx, qy, 0) > 0.5 || zo <= 0.0 {
                            continue;
                        }
                        if zo > zc * (1.0 + SEEN_DEPTH_REL_TOL) {
                            contradicted = true;
                            break;
                        }
                        if zo >= zc * (1.0 - SEEN_DEPTH_REL_TOL) {
                            if let Some(c) = sample_unmasked(&composited[k], mk, q) {
                                seen += 1;
                                acc.iter_mut().zip(c).for_each(|(a, c)| *a += c);
                            }
                        }
                    }
                    ev[i] = Some(if contradicted {
                        FillEvidence::Contradicted
                    } else if seen > 0 {
                        rgb[i] = acc.map(|a| a / seen as f32);
                        FillEvidence::Seen
                    } else {
                        FillEvidence::Unseen
                    });
                }
            }
            (ev, rgb)
        })
        .collect();
    let (evidence, observed_rgb) = rows.into_iter().unzip();
    MultiviewEvidence {
        evidence,
        observed_rgb,
    }
}

/// Applies [`multiview_check`] to removal training views: `Seen` pixels become observed ones
/// (the seeing views' colour, the confirmed inpainted depth, full weight, in every round),
/// `Contradicted` ones stop supervising, `Unseen` ones stay inpainted.
pub fn apply_multiview_evidence(
    views: &mut [TrainView],
    mv: &MultiviewEvidence,
    cfg: &RemovalConfig,
) {
    for (n, tv) in views.iter_mut().enumerate() {
        let Some(flags) = &mut tv.inpainted else {
            continue;
        };
        let npx = flags.len();
        for (i, e) in mv.evidence[n].iter().enumerate() {
            match e {
                Some(FillEvidence::Seen) if cfg.multiview_colour => {
                    flags[i] = false;
                    tv.rgb_premul[3 * i..3 * i + 3].copy_from_slice(&mv.observed_rgb[n][i]);
                    if let Some(a) = &mut tv.alpha {
                        a[i] = 1.0;
                    }
                }
                Some(FillEvidence::Contradicted) if cfg.multiview_drop_contradicted => {
                    let valid = tv.valid.get_or_insert_with(|| vec![1.0; npx]);
                    valid[i] = 0.0;
                }
                Some(FillEvidence::Unseen) if cfg.multiview_unseen_always => {
                    let always = tv.fill_always.get_or_insert_with(|| vec![false; npx]);
                    always[i] = true;
                }
                _ => {}
            }
        }
    }
}

/// What happened during view selection.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SelectionLog {
    /// Per round: views kept in P (indices into the training views).
    pub kept: Vec<Vec<usize>>,
    /// Final per-view confidence `e^{-u_n}`.
    pub confidence: Vec<f32>,
}

/// Drops the views of P whose confidence `e^{-u_n}` is below the median of those in P with a
/// mask; returns the views left in P.
fn select_round(tr: &mut Trainer, has_mask: &[bool]) -> Vec<usize> {
    let mut conf: Vec<f32> = (0..tr.views.len())
        .filter(|&n| tr.in_p[n] && has_mask[n])
        .map(|n| (-tr.uncertainty[n]).exp())
        .collect();
    if !conf.is_empty() {
        conf.sort_by(|a, b| a.total_cmp(b));
        let median = conf[conf.len() / 2];
        for n in 0..tr.views.len() {
            if tr.in_p[n] && has_mask[n] && (-tr.uncertainty[n]).exp() < median {
                tr.in_p[n] = false;
            }
        }
    }
    (0..tr.views.len()).filter(|&n| tr.in_p[n]).collect()
}

/// Trains a field for removal (see [`RoundStart`] for how rounds proceed).
pub fn train_removal(
    ds: &Dataset,
    prep: &Prepared,
    cfg: &RemovalConfig,
    mode: RemovalMode,
) -> (Trainer, SelectionLog) {
    let (tr, log, _) = train_removal_logged(ds, prep, cfg, mode, None);
    (tr, log)
}

/// One point of a removal run's held-out curve.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RemovalCurvePoint {
    /// Training seconds so far, every round included, evaluation excluded.
    pub t_s: f64,
    /// Training steps so far, every round's field included.
    pub step: usize,
    /// What the evaluation returned: mean held-out PSNR outside the masks against the
    /// captured views (what the field reconstructs), dB.
    pub psnr: f64,
    /// Mean PSNR inside the masks against the object-free truth, when the dataset has it, dB.
    pub psnr_masked: Option<f64>,
}

/// Held-out evaluation along a removal run: `eval` scores the field being trained as
/// `(psnr, psnr_masked)` (see [`RemovalCurvePoint`]) every `every` steps and once at the end.
pub struct RemovalEval<'a> {
    pub every: usize,
    pub eval: &'a dyn Fn(&Trainer) -> (f64, Option<f64>),
}

/// Training time with evaluation left out.
struct TrainClock {
    start: std::time::Instant,
    paused_secs: f64,
}

impl TrainClock {
    fn secs(&self) -> f64 {
        self.start.elapsed().as_secs_f64() - self.paused_secs
    }
}

/// Evaluates `tr` when `step` (cumulative over rounds) is due or `last`.
fn log_point(
    ev: Option<&RemovalEval>,
    clock: &mut TrainClock,
    curve: &mut Vec<RemovalCurvePoint>,
    tr: &Trainer,
    step: usize,
    last: bool,
) {
    let Some(ev) = ev else { return };
    let due = ev.every > 0 && step > 0 && step.is_multiple_of(ev.every);
    if !(due || last) || curve.last().is_some_and(|p| p.step == step) {
        return;
    }
    let t_s = clock.secs();
    let e0 = std::time::Instant::now();
    let (psnr, psnr_masked) = (ev.eval)(tr);
    clock.paused_secs += e0.elapsed().as_secs_f64();
    curve.push(RemovalCurvePoint {
        t_s,
        step,
        psnr,
        psnr_masked,
    });
}

/// [`train_removal`] with a held-out curve: `eval` is called along the run on whichever field
/// is training (a selection round's or the final one), and returns the points in order.
pub fn train_removal_logged(
    ds: &Dataset,
    prep: &Prepared,
    cfg: &RemovalConfig,
    mode: RemovalMode,
    eval: Option<&RemovalEval>,
) -> (Trainer, SelectionLog, Vec<RemovalCurvePoint>) {
    let mut clock = TrainClock {
        start: std::time::Instant::now(),
        paused_secs: 0.0,
    };
    let mut curve = Vec::new();
    let mut done = 0usize;
    let mut tcfg = cfg.train.clone();
    tcfg.mv_branch = mode == RemovalMode::ViewSelection;
    let mut views = removal_train_views(ds, prep);
    let select = mode == RemovalMode::ViewSelection;
    if select && cfg.multiview_check {
        apply_multiview_evidence(&mut views, &multiview_check(ds, prep), cfg);
    }
    let new_trainer = |tcfg: TrainConfig, in_p: Option<&[bool]>| {
        let mut tr = Trainer::new(tcfg, ds.scene_box, views.clone(), ds.background);
        tr.confidence_weighting = select;
        if let Some(p) = in_p {
            tr.in_p.copy_from_slice(p);
        }
        tr
    };
    // Views with inpainted pixels left (after the multi-view check) take part in selection.
    let has_mask: Vec<bool> = views
        .iter()
        .map(|v| v.inpainted.as_ref().is_some_and(|f| f.iter().any(|&x| x)))
        .collect();
    let mut log = SelectionLog::default();
    let rounds = if select { cfg.rounds } else { 0 };
    if rounds > 0 && cfg.round_start == RoundStart::Restart {
        let mut in_p = vec![true; views.len()];
        let mut rcfg = tcfg.clone();
        let scale = cfg.round_steps as f64 / tcfg.steps.max(1) as f64;
        rcfg.steps = cfg.round_steps;
        rcfg.upsample_steps = tcfg
            .upsample_steps
            .iter()
            .map(|&s| (s as f64 * scale).round() as usize)
            .collect();
        for _ in 0..rounds {
            let mut tr = new_trainer(rcfg.clone(), Some(&in_p));
            for _ in 0..rcfg.steps {
                tr.train_step();
                done += 1;
                log_point(eval, &mut clock, &mut curve, &tr, done, false);
            }
            log.kept.push(select_round(&mut tr, &has_mask));
            in_p.copy_from_slice(&tr.in_p);
        }
        let mut tr = new_trainer(tcfg, Some(&in_p));
        for _ in 0..tr.cfg.steps {
            tr.train_step();
            done += 1;
            log_point(eval, &mut clock, &mut curve, &tr, done, false);
        }
        log_point(eval, &mut clock, &mut curve, &tr, done, true);
        log.confidence = tr.uncertainty.iter().map(|u| (-u).exp()).collect();
        return (tr, log, curve);
    }
    let mut tr = new_trainer(tcfg, None);
    let steps = tr.cfg.steps;
    let round_len = steps / (rounds + 1);
    for s in 0..steps {
        if rounds > 0 && s > 0 && s % round_len == 0 && s / round_len <= rounds {
            log.kept.push(select_round(&mut tr, &has_mask));
        }
        tr.train_step();
        done += 1;
        log_point(eval, &mut clock, &mut curve, &tr, done, false);
    }
    log_point(eval, &mut clock, &mut curve, &tr, done, true);
    log.confidence = tr.uncertainty.iter().map(|u| (-u).exp()).collect();
    (tr, log, curve)
}

/// Removal metrics against the object-free ground truth, averaged over views.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RemovalMetrics {
    pub psnr_masked_db: Option<f64>,
    pub psnr_full_db: Option<f64>,
    pub ssim_masked: Option<f64>,
    pub ssim_full: Option<f64>,
    pub depth_l1_masked_m: Option<f64>,
    pub depth_l2_masked_m: Option<f64>,
    pub depth_l1_full_m: Option<f64>,
    pub depth_l2_full_m: Option<f64>,
    pub views: usize,
}

/// Scores predicted colour/depth of `views` against their clean ground truth, full-frame and
/// inside `masks` (views without a mask pixel count only full-frame).
pub fn score(
    views: &[View],
    preds: &[(ImageF32, Option<ImageF32>)],
    masks: &[ImageF32],
) -> Result<RemovalMetrics> {
    let mut rows = Vec::new();
    for ((v, (rgb, depth)), m) in views.iter().zip(preds).zip(masks) {
        let gt = v.clean_rgb.as_ref().ok_or_else(|| {
            ReconError::Config(format!(
                "view {}: no clean ground truth (parallax_clean_file_path)",
                v.name
            ))
        })?;
        let has = m.data.iter().any(|&x| x > 0.5);
        let mm = has.then_some(m);
        let (dm, df) = match (depth, &v.clean_depth_m) {
            (Some(d), Some(g)) => (
                mm.and_then(|m| depth_errors(d, g, Some(m))),
                depth_errors(d, g, None),
            ),
            _ => (None, None),
        };
        rows.push((
            mm.and_then(|m| psnr(rgb, gt, Some(m))),
            psnr(rgb, gt, None),
            mm.and_then(|m| ssim(rgb, gt, Some(m))),
            ssim(rgb, gt, None),
            dm,
            df,
        ));
    }
    Ok(RemovalMetrics {
        psnr_masked_db: mean(rows.iter().map(|r| r.0)),
        psnr_full_db: mean(rows.iter().map(|r| r.1)),
        ssim_masked: mean(rows.iter().map(|r| r.2)),
        ssim_full: mean(rows.iter().map(|r| r.3)),
        depth_l1_masked_m: mean(rows.iter().map(|r| r.4.map(|e| e.l1_m))),
        depth_l2_masked_m: mean(rows.iter().map(|r| r.4.map(|e| e.l2_m))),
        depth_l1_full_m: mean(rows.iter().map(|r| r.5.map(|e| e.l1_m))),
        depth_l2_full_m: mean(rows.iter().map(|r| r.5.map(|e| e.l2_m))),
        views: views.len(),
    })
}

/// Renders the test views of a trained field.
pub fn render_test(tr: &Trainer, ds: &Dataset) -> Vec<Rendered> {
    ds.test
        .iter()
        .map(|v| tr.render(&v.camera, ds.background))
        .collect()
}

/// Depth agreement for "this training pixel sees that point": relative to the point's depth,
/// wide enough for the nearest-pixel lookup on a floor seen at a grazing angle at 64 px, far
/// tighter than the object's size (a point hidden by the object is ≥ 10 % nearer).
const SEEN_DEPTH_REL_TOL: f64 = 0.04;

/// Per test view: 1 where a masked pixel's object-free surface point (through the view's clean
/// depth) is seen unoccluded by at least one training view — its observed depth there agrees
/// with the point's. What a multi-view method can recover; the rest (the floor under the
/// object, background hidden from every camera) only an inpainter can fill. Without clean or
/// observed depth the view is all 0.
pub fn seen_from_other_views(ds: &Dataset, test_masks: &[ImageF32]) -> Vec<ImageF32> {
    ds.test
        .par_iter()
        .zip(test_masks)
        .map(|(v, m)| {
            let cam = &v.camera;
            let mut out = ImageF32::new(cam.width, cam.height, 1);
            let Some(clean) = &v.clean_depth_m else {
                return out;
            };
            for y in 0..cam.height {
                for x in 0..cam.width {
                    let z = clean.get(x, y, 0) as f64;
                    if m.get(x, y, 0) <= 0.5 || z <= 0.0 {
                        continue;
                    }
                    let Some(r) = cam.ray(x as f64, y as f64) else {
                        continue;
                    };
                    let p = r.origin + r.dir * (z / r.z_per_t);
                    let seen = ds.train.iter().any(|t| {
                        let Some(d) = &t.depth_m else { return false };
                        let Some((q, zc)) = t.camera.project(p) else {
                            return false;
                        };
                        if zc <= 0.0 || !t.camera.in_image(q) {
                            return false;
                        }
                        let (qx, qy) = (q[0].round() as u32, q[1].round() as u32);
                        let zo = d.get(qx, qy, 0) as f64;
                        zo > 0.0 && (zo - zc).abs() <= SEEN_DEPTH_REL_TOL * zc
                    });
                    if seen {
                        out.set(x, y, 0, 1.0);
                    }
                }
            }
            out
        })
        .collect()
}

/// A captured pixel darker than its object-free truth by more than this (mean over channels)
/// is in the removed object's shadow: well above the renderer's sampling noise at 4×4
/// supersampling (≲ 0.005 on a static surface), well below the shadow's depth in the room
/// (ambient vs lit: ≳ 0.05).
const SHADOW_MIN_DARKENING: f32 = 0.02;

/// Captured and object-free depth of a pixel showing the same surface agree to rounding (the
/// renderer's depth is exact); any part of the object in the pixel moves it by far more.
const SAME_SURFACE_REL_TOL: f64 = 1e-3;

/// Per test view: 1 where a masked pixel's object-free surface point is seen by some training
/// view (as in [`seen_from_other_views`]) but darker there than in that view's object-free
/// truth, in most of the views that see it: the removed object's cast shadow, which every
/// capture shows and no multi-view method can undo (the truth has no shadow). A diagnostic
/// of the ground truth; needs the training views' clean images.
pub fn shadowed_in_other_views(ds: &Dataset, test_masks: &[ImageF32]) -> Vec<ImageF32> {
    let captured: Vec<ImageF32> = ds
        .train
        .iter()
        .map(|v| v.composited(ds.background))
        .collect();
    ds.test
        .par_iter()
        .zip(test_masks)
        .map(|(v, m)| {
            let cam = &v.camera;
            let mut out = ImageF32::new(cam.width, cam.height, 1);
            let Some(clean) = &v.clean_depth_m else {
                return out;
            };
            for y in 0..cam.height {
                for x in 0..cam.width {
                    let z = clean.get(x, y, 0) as f64;
                    if m.get(x, y, 0) <= 0.5 || z <= 0.0 {
                        continue;
                    }
                    let Some(r) = cam.ray(x as f64, y as f64) else {
                        continue;
                    };
                    let p = r.origin + r.dir * (z / r.z_per_t);
                    let (mut seen, mut dark) = (0u32, 0u32);
                    for (t, img) in ds.train.iter().zip(&captured) {
                        let (Some(d), Some(gt), Some(gd)) =
                            (&t.depth_m, &t.clean_rgb, &t.clean_depth_m)
                        else {
                            continue;
                        };
                        let Some((q, zc)) = t.camera.project(p) else {
                            continue;
                        };
                        if zc <= 0.0 || !t.camera.in_image(q) {
                            continue;
                        }
                        let (qx, qy) = (q[0].round() as u32, q[1].round() as u32);
                        let zo = d.get(qx, qy, 0) as f64;
                        if zo <= 0.0 || (zo - zc).abs() > SEEN_DEPTH_REL_TOL * zc {
                            continue;
                        }
                        // The captured pixel must show the object-free surface itself, not the
                        // object's edge where it meets that surface at about the same depth.
                        let zg = gd.get(qx, qy, 0) as f64;
                        if (zo - zg).abs() > SAME_SURFACE_REL_TOL * zg {
                            continue;
                        }
                        seen += 1;
                        let darkening: f32 = (0..3)
                            .map(|c| gt.get(qx, qy, c) - img.get(qx, qy, c))
                            .sum::<f32>()
                            / 3.0;
                        if darkening > SHADOW_MIN_DARKENING {
                            dark += 1;
                        }
                    }
                    if seen > 0 && 2 * dark > seen {
                        out.set(x, y, 0, 1.0);
                    }
                }
            }
            out
        })
        .collect()
}

/// Baseline (a): inpaint each test view's own image inside its mask (no 3-D at all).
pub fn inpaint_only(
    ds: &Dataset,
    test_masks: &[ImageF32],
    inpainter: &dyn Inpainter,
) -> Result<Vec<(ImageF32, Option<ImageF32>)>> {
    ds.test
        .par_iter()
        .zip(test_masks)
        .map(|(v, m)| inpainter.inpaint(&v.composited(ds.background), v.depth_m.as_ref(), m))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inpaint::PatchMatchInpainter;
    use crate::scene::{ProceduralScene, SceneOptions};

    /// On the tiny scene, removal renders must beat the "object still there" image inside the
    /// mask by a wide margin (the object's colours are far from the floor's).
    const MIN_GAIN_OVER_OBJECT_DB: f64 = 3.0;

    /// Counts of (seen, contradicted, unseen) pixels and the mean absolute colour error of the
    /// seen pixels' observed colour against the object-free truth.
    fn evidence_counts(ds: &Dataset, prep: &Prepared) -> ([usize; 3], f64) {
        let mv = multiview_check(ds, prep);
        let (mut n, mut err, mut m) = ([0usize; 3], 0.0f64, 0usize);
        for (k, (ev, rgb)) in mv.evidence.iter().zip(&mv.observed_rgb).enumerate() {
            let gt = ds.train[k].clean_rgb.as_ref().unwrap();
            for (i, e) in ev.iter().enumerate() {
                match e {
                    Some(FillEvidence::Seen) => {
                        n[0] += 1;
                        for c in 0..3 {
                            err += (rgb[i][c] - gt.data[3 * i + c]).abs() as f64;
                            m += 1;
                        }
                    }
                    Some(FillEvidence::Contradicted) => n[1] += 1,
                    Some(FillEvidence::Unseen) => n[2] += 1,
                    None => {}
                }
            }
        }
        (n, err / m.max(1) as f64)
    }

    /// With the true background depth as the "inpainting", at most this share of the checked
    /// pixels may be contradicted (nearest-pixel depth lookups at silhouettes and grazing
    /// floor; measured 0.04 on this scene).
    const TRUE_DEPTH_MAX_CONTRADICTED: f64 = 0.08;
    /// Share of the checked pixels some other view sees in the 12-view ring (measured 0.58).
    const TRUE_DEPTH_MIN_SEEN: f64 = 0.5;
    /// Mean |colour error| of the seen pixels' reprojected colour: bilinear lookups of 32 px
    /// views of a textured, unshadowed scene (measured 0.035).
    const SEEN_COLOUR_MAX_ERR: f64 = 0.06;
    /// With depth 25 % too near, the point floats in front of what other views see: most
    /// checked pixels must be contradicted (measured 0.87).
    const NEAR_DEPTH_MIN_CONTRADICTED: f64 = 0.6;

    #[test]
    fn multiview_check_confirms_true_depth_and_rejects_wrong_depth() {
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 32,
            height: 32,
            train_views: 12,
            test_views: 1,
            with_removable: true,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        let bx = scene.removable_box().padded(0.01);
        let train_masks = object_masks(&ds.train, Some(&bx), &MaskOptions::default()).unwrap();
        let truth: Vec<_> = ds
            .train
            .iter()
            .map(|v| (v.clean_rgb.clone().unwrap(), v.clean_depth_m.clone()))
            .collect();
        let mut prep = Prepared {
            train_masks,
            test_masks: Vec::new(),
            inpainted: truth,
        };
        let (n, colour_err) = evidence_counts(&ds, &prep);
        let total = (n[0] + n[1] + n[2]).max(1) as f64;
        eprintln!("true depth: seen/contradicted/unseen {n:?}, seen colour error {colour_err:.4}");
        let contra = n[1] as f64 / total;
        assert!(
            contra <= TRUE_DEPTH_MAX_CONTRADICTED,
            "true depth contradicted in {contra:.3} of pixels > {TRUE_DEPTH_MAX_CONTRADICTED}"
        );
        let seen = n[0] as f64 / total;
        assert!(
            seen >= TRUE_DEPTH_MIN_SEEN,
            "seen share {seen:.3} < {TRUE_DEPTH_MIN_SEEN}"
        );
        assert!(
            colour_err <= SEEN_COLOUR_MAX_ERR,
            "seen colour error {colour_err:.4} > {SEEN_COLOUR_MAX_ERR}"
        );
        for (_, d) in prep.inpainted.iter_mut() {
            if let Some(d) = d {
                d.data.iter_mut().for_each(|z| *z *= 0.75);
            }
        }
        let (n, _) = evidence_counts(&ds, &prep);
        let total = (n[0] + n[1] + n[2]).max(1) as f64;
        eprintln!("near depth: seen/contradicted/unseen {n:?}");
        let contra = n[1] as f64 / total;
        assert!(
            contra >= NEAR_DEPTH_MIN_CONTRADICTED,
            "25 % near depth contradicted in only {contra:.3} of pixels < {NEAR_DEPTH_MIN_CONTRADICTED}"
        );
    }

    /// Each evaluation of the curve test sleeps this long; the curve's clock must leave it out.
    const EVAL_SLEEP: std::time::Duration = std::time::Duration::from_millis(30);

    #[test]
    fn removal_curve_follows_every_round_and_leaves_evaluation_out() {
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 16,
            height: 16,
            train_views: 6,
            test_views: 1,
            with_removable: true,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        let bx = scene.removable_box().padded(0.01);
        let prep = prepare(
            &ds,
            Some(&bx),
            &PatchMatchInpainter::default(),
            &MaskOptions::default(),
        )
        .unwrap();
        let eval_fn = |tr: &Trainer| {
            std::thread::sleep(EVAL_SLEEP);
            (tr.step as f64, Some(-(tr.step as f64)))
        };
        let ev = RemovalEval {
            every: 20,
            eval: &eval_fn,
        };
        for (start, want_steps, want_field_steps) in [
            (RoundStart::Continue, vec![20, 40, 60], vec![20, 40, 60]),
            // One 20-step round field, then the final field's 60 steps.
            (
                RoundStart::Restart,
                vec![20, 40, 60, 80],
                vec![20, 20, 40, 60],
            ),
        ] {
            let cfg = RemovalConfig {
                train: TrainConfig {
                    grid_res: 12,
                    coarse_res: 6,
                    upsample_steps: vec![30],
                    steps: 60,
                    batch_rays: 256,
                    ..Default::default()
                },
                rounds: 1,
                round_steps: 20,
                round_start: start,
                ..Default::default()
            };
            let t0 = std::time::Instant::now();
            let (tr, log, curve) =
                train_removal_logged(&ds, &prep, &cfg, RemovalMode::ViewSelection, Some(&ev));
            let total = t0.elapsed().as_secs_f64();
            assert_eq!(log.kept.len(), 1, "{start:?}");
            assert_eq!(tr.step, 60, "{start:?}");
            let steps: Vec<usize> = curve.iter().map(|p| p.step).collect();
            let field: Vec<usize> = curve.iter().map(|p| p.psnr as usize).collect();
            assert_eq!(steps, want_steps, "{start:?}: cumulative steps");
            assert_eq!(field, want_field_steps, "{start:?}: the field evaluated");
            assert!(curve.iter().all(|p| p.psnr_masked == Some(-p.psnr)));
            assert!(
                curve.windows(2).all(|w| w[0].t_s <= w[1].t_s),
                "{start:?}: {curve:?}"
            );
            // Every evaluation slept EVAL_SLEEP: the last point's training time leaves them out.
            let slept = curve.len() as f64 * EVAL_SLEEP.as_secs_f64();
            let last = curve.last().unwrap().t_s;
            assert!(
                last >= 0.0 && last <= total - slept,
                "{start:?}: t_s {last} vs run {total} - evaluations {slept}"
            );
        }
    }

    #[test]
    fn tiny_removal_pipeline_removes_the_object() {
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 24,
            height: 24,
            train_views: 12,
            test_views: 2,
            with_removable: true,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        let bx = scene.removable_box().padded(0.01);
        let inp = PatchMatchInpainter::default();
        let prep = prepare(&ds, Some(&bx), &inp, &MaskOptions::default()).unwrap();
        let cfg = RemovalConfig {
            train: TrainConfig {
                grid_res: 24,
                coarse_res: 12,
                upsample_steps: vec![40],
                steps: 120,
                batch_rays: 1024,
                lambda_depth: 0.1,
                ..Default::default()
            },
            rounds: 1,
            ..Default::default()
        };
        let (tr, log) = train_removal(&ds, &prep, &cfg, RemovalMode::ViewSelection);
        assert_eq!(log.kept.len(), 1);
        assert!(
            log.kept[0].len() < ds.train.len(),
            "no view dropped: {:?}",
            log.kept
        );
        let renders = render_test(&tr, &ds);
        let preds: Vec<_> = renders
            .iter()
            .map(|r| (r.rgb.clone(), Some(r.depth_m.clone())))
            .collect();
        let got = score(&ds.test, &preds, &prep.test_masks).unwrap();
        let with_obj: Vec<_> = ds
            .test
            .iter()
            .map(|v| (v.composited(ds.background), None))
            .collect();
        let base = score(&ds.test, &with_obj, &prep.test_masks).unwrap();
        let (g, b) = (got.psnr_masked_db.unwrap(), base.psnr_masked_db.unwrap());
        assert!(
            g >= b + MIN_GAIN_OVER_OBJECT_DB,
            "removal {g} dB vs object-present {b} dB"
        );
    }
}
