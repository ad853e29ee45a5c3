//! The simulated studio behind `parallax daemon`: what a sim rig's cameras are pointed at,
//! switched by the kind of session being recorded, as a studio would — the calibration dance
//! while a calibration session records, the room (with its removable crate) otherwise — and
//! the diagonal test pattern only when asked for ([`StudioShow::Pattern`]).
//!
//! **Truth from the rig file.** Both shows render through every camera's *true* lens and pose
//! from the rig's `[sim]` section ([`super::rig::rig_cameras`], the same truth `parallax sim`
//! uses), at the rig's resolution; the backend then adds the sensor (noise, vignetting) and the
//! faults. Nothing of the truth reaches the recording: it is kept by the studio and written
//! beside the recording, under [`TRUTH_DIR`], only when the session stops
//! ([`StudioControl::finish`]), for scoring.
//!
//! **Which pose a frame shows.** [`StudioControl::begin`] is called with the virtual time of
//! the next trigger before a session starts; from then on slot `k = ⌊(t − start) / period⌋` of
//! the trigger period (exposures of trigger `k` fall in slot `k`, as [`super::source::SlotClock`]
//! checks for the rig) shows dance pose `k mod poses`. Frames keep their trigger sequence, so
//! the truth is keyed to the recorded framesets afterwards: slot = trigger_seq − the trigger
//! count at `begin` (a sim trigger moves the virtual clock by exactly one period).
//!
//! **The room.** The array stands still (a static studio array: the calibration's rig frame is
//! the reconstruction's world) at the middle of `parallax sim scene`'s path — 2.6 m south of
//! the crate, 1.3 m up, aimed at it ([`studio_world_from_rig`]). A static camera sees a static
//! room the same way every time, so each camera's optical image is rendered once and reused;
//! the per-frame sensor noise still differs.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use super::files::{create_dir, write_json, write_png_u8};
use super::rig::{rig_cameras, RigCamera};
use super::scene::{rig_pose, SceneCamera};
use super::source::{optical_image, RecordedPose, SlotClock};
use super::{SimSession, SimSessionOptions};
use crate::render::scene::Scene;
use crate::render::RayMap;
use crate::rig::{FrameSource, RenderRequest, TestPattern};
use crate::SimError;
use parallax_calib::Target;
use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::rig::Rig;
use parallax_core::{ImageU8, Rt};
use serde_json::json;

/// Folder of a recorded session the studio's truth goes to (scoring only; no stage reads it).
pub const TRUTH_DIR: &str = "sim-truth";
/// RGB supersampling per axis of the room at the rig's resolution. A 2048 px camera's pixel is
/// 1/32 of a 64 px reconstruction view's, so downsampled views are area integrals already.
const ROOM_SUPERSAMPLE: u32 = 1;

/// What the studio's cameras show.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StudioShow {
    /// The diagonal test pattern with the camera / frame code ([`TestPattern`]).
    Pattern,
    /// The calibration dance: the board held at one pose per trigger.
    Dance,
    /// The room with the removable crate, seen by the static array.
    Room,
}

/// How the studio is set up (from the daemon's flags).
#[derive(Clone, Debug)]
pub struct StudioOptions {
    /// The board the dance shows.
    pub target: Target,
    /// Board poses of the dance (slot `k` shows pose `k mod dance_poses`).
    pub dance_poses: usize,
    /// Dance seed (default: the rig's `[sim] seed`).
    pub seed: Option<u64>,
    /// `Some(Pattern)` pins the test pattern for every session; `None` follows the sessions.
    pub pinned: Option<StudioShow>,
}

impl Default for StudioOptions {
    fn default() -> Self {
        StudioOptions {
            target: super::array_board(),
            dance_poses: crate::dance::DanceOptions::default().n_poses,
            seed: None,
            pinned: None,
        }
    }
}

/// What one session showed, for its truth files.
struct Showing {
    show: StudioShow,
    /// Virtual time at which slot 0 begins, ns.
    start_ns: i64,
}

