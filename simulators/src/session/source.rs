//! Simulated sessions as [`FrameSource`]s, so they are recorded through the capture path (sim
//! backend → pipeline → recorder) instead of being written directly.
//!
//! **Who does what.** The source draws the *optical* image: the board (or the room) seen
//! through each camera's true lens, with the camera's optical blur (`RenderRequest::blur_px`),
//! quantised to 8 bits. The sim backend is the sensor: it applies exposure/gain scaling,
//! vignetting and pixel noise from the rig's `[sim]` section (the same numbers
//! [`super::rig::rig_cameras`] turns into an [`Imaging`] for the direct writer), then timing,
//! drops and corruption. With `pixel_noise_dn = 0` and `vignetting = 0` a recorded frame is
//! bit-identical to [`SimSession::render`]; otherwise it differs from it only by the noise
//! realisation (and by vignetting applied after instead of before the blur).
//!
//! **Which pose a frame shows.** The board (or the rig, for a scene) is held still during slot
//! `k = ⌊(t − start) / period⌋` of a [`SlotClock`], `t` the true mid-exposure time. With a
//! software trigger firing trigger `k` at `start + k · period` (what the capture driver does),
//! every exposure of trigger `k` falls in slot `k` — [`SlotClock::from_rig`] refuses rigs whose
//! trigger latency + jitter + exposure do not fit in one period. Dropped or unplugged frames
//! therefore never shift the pose sequence.

use super::files::{create_dir, write_png_u16, write_png_u8};
use super::scene::{opengl_c2w, rig_pose, SimSceneOptions};
use super::SimSession;
use crate::render::scene::{depth_to_mm, Scene};
use crate::render::{Imaging, RayMap};
use crate::rig::{FrameSource, RenderRequest};
use crate::SimError;
use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::rig::{Rig, TriggerKind};
use parallax_core::time::NS_PER_SEC;
use parallax_core::{ImageF32, ImageU8, Rt};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Trigger jitter is Gaussian; a start more than this many σ late is treated as impossible
/// (probability ~1e-9 per exposure) when checking that an exposure stays inside its slot.
const SLOT_JITTER_SIGMAS: f64 = 6.0;

/// Maps true exposure time to the slot (dance pose / scene frameset) shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SlotClock {
    /// True time at which slot 0 begins (= trigger 0), ns.
    pub start_ns: i64,
    /// Slot length = trigger period, ns.
    pub period_ns: i64,
    /// Number of slots; times past the last slot show the last one.
    pub slots: usize,
}

impl SlotClock {
    /// Slots of a software-triggered sim rig: one trigger period each, starting at virtual
    /// time 0. Errors for a free-run rig, a rig without `rate_hz`, or a camera whose trigger
    /// latency + `SLOT_JITTER_SIGMAS`·jitter + exposure exceeds the period (its exposure of
    /// trigger `k` could show pose `k + 1`).
    pub fn from_rig(rig: &Rig, slots: usize) -> Result<SlotClock, SimError> {
        if rig.trigger.kind == TriggerKind::FreeRun {
            return Err(SimError::invalid(
                "trigger",
                format!(
                    "rig `{}` is free-running; recording a simulated session through the \
                     capture path needs a triggered rig",
                    rig.id
                ),
            ));
        }
        let Some(hz) = rig.trigger.rate_hz.filter(|hz| *hz > 0.0) else {
            return Err(SimError::invalid(
                "trigger.rate_hz",
                format!("rig `{}` has no trigger rate", rig.id),
            ));
        };
        if slots == 0 {
            return Err(SimError::invalid("slots", "need at least one"));
        }
        let period_ns = (NS_PER_SEC as f64 / hz).round() as i64;
        for (i, c) in rig.cameras.iter().enumerate() {
            let Some(t) = rig.sim_camera(i) else { continue };
            let busy_ns = t.trigger_latency_ns
                + SLOT_JITTER_SIGMAS * t.trigger_jitter_ns
                + c.settings.exposure_us * 1e3;
            if busy_ns >= period_ns as f64 {
                return Err(SimError::invalid(
                    "trigger.rate_hz",
                    format!(
                        "camera `{}`: latency + {SLOT_JITTER_SIGMAS}σ jitter + exposure = \
                         {:.0} µs does not fit in the {:.0} µs trigger period",
                        c.id,
                        busy_ns * 1e-3,
                        period_ns as f64 * 1e-3
                    ),
                ));
            }
        }
        Ok(SlotClock {
            start_ns: 0,
            period_ns,
            slots,
        })
    }

