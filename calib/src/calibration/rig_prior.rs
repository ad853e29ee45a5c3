//! Rig-file priors: nominal `cam_from_rig` of every camera with its own mechanical tolerance,
//! turned into Gaussian priors in the solver's frame (camera 0 of the dataset), and the
//! tolerance check of the solved rig against the drawing.
//!
//! **Frames.** A rig file's nominal poses live in its own rig frame (camera 0, or "free", e.g.
//! a dome's centre). The solver's rig frame is the dataset's first camera, so each prior is
//! re-expressed as `cam_from_cam0 = cam_from_rig · cam0_from_rig⁻¹`, and its σ grows by camera
//! 0's own tolerance (rotation, and camera 0's rotation swinging the other centres about it).
//!
//! **Check.** The solved poses are aligned to the nominal ones by one rigid `rig_from_cam0`
//! (rotation averaged over cameras, translation the mean centre offset), refitted without the
//! worst camera while it is out of tolerance, so one displaced camera — camera 0 included — is
//! reported alone instead of shifting every other camera's error.

use glam::{DMat3, DQuat, DVec3};
use parallax_core::pose::{matrix_to_rodrigues, rodrigues_to_quat};
use parallax_core::Rt;
use serde::Serialize;

use super::{CalibError, ToleranceCheck};
use crate::dataset::Dataset;
use crate::problem::ExtrinsicPrior;

/// How a tolerance bounds the pose error.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ToleranceBound {
    /// FORMAT.md `rig_tolerance`: each Rodrigues component and each centre axis.
    PerComponent,
    /// Rig files (`tolerance = { rot_deg, trans_mm }`): rotation angle and centre distance.
    Norm,
}

/// One camera's nominal pose and mechanical tolerance.
#[derive(Clone, Debug)]
pub struct CameraPrior {
    /// Dataset camera id.
    pub id: i64,
    /// Nominal `cam_from_rig` in the prior's own rig frame.
    pub cam_from_rig: Rt,
    /// Rotation bound, degrees.
    pub rot_deg: f64,
    /// Camera-centre bound, millimetres.
    pub trans_mm: f64,
    pub bound: ToleranceBound,
}

/// Nominal poses with per-camera tolerances: what a rig file provides (`--rig`).
#[derive(Clone, Debug)]
pub struct RigPrior {
    pub cameras: Vec<CameraPrior>,
}

impl RigPrior {
    fn camera(&self, id: i64) -> Option<&CameraPrior> {
        self.cameras.iter().find(|c| c.id == id)
    }
}

/// A uniform error within ±a (per component, or within a ball of radius a) has per-axis σ at
/// most a/√3: the conservative Gaussian stand-in for a mechanical bound.
fn sigma_of_bound(a: f64) -> f64 {
    a / 3f64.sqrt()
}

fn centre(rt: &Rt) -> DVec3 {
    -(rt.rotation().transpose() * rt.translation())
}

/// Checks every prior names a dataset camera and that camera 0 (the solver's rig frame) has one.
pub(super) fn validate(ds: &Dataset, rp: &RigPrior) -> Result<(), CalibError> {
    for c in &rp.cameras {
        let pose = c.cam_from_rig.r.iter().chain(c.cam_from_rig.t.iter());
        if pose.clone().any(|v| !v.is_finite()) {
            return Err(CalibError::Failed(format!(
                "rig prior: camera {}: nominal pose {:?} / {:?} is not finite",
                c.id, c.cam_from_rig.r, c.cam_from_rig.t
            )));
        }
        if !(c.rot_deg.is_finite() && c.rot_deg > 0.0 && c.trans_mm.is_finite() && c.trans_mm > 0.0)
        {
            return Err(CalibError::Failed(format!(
                "rig prior: camera {}: tolerance ±{}° / ±{} mm must be positive finite numbers",
                c.id, c.rot_deg, c.trans_mm
            )));
        }
    }
    for c in &rp.cameras {
        if !ds.cameras.iter().any(|s| s.id == c.id) {
            return Err(CalibError::RigCamera(c.id));
        }
    }
    if let Some(c0) = ds.cameras.first() {
        if rp.camera(c0.id).is_none() {
            return Err(CalibError::Failed(format!(
                "rig prior has no pose for camera {}, the solver's rig frame: every other \
                 camera's prior is relative to it",
                c0.id
            )));
        }
    }
    Ok(())
}

/// Nominal `cam_from_cam0` of dataset camera `c` (camera 0 = the dataset's first camera).
pub(super) fn nominal_in_cam0(ds: &Dataset, rp: &RigPrior, c: usize) -> Option<Rt> {
    let p0 = rp.camera(ds.cameras.first()?.id)?;
    let pc = rp.camera(ds.cameras.get(c)?.id)?;
    Some(pc.cam_from_rig.compose(&p0.cam_from_rig.inverse()))
}