/// State shared by the source (rendering) and the control (the daemon's session hooks).
struct Shared {
    showing: Showing,
    /// Per camera index, the room's truth once rendered: object-free image (camera format),
    /// object mask.
    room_truth: BTreeMap<usize, (ImageU8, ImageU8)>,
}

fn lock(s: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// The daemon's handle on the studio: switch the show for a session, write its truth after.
#[derive(Clone)]
pub struct StudioControl {
    shared: Arc<Mutex<Shared>>,
    pinned: Option<StudioShow>,
    session: Arc<SimSession>,
    period_ns: i64,
    rig: Rig,
}

/// The sim backend's [`FrameSource`] for a studio (see the module docs).
pub struct StudioSource {
    shared: Arc<Mutex<Shared>>,
    session: Arc<SimSession>,
    /// Per camera, built on first use (a 2048 px ray map is ~100 MB).
    dance_rays: Vec<Option<RayMap>>,
    room: Scene,
    cameras: Vec<RigCamera>,
    world_from_rig: Rt,
    room_rays: Vec<Option<RayMap>>,
    /// Per camera index and blur, the room's optical image (rendered once: static array).
    room_cache: BTreeMap<usize, (f64, ImageU8)>,
    period_ns: i64,
}

/// `world_from_rig` of the studio array in the room: `parallax sim scene`'s path at its middle
/// (the view from the south), i.e. a one-frameset path of no sweep.
pub fn studio_world_from_rig(rig: &Rig) -> Result<Rt, SimError> {
    let cams = scene_cameras(&rig_cameras(rig)?);
    Ok(rig_pose(&cams, 0, 1, 0.0))
}

/// The room the studio shows (its seed: the rig's `[sim] seed`, as `parallax sim scene`).
pub fn studio_room(rig: &Rig) -> Scene {
    Scene::room(rig.sim.as_ref().map_or(0, |s| s.seed), false)
}

/// An axis-aligned box: (lowest, highest) corner, metres.
pub type Aabb = ([f64; 3], [f64; 3]);

/// The room's removable object as an axis-aligned box in the rig frame: the bounds of its
/// world box's 8 corners (it holds the turned crate). `None`: the room has none.
pub fn removable_box_in_rig(rig: &Rig) -> Result<Option<Aabb>, SimError> {
    let rig_from_world = studio_world_from_rig(rig)?.inverse();
    Ok(studio_room(rig).removable_box().map(|(lo, hi)| {
        let (mut rlo, mut rhi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for k in 0..8 {
            let p = glam::DVec3::new(
                if k & 1 == 0 { lo[0] } else { hi[0] },
                if k & 2 == 0 { lo[1] } else { hi[1] },
                if k & 4 == 0 { lo[2] } else { hi[2] },
            );
            let q = rig_from_world.transform(p);
            for a in 0..3 {
                rlo[a] = rlo[a].min(q[a]);
                rhi[a] = rhi[a].max(q[a]);
            }
        }
        (rlo, rhi)
    }))
}

/// Poses only (`rig_pose` reads `cam_from_rig`); the lens fields are unused.
fn scene_cameras(cams: &[RigCamera]) -> Vec<SceneCamera> {
    cams.iter()
        .map(|c| SceneCamera {
            id: c.id.clone(),
            opencv: [0.0; 8],
            cam_from_rig: c.cam_from_rig,
            width: c.width,
            height: c.height,
        })
        .collect()
}

/// The studio for a software-triggered sim `rig`: its frame source and the daemon's control.
pub fn studio(rig: &Rig, opts: &StudioOptions) -> Result<(StudioSource, StudioControl), SimError> {
    let slots = SlotClock::from_rig(rig, opts.dance_poses.max(1))?;
    let mut so = SimSessionOptions::from_rig(rig)?;
    so.target = opts.target.clone();
    so.dance.n_poses = opts.dance_poses;
    if let Some(s) = opts.seed {
        so.seed = s;
    }
    let session = Arc::new(SimSession::new(so)?);
    if session.poses.is_empty() {
        return Err(SimError::invalid(
            "dance_poses",
            "the dance has no pose every camera can see",
        ));
    }
    let cameras = rig_cameras(rig)?;
    let world_from_rig = rig_pose(&scene_cameras(&cameras), 0, 1, 0.0);
    let show = opts.pinned.unwrap_or(StudioShow::Room);
    let shared = Arc::new(Mutex::new(Shared {
        showing: Showing { show, start_ns: 0 },
        room_truth: BTreeMap::new(),
    }));
    let n = cameras.len();
    let source = StudioSource {
        shared: shared.clone(),
        session: session.clone(),
        dance_rays: (0..n).map(|_| None).collect(),
        room: studio_room(rig),
        cameras,
        world_from_rig,
        room_rays: (0..n).map(|_| None).collect(),
        room_cache: BTreeMap::new(),
        period_ns: slots.period_ns,
    };
    let control = StudioControl {
        shared,
        pinned: opts.pinned,
        session,
        period_ns: slots.period_ns,
        rig: rig.clone(),
    };
    Ok((source, control))
}

impl StudioControl {
    /// What the cameras show now.
    pub fn show(&self) -> StudioShow {
        lock(&self.shared).showing.show
    }

    /// Before a session starts: show `show` (unless the studio is pinned to the test pattern),
    /// slot 0 beginning at virtual time `now_ns` (the time of the next trigger).
    pub fn begin(&self, show: StudioShow, now_ns: i64) -> StudioShow {
        let show = self.pinned.unwrap_or(show);
        let mut s = lock(&self.shared);
        s.showing = Showing {
            show,
            start_ns: now_ns,
        };
        show
    }

    /// After a session stopped: writes what it showed under `dir/`[`TRUTH_DIR`] and returns to
    /// the room. `rows`: the recording's frames as (frameset, rig camera index, trigger
    /// sequence, good). The dance's truth is keyed to the recorded framesets (`truth.json`,
    /// `observations.json`, `truth/camera-<i>.cameramodel`, as `parallax sim session` writes
    /// them); the room's is one object-free image and object mask per camera
    /// (`clean/<camera>.png`, `masks/<camera>.png`) plus `scene.json` (the array's pose in the
    /// room and the crate's box, world and rig frame).
    pub fn finish(
        &self,
        dir: &Path,
        rows: &[(u64, usize, Option<u64>, bool)],
    ) -> Result<(), SimError> {
        let (showing, room_truth) = {
            let mut s = lock(&self.shared);
            let showing = std::mem::replace(
                &mut s.showing,
                Showing {
                    show: self.pinned.unwrap_or(StudioShow::Room),
                    start_ns: 0,
                },
            );
            (showing, s.room_truth.clone())
        };
        let out = dir.join(TRUTH_DIR);
        match showing.show {
            StudioShow::Pattern => Ok(()),
            StudioShow::Dance => {
                let seq0 = showing.start_ns.div_euclid(self.period_ns.max(1));
                let n = self.session.poses.len();
                let ncam = self.session.options.cameras.len();
                let mut by_fs: BTreeMap<u64, RecordedPose> = BTreeMap::new();
                for &(fs, ci, seq, good) in rows {
                    let Some(slot) = seq.and_then(|s| s.checked_sub(seq0 as u64)) else {
                        continue;
                    };
                    let Ok(frame) = u32::try_from(fs) else {
                        continue;
                    };
                    let e = by_fs.entry(fs).or_insert_with(|| RecordedPose {
                        pose: slot as usize % n,
                        frame,
                        cameras: vec![false; ncam],
                    });
                    if let Some(c) = e.cameras.get_mut(ci) {
                        *c = good;
                    }
                }
                let recorded: Vec<RecordedPose> = by_fs.into_values().collect();
                create_dir(&out)?;
                self.session.recorded_as(&recorded).write_files(&out)
            }
            StudioShow::Room => {
                create_dir(&out.join("clean"))?;
                create_dir(&out.join("masks"))?;
                for (ci, (clean, mask)) in &room_truth {
                    let id = &self.rig.cameras[*ci].id;
                    write_png_u8(&out.join("clean").join(format!("{id}.png")), clean)?;
                    write_png_u8(&out.join("masks").join(format!("{id}.png")), mask)?;
                }
                let world_from_rig = studio_world_from_rig(&self.rig)?;
                let in_rig = removable_box_in_rig(&self.rig)?;
                let boxes = studio_room(&self.rig)
                    .removable_box()
                    .zip(in_rig)
                    .map(|((lo, hi), (rlo, rhi))| {
                        json!({"world": [lo, hi], "rig_frame_aabb": [rlo, rhi]})
                    });
                write_json(
                    &out.join("scene.json"),
                    &json!({
                        "scene": "room",
                        "world_from_rig": parallax_core::pose::RtJson::from(world_from_rig),
                        "removable_box": boxes,
                        "note": "simulator truth for scoring; the rig frame is the rig file's \
                                 (camera 0 for the shipped rigs)",
                    }),
                )
            }
        }
    }
}

/// Grey → RGB by replication, RGB → grey by the channel mean, as the camera's format asks.
fn to_format(img: ImageU8, format: PixelFormat) -> ImageU8 {
    super::source::to_format(img, format)
}

impl StudioSource {
    fn dance(&mut self, req: &RenderRequest<'_>, start_ns: i64) -> Payload {
        let ci = req.camera_index;
        let Some(cam) = self.session.options.cameras.get(ci) else {
            return super::source::blank(req);
        };
        if cam.width != req.width || cam.height != req.height {
            return super::source::blank(req);
        }
        let slot = (req.time_ns - start_ns)
            .div_euclid(self.period_ns.max(1))
            .max(0) as usize;
        let k = slot % self.session.poses.len();
        let session = self.session.clone();
        let rays = self.dance_rays[ci].get_or_insert_with(|| session.ray_map(ci));
        let img = optical_image(&session, ci, k, rays, req.blur_px);
        Payload::U8(to_format(img, req.pixel_format))
    }

    fn room(&mut self, req: &RenderRequest<'_>) -> Payload {
        let ci = req.camera_index;
        let Some(cam) = self.cameras.get(ci) else {
            return super::source::blank(req);
        };
        if cam.width != req.width || cam.height != req.height {
            return super::source::blank(req);
        }
        if let Some((blur, img)) = self.room_cache.get(&ci) {
            if *blur == req.blur_px && img.channels == channels(req.pixel_format) {
                return Payload::U8(img.clone());
            }
        }
        let lens = cam.lens.clone();
        let rays = self.room_rays[ci]
            .get_or_insert_with(|| RayMap::new(&lens, cam.width, cam.height, true));
        let world_from_cam = self.world_from_rig.compose(&cam.cam_from_rig.inverse());
        let f = self.room.render(rays, &world_from_cam, ROOM_SUPERSAMPLE);
        let mut rgb = f.rgb;
        crate::render::imaging::gaussian_blur(&mut rgb, req.blur_px);
        let img = to_format(rgb.to_u8(), req.pixel_format);
        let clean = to_format(f.clean_rgb.to_u8(), req.pixel_format);
        lock(&self.shared)
            .room_truth
            .insert(ci, (clean, f.object_mask));
        self.room_cache.insert(ci, (req.blur_px, img.clone()));
        Payload::U8(img)
    }
}

fn channels(format: PixelFormat) -> u32 {
    if format == PixelFormat::Rgb8 {
        3
    } else {
        1
    }
}

impl FrameSource for StudioSource {
    fn supports(&self, format: PixelFormat) -> bool {
        matches!(format, PixelFormat::Grey8 | PixelFormat::Rgb8)
    }

    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        let (show, start_ns) = {
            let s = lock(&self.shared);
            (s.showing.show, s.showing.start_ns)
        };
        match show {
            StudioShow::Pattern => TestPattern.render(req),
            StudioShow::Dance => self.dance(req, start_ns),
            StudioShow::Room => self.room(req),
        }
    }
}