    /// The slot shown at true time `time_ns` (clamped to the valid range).
    pub fn slot(&self, time_ns: i64) -> usize {
        let k = (time_ns - self.start_ns).div_euclid(self.period_ns.max(1));
        (k.max(0) as usize).min(self.slots.saturating_sub(1))
    }
}

/// A black frame of the requested size: what a source returns for a request it cannot honour
/// (a camera index or image size the session does not have). Such frames hold no target, so a
/// misconfigured recording shows up as empty images, never as wrong geometry.
pub(crate) fn blank(req: &RenderRequest<'_>) -> Payload {
    let ch = if req.pixel_format == PixelFormat::Rgb8 {
        3
    } else {
        1
    };
    Payload::U8(ImageU8::new(req.width, req.height, ch))
}

/// Grey → RGB8 by replication, RGB → GREY8 by the channel mean, as the request asks.
pub(crate) fn to_format(img: ImageU8, format: PixelFormat) -> ImageU8 {
    match (img.channels, format) {
        (1, PixelFormat::Rgb8) => ImageU8 {
            width: img.width,
            height: img.height,
            channels: 3,
            data: img.data.iter().flat_map(|&v| [v, v, v]).collect(),
        },
        (3, PixelFormat::Grey8) => ImageU8 {
            width: img.width,
            height: img.height,
            channels: 1,
            data: img
                .data
                .chunks_exact(3)
                .map(|p| ((p[0] as u32 + p[1] as u32 + p[2] as u32 + 1) / 3) as u8)
                .collect(),
        },
        _ => img,
    }
}

/// The calibration dance as a frame source: slot `k` shows board pose `k` of `session`
/// through camera `camera_index`'s true lens (one ray map per camera, built up front).
pub struct DanceSource {
    session: Arc<SimSession>,
    rays: Vec<RayMap>,
    slots: SlotClock,
}

impl DanceSource {
    pub fn new(session: Arc<SimSession>, slots: SlotClock) -> DanceSource {
        let rays = (0..session.options.cameras.len())
            .map(|ci| session.ray_map(ci))
            .collect();
        DanceSource {
            session,
            rays,
            slots,
        }
    }

    /// The optical image of pose `k` through camera `ci` with blur σ `blur_px`: radiance with
    /// the session's exposure gain but no vignetting, blurred, no noise, 8-bit grey.
    pub fn optical_image(&self, ci: usize, k: usize, blur_px: f64) -> ImageU8 {
        optical_image(&self.session, ci, k, &self.rays[ci], blur_px)
    }
}

/// See [`DanceSource::optical_image`].
pub fn optical_image(
    session: &SimSession,
    ci: usize,
    k: usize,
    rays: &RayMap,
    blur_px: f64,
) -> ImageU8 {
    let cam = &session.options.cameras[ci];
    let imaging = Imaging {
        exposure_gain: session.options.imaging.exposure_gain,
        blur_sigma_px: blur_px,
        ..Imaging::ideal()
    };
    let cam_from_board = cam.cam_from_rig.compose(&session.poses[k].rig_from_board);
    let mut radiance = session
        .board
        .render_radiance(rays, &cam_from_board, &imaging, false);
    imaging.develop(&mut radiance, 0, 0)
}

impl FrameSource for DanceSource {
    fn supports(&self, format: PixelFormat) -> bool {
        matches!(format, PixelFormat::Grey8 | PixelFormat::Rgb8)
    }

    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        let ci = req.camera_index;
        let Some(cam) = self.session.options.cameras.get(ci) else {
            return blank(req);
        };
        if cam.width != req.width || cam.height != req.height || self.session.poses.is_empty() {
            return blank(req);
        }
        let k = self.slots.slot(req.time_ns);
        let img = self.optical_image(ci, k, req.blur_px);
        Payload::U8(to_format(img, req.pixel_format))
    }
}