/// The solver prior of camera `c ≥ 1`, relative to camera 0.
pub(super) fn extrinsic_prior(ds: &Dataset, rp: &RigPrior, c: usize) -> Option<ExtrinsicPrior> {
    let p0 = rp.camera(ds.cameras.first()?.id)?;
    let pc = rp.camera(ds.cameras.get(c)?.id)?;
    let nominal = nominal_in_cam0(ds, rp, c)?;
    let s_rot0 = sigma_of_bound(p0.rot_deg.to_radians());
    let s_rotc = sigma_of_bound(pc.rot_deg.to_radians());
    let s_c0 = sigma_of_bound(p0.trans_mm * 1e-3);
    let s_cc = sigma_of_bound(pc.trans_mm * 1e-3);
    let lever_m = (centre(&pc.cam_from_rig) - centre(&p0.cam_from_rig)).length();
    Some(ExtrinsicPrior {
        nominal,
        sigma_rot_rad: (s_rot0 * s_rot0 + s_rotc * s_rotc).sqrt(),
        sigma_centre_m: (s_c0 * s_c0 + s_cc * s_cc + (s_rot0 * lever_m).powi(2)).sqrt(),
    })
}

/// Rotation average (normalised quaternion mean, signs aligned to the first).
fn mean_rotation(rots: &[DMat3]) -> DMat3 {
    let mut acc = glam::DVec4::ZERO;
    let mut first: Option<glam::DVec4> = None;
    for r in rots {
        let q = rodrigues_to_quat(matrix_to_rodrigues(*r));
        let v = glam::DVec4::new(q.x, q.y, q.z, q.w);
        let f = *first.get_or_insert(v);
        acc += if v.dot(f) < 0.0 { -v } else { v };
    }
    let n = acc.length();
    if !(n > 0.0) {
        return DMat3::IDENTITY;
    }
    let a = acc / n;
    DMat3::from_quat(DQuat::from_xyzw(a.x, a.y, a.z, a.w))
}

/// Errors of every prior camera after aligning the solved rig (`cam_from_cam0` per dataset
/// camera) onto the nominal one. `None` for cameras without a prior.
pub(super) fn tolerance_checks(
    ds: &Dataset,
    rp: &RigPrior,
    solved_cam_from_cam0: &[Rt],
) -> Vec<Option<ToleranceCheck>> {
    let cams: Vec<(usize, &CameraPrior)> = ds
        .cameras
        .iter()
        .enumerate()
        .filter_map(|(c, s)| rp.camera(s.id).map(|p| (c, p)))
        .collect();
    let check = |rig_from_cam0: &Rt, c: usize, p: &CameraPrior| -> ToleranceCheck {
        // Solved cam_from_rig in the prior's frame.
        let solved = solved_cam_from_cam0[c].compose(&rig_from_cam0.inverse());
        let rot_err = solved.rotation() * p.cam_from_rig.rotation().transpose();
        let rot_err_deg = matrix_to_rodrigues(rot_err).map(|v| v.to_degrees());
        let d_mm = (centre(&solved) - centre(&p.cam_from_rig)) * 1e3;
        let angle_deg = DVec3::from(rot_err_deg).length();
        let within = match p.bound {
            ToleranceBound::PerComponent => {
                rot_err_deg.iter().all(|v| v.abs() <= p.rot_deg)
                    && d_mm.to_array().iter().all(|v| v.abs() <= p.trans_mm)
            }
            ToleranceBound::Norm => angle_deg <= p.rot_deg && d_mm.length() <= p.trans_mm,
        };
        ToleranceCheck {
            rot_err_deg,
            centre_err_mm: d_mm.to_array(),
            rot_angle_deg: angle_deg,
            centre_dist_mm: d_mm.length(),
            tolerance_rot_deg: p.rot_deg,
            tolerance_trans_mm: p.trans_mm,
            bound: p.bound,
            within_tolerance: within,
        }
    };
    let fit = |used: &[(usize, &CameraPrior)]| -> Rt {
        // rig_from_cam0: R = mean over cameras of R_nomᵀ·R_solved; centre offsets averaged.
        let rots: Vec<DMat3> = used
            .iter()
            .map(|(c, p)| {
                p.cam_from_rig.rotation().transpose() * solved_cam_from_cam0[*c].rotation()
            })
            .collect();
        let r = mean_rotation(&rots);
        let n = used.len().max(1) as f64;
        let t = used
            .iter()
            .map(|(c, p)| centre(&p.cam_from_rig) - r * centre(&solved_cam_from_cam0[*c]))
            .fold(DVec3::ZERO, |a, b| a + b)
            / n;
        Rt::from_rotation_translation(r, t)
    };
    let mut used = cams.clone();
    let mut rig_from_cam0 = fit(&used);
    // Leave the worst out-of-tolerance camera out while at least half remain.
    while used.len() * 2 > cams.len() + 1 {
        let worst = used
            .iter()
            .enumerate()
            .map(|(k, (c, p))| {
                let ch = check(&rig_from_cam0, *c, p);
                let excess = (ch.rot_angle_deg / p.rot_deg).max(ch.centre_dist_mm / p.trans_mm);
                (k, excess, ch.within_tolerance)
            })
            .filter(|(_, _, within)| !within)
            .max_by(|a, b| a.1.total_cmp(&b.1));
        let Some((k, _, _)) = worst else { break };
        used.remove(k);
        rig_from_cam0 = fit(&used);
    }
    let mut out = vec![None; ds.cameras.len()];
    for (c, p) in cams {
        out[c] = Some(check(&rig_from_cam0, c, p));
    }
    out
}
