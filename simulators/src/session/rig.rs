//! Building simulation options from a rig file (`rigs/*.toml`, parsed by `parallax_core::rig`).

use super::{SimCamera, SimSessionOptions};
use crate::render::Imaging;
use crate::SimError;
use parallax_calib::{Lens, LensModelKind};
use parallax_core::rig::{NominalLens, Rig};
use parallax_core::Rt;

/// 8-bit full scale: the rig file's `pixel_noise_dn` is in DN of an 8-bit image.
const DN_FULL_SCALE: f64 = 255.0;

fn lens_of(spec: &NominalLens, camera: u32) -> Result<Lens, SimError> {
    let kind = LensModelKind::from_name(&spec.model)
        .map_err(|source| SimError::Lens { camera, source })?;
    Lens::new(kind, spec.intrinsics.clone()).map_err(|source| SimError::Lens { camera, source })
}

/// One camera of a rig as the simulator renders it: true lens, true pose (in the rig file's rig
/// frame), nominal pose, image size and imaging settings.
#[derive(Clone, Debug)]
pub struct RigCamera {
    pub id: String,
    pub lens: Lens,
    pub nominal_lens: Option<Lens>,
    pub cam_from_rig: Rt,
    pub nominal_cam_from_rig: Option<Rt>,
    pub width: u32,
    pub height: u32,
    pub imaging: Imaging,
}

/// The rig's cameras with the simulator's truth (`[sim]` jitter applied by the rig parser).
pub fn rig_cameras(rig: &Rig) -> Result<Vec<RigCamera>, SimError> {
    let mut out = Vec::new();
    for (i, c) in rig.cameras.iter().enumerate() {
        let sim = rig.sim_camera(i);
        let nominal_lens = c.lens.as_ref().map(|l| lens_of(l, i as u32)).transpose()?;
        let lens = match sim.and_then(|s| s.true_lens.as_ref()) {
            Some(l) => lens_of(l, i as u32)?,
            None => nominal_lens.clone().ok_or_else(|| {
                SimError::invalid("lens", format!("rig camera `{}` has no lens", c.id))
            })?,
        };
        let nominal = rig.nominal_cam_from_rig(i);
        let cam_from_rig = sim
            .and_then(|s| s.true_cam_from_rig)
            .or(nominal)
            .ok_or_else(|| {
                SimError::invalid("cam_from_rig", format!("rig camera `{}` has no pose", c.id))
            })?;
        let imaging = match sim {
            Some(s) => Imaging {
                exposure_gain: 1.0,
                vignetting: s.vignetting,
                blur_sigma_px: s.blur_px,
                read_noise: s.pixel_noise_dn / DN_FULL_SCALE,
                shot_noise: 0.0,
            },
            None => Imaging::default(),
        };
        out.push(RigCamera {
            id: c.id.clone(),
            lens,
            nominal_lens,
            cam_from_rig,
            nominal_cam_from_rig: nominal,
            width: c.settings.width,
            height: c.settings.height,
            imaging,
        });
    }
    Ok(out)
}

impl SimSessionOptions {
    /// A calibration session for a rig file: its cameras with their true lenses and poses,
    /// re-expressed in camera 0's frame (FORMAT.md's rig frame), nominal poses and tolerance as
    /// the prior, imaging from camera 0's `[sim]` settings. Camera ids become 0..N in file order.
    pub fn from_rig(rig: &Rig) -> Result<Self, SimError> {
        let cams = rig_cameras(rig)?;
        let Some(first) = cams.first() else {
            return Err(SimError::invalid("rig", "the rig has no cameras"));
        };
        let rig_from_cam0 = first.cam_from_rig.inverse();
        let nominal_rig_from_cam0 = first.nominal_cam_from_rig.map(|n| n.inverse());
        let cameras = cams
            .iter()
            .enumerate()
            .map(|(i, c)| SimCamera {
                id: i as u32,
                lens: c.lens.clone(),
                cam_from_rig: c.cam_from_rig.compose(&rig_from_cam0),
                width: c.width,
                height: c.height,
                nominal_cam_from_rig: match (c.nominal_cam_from_rig, nominal_rig_from_cam0) {
                    (Some(n), Some(r0)) => Some(n.compose(&r0)),
                    _ => None,
                },
                focal_estimate_px: c.nominal_lens.as_ref().unwrap_or(&c.lens).params[0],
            })
            .collect();
        let tol = rig.cameras.iter().find_map(|c| c.tolerance);
        let mut o = SimSessionOptions::mono(first.lens.clone(), first.width, first.height);
        o.name = rig.id.clone();
        o.cameras = cameras;
        o.imaging = first.imaging.clone();
        o.rig_tolerance = tol.map(|t| (t.rot_rad.to_degrees(), t.trans_m * 1e3));
        o.seed = rig.sim.as_ref().map_or(0, |s| s.seed);
        Ok(o)
    }
}