/// A recorded frameset of a dance: which pose it showed, its frame id in the recording, and
/// which cameras stored a good frame of it.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedPose {
    /// Index into `SimSession::poses`.
    pub pose: usize,
    /// Frame id of its images (`cams/<camera>/<frame>.png`): the recording's frameset index.
    pub frame: u32,
    /// Per session camera: a good (not flagged) frame was stored.
    pub cameras: Vec<bool>,
}

impl SimSession {
    /// The session as recorded: only the poses that were recorded, renumbered to their frame
    /// ids in the recording, and only the observations of stored, good frames. Write the
    /// truth files of a recorded session from this, so they are keyed like its images.
    pub fn recorded_as(&self, recorded: &[RecordedPose]) -> SimSession {
        let mut out = self.clone();
        out.poses.clear();
        out.true_corners.clear();
        out.observations.clear();
        for r in recorded {
            let (Some(pose), Some(corners)) =
                (self.poses.get(r.pose), self.true_corners.get(r.pose))
            else {
                continue;
            };
            let mut p = pose.clone();
            p.frame = r.frame;
            out.poses.push(p);
            out.true_corners.push(corners.clone());
            for o in self.observations.iter().filter(|o| o.frame == pose.frame) {
                let ci = self.options.cameras.iter().position(|c| c.id == o.camera);
                if ci.is_some_and(|ci| r.cameras.get(ci).copied().unwrap_or(false)) {
                    let mut o = o.clone();
                    o.frame = r.frame;
                    out.observations.push(o);
                }
            }
        }
        out.observations.sort_by_key(|o| (o.frame, o.camera));
        out
    }
}

/// Ground-truth file stems of scene view (frameset `fs`, camera `id`), as [`super::scene`]
/// names them.
fn scene_stem(fs: usize, id: &str) -> String {
    format!("fs{fs:03}_{id}")
}

/// Ground-truth folders a recorded scene gets beside its recording.
const SCENE_TRUTH_DIRS: [&str; 4] = ["depth", "masks", "clean", "clean_depth"];
const DYNAMIC_MASK_DIR: &str = "dynamic_masks";

/// The scene as a frame source: slot `fs` shows the room from rig position `fs` of
/// [`rig_pose`]. Each render also writes that view's ground truth (depth, clean RGB, clean
/// depth, object mask, dynamic mask) under `truth_dir`, so the room is rendered once per view.
/// Write failures are collected in [`SceneSource::errors`] (a source cannot return them).
pub struct SceneSource {
    opts: SimSceneOptions,
    base: Scene,
    rays: Vec<RayMap>,
    slots: SlotClock,
    truth_dir: PathBuf,
    errors: Arc<Mutex<Vec<String>>>,
    bumps: Vec<CameraBump>,
}

/// A camera knocked during a recording: from slot (frameset) `at_frameset` on, camera
/// `camera` (index into the rig's cameras) is turned about its own centre by `rotation_deg`
/// (Rodrigues vector in the camera frame, degrees). What a calibration taken before then no
/// longer describes; drift detection must notice it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraBump {
    pub camera: usize,
    pub at_frameset: usize,
    pub rotation_deg: [f64; 3],
}

impl CameraBump {
    /// `cam_from_rig` of `camera` at frameset `fs` after every bump of `bumps` due by then.
    pub fn apply(bumps: &[CameraBump], camera: usize, fs: usize, cam_from_rig: &Rt) -> Rt {
        bumps
            .iter()
            .filter(|b| b.camera == camera && fs >= b.at_frameset)
            .fold(*cam_from_rig, |rt, b| {
                let r = b.rotation_deg.map(f64::to_radians);
                Rt { r, t: [0.0; 3] }.compose(&rt)
            })
    }
}

impl SceneSource {
    /// Creates the ground-truth folders under `truth_dir`.
    pub fn new(
        opts: SimSceneOptions,
        slots: SlotClock,
        truth_dir: &Path,
    ) -> Result<SceneSource, SimError> {
        if opts.cameras.is_empty() || opts.framesets == 0 {
            return Err(SimError::invalid(
                "cameras/framesets",
                "need at least one of each",
            ));
        }
        for d in SCENE_TRUTH_DIRS {
            create_dir(&truth_dir.join(d))?;
        }
        if opts.moving_object {
            create_dir(&truth_dir.join(DYNAMIC_MASK_DIR))?;
        }
        let rays = opts
            .cameras
            .iter()
            .map(|c| RayMap::new(&c.lens(), c.width, c.height, true))
            .collect();
        Ok(SceneSource {
            base: Scene::room(opts.seed, opts.moving_object),
            opts,
            rays,
            slots,
            truth_dir: truth_dir.to_path_buf(),
            errors: Arc::new(Mutex::new(Vec::new())),
            bumps: Vec::new(),
        })
    }

    /// The same source with `bumps` applied (cameras knocked mid-recording).
    pub fn with_bumps(mut self, bumps: Vec<CameraBump>) -> SceneSource {
        self.bumps = bumps;
        self
    }

    /// Ground-truth write failures so far (shared; read it after the recording).
    pub fn errors(&self) -> Arc<Mutex<Vec<String>>> {
        self.errors.clone()
    }

    /// Writes the view's ground truth; the object-free image in the camera's `format` (a mono
    /// camera's truth is grey, converted as its frames are), so it scores what that camera sees.
    fn write_truth(
        &self,
        fs: usize,
        ci: usize,
        f: &crate::render::scene::SceneFrame,
        format: PixelFormat,
    ) {
        let stem = scene_stem(fs, &self.opts.cameras[ci].id);
        let p = |d: &str| self.truth_dir.join(d).join(format!("{stem}.png"));
        let mut results = vec![
            write_png_u8(&p("clean"), &to_format(f.clean_rgb.to_u8(), format)),
            write_png_u16(&p("depth"), &depth_to_mm(&f.depth_m)),
            write_png_u16(&p("clean_depth"), &depth_to_mm(&f.clean_depth_m)),
            write_png_u8(&p("masks"), &f.object_mask),
        ];
        if self.opts.moving_object {
            results.push(write_png_u8(&p(DYNAMIC_MASK_DIR), &f.dynamic_mask));
        }
        let errs: Vec<String> = results
            .into_iter()
            .filter_map(|r| r.err().map(|e| e.to_string()))
            .collect();
        if !errs.is_empty() {
            self.errors
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .extend(errs);
        }
    }
}

/// Scene time of frameset `fs` of `n` (the moving object's path parameter, 0..1).
fn scene_t(fs: usize, n: usize) -> f64 {
    if n > 1 {
        fs as f64 / (n - 1) as f64
    } else {
        0.0
    }
}

impl FrameSource for SceneSource {
    fn supports(&self, format: PixelFormat) -> bool {
        matches!(format, PixelFormat::Grey8 | PixelFormat::Rgb8)
    }

    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        let ci = req.camera_index;
        let Some(cam) = self.opts.cameras.get(ci) else {
            return blank(req);
        };
        if cam.width != req.width || cam.height != req.height {
            return blank(req);
        }
        let n = self.opts.framesets;
        let fs = self.slots.slot(req.time_ns).min(n - 1);
        let scene = self.base.at(scene_t(fs, n));
        let world_from_rig = rig_pose(&self.opts.cameras, fs, n, self.opts.sweep_deg);
        let cam_from_rig = CameraBump::apply(&self.bumps, ci, fs, &cam.cam_from_rig);
        let world_from_cam = world_from_rig.compose(&cam_from_rig.inverse());
        let mut f = scene.render(&self.rays[ci], &world_from_cam, self.opts.supersample);
        self.write_truth(fs, ci, &f, req.pixel_format);
        let mut rgb = std::mem::replace(&mut f.rgb, ImageF32::new(0, 0, 3));
        crate::render::imaging::gaussian_blur(&mut rgb, req.blur_px);
        Payload::U8(to_format(rgb.to_u8(), req.pixel_format))
    }
}

/// One recorded scene view: frameset `fs` (rig position) seen by camera `camera` (index into
/// `SimSceneOptions::cameras`), stored at `image` (relative to the dataset folder).
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedView {
    pub fs: usize,
    pub camera: usize,
    pub image: String,
}

/// Writes `transforms.json` for a scene recorded through the capture path: one frame per
/// recorded view, `file_path` = the recorded image, the ground truth paths as
/// [`super::scene::write_scene`] names them (written by [`SceneSource`]). Returns the number
/// of views.
pub fn write_recorded_transforms(
    opts: &SimSceneOptions,
    dir: &Path,
    views: &[RecordedView],
) -> Result<usize, SimError> {
    let Some(first) = opts.cameras.first() else {
        return Err(SimError::invalid("cameras", "need at least one"));
    };
    let same_intrinsics = opts
        .cameras
        .iter()
        .all(|c| c.opencv == first.opencv && c.width == first.width && c.height == first.height);
    let base = Scene::room(opts.seed, opts.moving_object);
    let every = opts.test_every.max(1);
    let mut frames = Vec::new();
    for (index, v) in views.iter().enumerate() {
        let Some(cam) = opts.cameras.get(v.camera) else {
            continue;
        };
        let world_from_rig = rig_pose(&opts.cameras, v.fs, opts.framesets, opts.sweep_deg);
        let world_from_cam = world_from_rig.compose(&cam.cam_from_rig.inverse());
        let stem = scene_stem(v.fs, &cam.id);
        let rel = |d: &str| format!("{d}/{stem}.png");
        let mut fr = json!({
            "file_path": v.image,
            "transform_matrix": opengl_c2w(&world_from_cam),
            "depth_file_path": rel("depth"),
            "parallax_object_mask_path": rel("masks"),
            "parallax_clean_file_path": rel("clean"),
            "parallax_clean_depth_file_path": rel("clean_depth"),
            "parallax_split": if index % every == every - 1 { "test" } else { "train" },
            "parallax_camera_id": cam.id,
            "parallax_frameset": v.fs,
        });
        if opts.moving_object {
            fr["parallax_dynamic_mask_path"] = json!(rel(DYNAMIC_MASK_DIR));
        }
        if !same_intrinsics {
            if let Value::Object(m) = &mut fr {
                m.extend(super::scene::intrinsics_json(cam));
            }
        }
        frames.push(fr);
    }
    let n = frames.len();
    super::scene::write_transforms(
        dir,
        first,
        &base,
        frames,
        Some(
            "RGB frames recorded through the capture path (sim backend: sensor noise, \
             vignetting); depth, masks and clean frames are the simulator's noise-free ground \
             truth",
        ),
    )?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slot_clock_maps_time_to_slots() {
        let s = SlotClock {
            start_ns: 0,
            period_ns: 100,
            slots: 3,
        };
        assert_eq!(s.slot(-5), 0);
        assert_eq!(s.slot(0), 0);
        assert_eq!(s.slot(99), 0);
        assert_eq!(s.slot(100), 1);
        assert_eq!(s.slot(250), 2);
        assert_eq!(s.slot(10_000), 2);
    }

    #[test]
    fn a_bump_turns_the_camera_from_its_frameset_on() {
        let rt = Rt {
            r: [0.0; 3],
            t: [-0.12, 0.0, 0.0],
        };
        let b = [CameraBump {
            camera: 1,
            at_frameset: 5,
            rotation_deg: [0.2, 0.0, 0.0],
        }];
        assert_eq!(CameraBump::apply(&b, 1, 4, &rt), rt);
        assert_eq!(CameraBump::apply(&b, 0, 9, &rt), rt);
        let moved = CameraBump::apply(&b, 1, 5, &rt);
        let angle = moved.compose(&rt.inverse()).angle_rad().to_degrees();
        assert!((angle - 0.2).abs() < 1e-9, "{angle}");
        // About the camera's own centre: the centre stays where it was.
        let centre = |r: &Rt| -(r.rotation().transpose() * r.translation());
        assert!((centre(&moved) - centre(&rt)).length() < 1e-12);
    }

    #[test]
    fn format_conversion() {
        let g = ImageU8 {
            width: 2,
            height: 1,
            channels: 1,
            data: vec![10, 200],
        };
        let rgb = to_format(g.clone(), PixelFormat::Rgb8);
        assert_eq!(rgb.data, vec![10, 10, 10, 200, 200, 200]);
        assert_eq!(to_format(rgb, PixelFormat::Grey8).data, g.data);
    }
}
