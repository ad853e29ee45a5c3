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
//!
//! **The moving object** (rig file `[sim.moving_object] crossing_framesets = N`). The room of
//! `parallax sim scene --moving-object` ([`Scene::room`] with its rolling ball, placed by
//! [`Scene::at`]) on a path of the studio's own ([`STUDIO_BALL_PATH_M`]: across the floor
//! between the array and the crate, in the array's view — the scene path's ball starts outside
//! the static array's view). Slot `k` of a scene session shows it at
//! [`crossing_t`]`(k, N)` of its path: across in `N` framesets, back in the next `N − 1`, and
//! so on, so however long a session records, the ball keeps moving. A pixel on its track is
//! covered about `2 r / L` ≈ 1/3 of the time (r = 0.3 m, L = 1.9 m): with `N ≥ 6`, in at most
//! 43 % of a session's framesets once it is a period long (and in at most 2 of the first `N`
//! for `N` = 6 or 7), so a static camera's temporal median is the room without it; `N` = 2, 3
//! and 5 leave pixels covered in half of the framesets. Those frames are rendered per frameset (the still room stays cached for the
//! truth); the ball's true mask of each frame (centre rays, as `sim scene` writes
//! `dynamic_masks/`) is kept cropped to its bounding box until the session stops and goes to
//! `sim-truth/dynamic_masks/<camera>/<frameset>.png`.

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
use parallax_core::rig::{Rig, SimMovingObject};
use parallax_core::{ImageU8, Rt};
use serde_json::json;

/// Folder of a recorded session the studio's truth goes to (scoring only; no stage reads it).
pub const TRUTH_DIR: &str = "sim-truth";
/// RGB supersampling per axis of the room at the rig's resolution. A 2048 px camera's pixel is
/// 1/32 of a 64 px reconstruction view's, so downsampled views are area integrals already.
const ROOM_SUPERSAMPLE: u32 = 1;
/// The studio's path of the room's rolling ball (centre, world frame, metres): across the floor
/// 0.85 m in front of the crate (it passes in front of the crate's lower half), from 1.3 m west
/// to 0.6 m east — from the array at the middle of `sim scene`'s path the ball (0.3 m radius)
/// crosses most of the view, clear of the boulder and every wall.
pub const STUDIO_BALL_PATH_M: [[f64; 3]; 2] = [[-1.3, -0.4, 0.3], [0.6, -0.4, 0.3]];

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
    /// A session is recording (between [`StudioControl::begin`] and [`StudioControl::finish`]):
    /// only then are the moving object's masks kept.
    recording: bool,
}

/// A mask cropped to the bounding box of its set pixels (a ball's mask is a small part of the
/// frame; a long session keeps one per frame).
#[derive(Clone, Debug, PartialEq)]
struct CroppedMask {
    width: u32,
    height: u32,
    /// Top-left corner of the crop and the crop (1 channel); empty when nothing is set.
    x0: u32,
    y0: u32,
    crop: ImageU8,
}

impl CroppedMask {
    fn of(mask: &ImageU8) -> CroppedMask {
        let (w, h) = (mask.width, mask.height);
        let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
        for y in 0..h {
            for x in 0..w {
                if mask.data[(y * w + x) as usize] != 0 {
                    (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
                }
            }
        }
        let mut crop = ImageU8::new(x1.saturating_sub(x0), y1.saturating_sub(y0), 1);
        for y in 0..crop.height {
            let src = ((y0 + y) * w + x0) as usize;
            let dst = (y * crop.width) as usize;
            crop.data[dst..dst + crop.width as usize]
                .copy_from_slice(&mask.data[src..src + crop.width as usize]);
        }
        CroppedMask {
            width: w,
            height: h,
            x0: x0.min(w),
            y0: y0.min(h),
            crop,
        }
    }

    fn full(&self) -> ImageU8 {
        let mut m = ImageU8::new(self.width, self.height, 1);
        for y in 0..self.crop.height {
            let dst = ((self.y0 + y) * self.width + self.x0) as usize;
            let src = (y * self.crop.width) as usize;
            m.data[dst..dst + self.crop.width as usize]
                .copy_from_slice(&self.crop.data[src..src + self.crop.width as usize]);
        }
        m
    }
}

/// State shared by the source (rendering) and the control (the daemon's session hooks).
struct Shared {
    showing: Showing,
    /// Per camera index, the room's truth once rendered: object-free image (camera format),
    /// object mask (of the still room: without the moving object).
    room_truth: BTreeMap<usize, (ImageU8, ImageU8)>,
    /// Per (slot, camera index) of the recording session, the moving object's true mask.
    dynamic_truth: BTreeMap<(u64, usize), CroppedMask>,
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
    moving: Option<SimMovingObject>,
}

/// The room's moving object as the source renders it.
struct Mover {
    /// The room with the ball on [`STUDIO_BALL_PATH_M`].
    scene: Scene,
    crossing_framesets: u32,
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
    /// The moving object, when the rig's `[sim.moving_object]` asks for one.
    mover: Option<Mover>,
    period_ns: i64,
}

/// Where along its path the moving object is in slot `slot` (0 = [`STUDIO_BALL_PATH_M`]`[0]`,
/// 1 = the other end): there in `crossing_framesets` slots, back in the next
/// `crossing_framesets − 1` (a triangle wave of period `2 (crossing_framesets − 1)`).
pub fn crossing_t(slot: u64, crossing_framesets: u32) -> f64 {
    let legs = u64::from(crossing_framesets.max(2) - 1);
    let phase = slot % (2 * legs);
    let along = if phase <= legs {
        phase
    } else {
        2 * legs - phase
    };
    along as f64 / legs as f64
}

/// The room the studio shows with its moving object on the studio's path, if the rig asks
/// for one (`[sim.moving_object]`).
pub fn studio_moving_room(rig: &Rig) -> Option<Scene> {
    rig.sim.as_ref()?.moving_object?;
    let mut scene = Scene::room(rig.sim.as_ref().map_or(0, |s| s.seed), true);
    scene.dynamic_path = Some(STUDIO_BALL_PATH_M);
    Some(scene.at(0.0))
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
        showing: Showing {
            show,
            start_ns: 0,
            recording: false,
        },
        room_truth: BTreeMap::new(),
        dynamic_truth: BTreeMap::new(),
    }));
    let moving = rig.sim.as_ref().and_then(|s| s.moving_object);
    let mover = moving.zip(studio_moving_room(rig)).map(|(m, scene)| Mover {
        scene,
        crossing_framesets: m.crossing_framesets,
    });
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
        mover,
        period_ns: slots.period_ns,
    };
    let control = StudioControl {
        shared,
        pinned: opts.pinned,
        session,
        period_ns: slots.period_ns,
        rig: rig.clone(),
        moving,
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
            recording: true,
        };
        s.dynamic_truth.clear();
        show
    }

    /// The rig's moving object (`[sim.moving_object]`), shown in the room; `None`: none.
    pub fn moving_object(&self) -> Option<SimMovingObject> {
        self.moving
    }

    /// After a session stopped: writes what it showed under `dir/`[`TRUTH_DIR`] and returns to
    /// the room. `rows`: the recording's frames as (frameset, rig camera index, trigger
    /// sequence, good). The dance's truth is keyed to the recorded framesets (`truth.json`,
    /// `observations.json`, `truth/camera-<i>.cameramodel`, as `parallax sim session` writes
    /// them); the room's is one object-free image and object mask per camera
    /// (`clean/<camera>.png`, `masks/<camera>.png`) plus `scene.json` (the array's pose in the
    /// room and the crate's box, world and rig frame); with a moving object also its mask in
    /// every recorded frame (`dynamic_masks/<camera>/<frameset>.png`) and, in `scene.json`, its
    /// path and each recorded frameset's place on it.
    pub fn finish(
        &self,
        dir: &Path,
        rows: &[(u64, usize, Option<u64>, bool)],
    ) -> Result<(), SimError> {
        let (showing, room_truth, dynamic_truth) = {
            let mut s = lock(&self.shared);
            let showing = std::mem::replace(
                &mut s.showing,
                Showing {
                    show: self.pinned.unwrap_or(StudioShow::Room),
                    start_ns: 0,
                    recording: false,
                },
            );
            let dynamic = std::mem::take(&mut s.dynamic_truth);
            (showing, s.room_truth.clone(), dynamic)
        };
        let out = dir.join(TRUTH_DIR);
        let seq0 = showing.start_ns.div_euclid(self.period_ns.max(1));
        match showing.show {
            StudioShow::Pattern => Ok(()),
            StudioShow::Dance => {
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
                let moving = match self.moving {
                    Some(m) => Some(self.write_dynamic_truth(
                        &out,
                        m,
                        seq0,
                        rows,
                        &dynamic_truth,
                        &world_from_rig,
                    )?),
                    None => None,
                };
                write_json(
                    &out.join("scene.json"),
                    &json!({
                        "scene": "room",
                        "world_from_rig": parallax_core::pose::RtJson::from(world_from_rig),
                        "removable_box": boxes,
                        "moving_object": moving,
                        "note": "simulator truth for scoring; the rig frame is the rig file's \
                                 (camera 0 for the shipped rigs)",
                    }),
                )
            }
        }
    }
}

impl StudioControl {
    /// Writes the moving object's mask of every recorded frame whose slot was rendered
    /// (`dynamic_masks/<camera>/<frameset>.png`) and returns `scene.json`'s `moving_object`.
    fn write_dynamic_truth(
        &self,
        out: &Path,
        m: SimMovingObject,
        seq0: i64,
        rows: &[(u64, usize, Option<u64>, bool)],
        masks: &BTreeMap<(u64, usize), CroppedMask>,
        world_from_rig: &Rt,
    ) -> Result<serde_json::Value, SimError> {
        let dir = out.join("dynamic_masks");
        let mut framesets: BTreeMap<u64, f64> = BTreeMap::new();
        let mut written = 0usize;
        for &(fs, ci, seq, _) in rows {
            let Some(slot) = seq.and_then(|s| s.checked_sub(seq0.max(0) as u64)) else {
                continue;
            };
            let (Some(mask), Some(cam)) = (masks.get(&(slot, ci)), self.rig.cameras.get(ci)) else {
                continue;
            };
            let cam_dir = dir.join(&cam.id);
            create_dir(&cam_dir)?;
            write_png_u8(&cam_dir.join(format!("{fs}.png")), &mask.full())?;
            framesets.insert(fs, crossing_t(slot, m.crossing_framesets));
            written += 1;
        }
        let rig_from_world = world_from_rig.inverse();
        let in_rig =
            STUDIO_BALL_PATH_M.map(|p| rig_from_world.transform(glam::DVec3::from(p)).to_array());
        Ok(json!({
            "object": "rolling_ball",
            "radius_m": studio_moving_room(&self.rig)
                .and_then(|s| s.objects.iter().find_map(|o| match o.shape {
                    crate::render::scene::Shape::Sphere { radius, .. }
                        if o.role == crate::render::scene::Role::Dynamic => Some(radius),
                    _ => None,
                })),
            "crossing_framesets": m.crossing_framesets,
            "path_world": STUDIO_BALL_PATH_M,
            "path_rig_frame": in_rig,
            "masks": written,
            "path_t_of_frameset": framesets,
            "note": "dynamic_masks/<camera>/<frameset>.png: 255 where the centre ray hits \
                     the moving object; the object-free truth is clean/<camera>.png",
        }))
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

    /// The still room through camera `ci` (cached: a static camera sees it the same way every
    /// time); records the camera's truth the first time.
    fn still_room(&mut self, req: &RenderRequest<'_>) -> ImageU8 {
        let ci = req.camera_index;
        if let Some((blur, img)) = self.room_cache.get(&ci) {
            if *blur == req.blur_px && img.channels == channels(req.pixel_format) {
                return img.clone();
            }
        }
        let cam = &self.cameras[ci];
        let world_from_cam = self.world_from_rig.compose(&cam.cam_from_rig.inverse());
        let rays = self.room_rays[ci]
            .get_or_insert_with(|| RayMap::new(&cam.lens, cam.width, cam.height, true));
        let f = self.room.render(rays, &world_from_cam, ROOM_SUPERSAMPLE);
        let mut rgb = f.rgb;
        crate::render::imaging::gaussian_blur(&mut rgb, req.blur_px);
        let img = to_format(rgb.to_u8(), req.pixel_format);
        let clean = to_format(f.clean_rgb.to_u8(), req.pixel_format);
        lock(&self.shared)
            .room_truth
            .insert(ci, (clean, f.object_mask));
        self.room_cache.insert(ci, (req.blur_px, img.clone()));
        img
    }

    fn room(&mut self, req: &RenderRequest<'_>, start_ns: i64, recording: bool) -> Payload {
        let ci = req.camera_index;
        let Some(cam) = self.cameras.get(ci) else {
            return super::source::blank(req);
        };
        if cam.width != req.width || cam.height != req.height {
            return super::source::blank(req);
        }
        let Some(crossing) = self.mover.as_ref().map(|m| m.crossing_framesets) else {
            return Payload::U8(self.still_room(req));
        };
        // The still room's truth (object-free image, crate mask) once per camera; the frames
        // themselves show the ball where it is in this slot.
        if !lock(&self.shared).room_truth.contains_key(&ci) {
            self.still_room(req);
        }
        let slot = (req.time_ns - start_ns)
            .div_euclid(self.period_ns.max(1))
            .max(0) as u64;
        let scene = match &self.mover {
            Some(m) => m.scene.at(crossing_t(slot, crossing)),
            None => return Payload::U8(self.still_room(req)),
        };
        let cam = &self.cameras[ci];
        let world_from_cam = self.world_from_rig.compose(&cam.cam_from_rig.inverse());
        let rays = self.room_rays[ci]
            .get_or_insert_with(|| RayMap::new(&cam.lens, cam.width, cam.height, true));
        let f = scene.render(rays, &world_from_cam, ROOM_SUPERSAMPLE);
        if recording {
            lock(&self.shared)
                .dynamic_truth
                .insert((slot, ci), CroppedMask::of(&f.dynamic_mask));
        }
        let mut rgb = f.rgb;
        crate::render::imaging::gaussian_blur(&mut rgb, req.blur_px);
        Payload::U8(to_format(rgb.to_u8(), req.pixel_format))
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
        let (show, start_ns, recording) = {
            let s = lock(&self.shared);
            (s.showing.show, s.showing.start_ns, s.showing.recording)
        };
        match show {
            StudioShow::Pattern => TestPattern.render(req),
            StudioShow::Dance => self.dance(req, start_ns),
            StudioShow::Room => self.room(req, start_ns, recording),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two GREY8 cameras of 160×120 (the small daemon array's lens at half its size), 10 Hz
    /// software trigger; `sim_extra` goes into `[sim]`.
    fn small_rig(sim_extra: &str) -> Rig {
        let (w, h) = (160u32, 120u32);
        let f = 1500.0 * w as f64 / 2048.0;
        let mut t = String::from(
            "[rig]\nid = \"studio-unit\"\nsync_tolerance_us = 200.0\n\n\
             [trigger]\nsource = \"software\"\nrate_hz = 10.0\n\n",
        );
        for i in 0..2 {
            t += &format!(
                "[[camera]]\nid = \"cam{i}\"\nbackend = \"sim\"\nserial = \"SU{i}\"\n\
                 resolution = [{w}, {h}]\npixel_format = \"GREY8\"\nfps = 10.0\n\
                 exposure_us = 2000.0\n\
                 lens = {{ model = \"LENSMODEL_PINHOLE\", intrinsics = [{f}, {f}, {}, {}] }}\n\
                 cam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}, 0.0, 0.0] }}\n\
                 tolerance = {{ rot_deg = 1.0, trans_mm = 2.0 }}\n\n",
                (w as f64 - 1.0) / 2.0,
                (h as f64 - 1.0) / 2.0,
                -120.0 * i as f64
            );
        }
        t += "[sim]\nseed = 3\n";
        t += sim_extra;
        Rig::parse(&t, "studio-unit.toml").unwrap_or_else(|e| panic!("{e}"))
    }

    fn request(rig: &Rig, ci: usize, time_ns: i64) -> RenderRequest<'_> {
        let c = &rig.cameras[ci];
        RenderRequest {
            camera_index: ci,
            camera_id: &c.id,
            frame_index: 0,
            time_ns,
            width: c.settings.width,
            height: c.settings.height,
            pixel_format: PixelFormat::Grey8,
            exposure_us: c.settings.exposure_us,
            gain_db: 0.0,
            blur_px: 0.0,
        }
    }

    fn image(p: Payload) -> ImageU8 {
        match p {
            Payload::U8(img) => img,
            _ => panic!("the studio renders 8-bit images"),
        }
    }

    fn set(m: &ImageU8) -> usize {
        m.data.iter().filter(|v| **v != 0).count()
    }

    #[test]
    fn crossing_goes_there_and_back() {
        let want = [
            0.0,
            1.0 / 3.0,
            2.0 / 3.0,
            1.0,
            2.0 / 3.0,
            1.0 / 3.0,
            0.0,
            1.0 / 3.0,
        ];
        for (k, w) in want.iter().enumerate() {
            let t = crossing_t(k as u64, 4);
            assert!((t - w).abs() < 1e-12, "slot {k}: t = {t}, want {w}");
        }
        assert_eq!(crossing_t(0, 2), 0.0);
        assert_eq!(crossing_t(1, 2), 1.0);
        assert_eq!(crossing_t(2, 2), 0.0);
        assert_eq!(crossing_t(u64::MAX, 2), 1.0);
    }

    #[test]
    fn cropped_masks_give_back_the_mask() {
        let mut m = ImageU8::new(7, 5, 1);
        assert_eq!(CroppedMask::of(&m).full(), m, "an empty mask");
        for (x, y) in [(2, 1), (5, 3), (3, 2)] {
            m.data[y * 7 + x] = 255;
        }
        let c = CroppedMask::of(&m);
        assert_eq!((c.x0, c.y0, c.crop.width, c.crop.height), (2, 1, 4, 3));
        assert_eq!(c.full(), m);
    }

    /// The ball crosses most of the view: at its path's ends and middle it covers at least
    /// this share of a camera's pixels (it is ~1/10 of the view's width across).
    const MIN_BALL_SHARE: f64 = 0.01;

    #[test]
    fn the_moving_object_moves_per_frameset_and_its_masks_are_written() {
        let rig = small_rig("moving_object = { crossing_framesets = 3 }\n");
        let (mut src, control) = studio(&rig, &StudioOptions::default()).unwrap();
        assert_eq!(
            control.moving_object().map(|m| m.crossing_framesets),
            Some(3)
        );
        let period = src.period_ns;
        let start = 10 * period;
        assert_eq!(control.begin(StudioShow::Room, start), StudioShow::Room);
        // Slots 0..4 of camera 0 (mid-exposure times inside each slot), camera 1 in slot 0.
        let frames: Vec<ImageU8> = (0..4)
            .map(|k| image(src.render(&request(&rig, 0, start + k * period + period / 4))))
            .collect();
        src.render(&request(&rig, 1, start + period / 4));
        assert_ne!(frames[0], frames[1], "the ball moved between slots 0 and 1");
        assert_ne!(frames[1], frames[2]);
        assert_eq!(frames[1], frames[3], "slot 3 is back where slot 1 was");
        let dir = std::env::temp_dir().join(format!("parallax-studio-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // Recorded framesets 5..8 from triggers 10..13 (slot = trigger − 10); camera 1 only in
        // the first; one row without a trigger sequence.
        let mut rows: Vec<(u64, usize, Option<u64>, bool)> =
            (0..4).map(|k| (5 + k, 0, Some(10 + k), true)).collect();
        rows.push((5, 1, Some(10), true));
        rows.push((9, 0, None, true));
        control.finish(&dir, &rows).unwrap();
        let truth = dir.join(TRUTH_DIR);
        let read = |p: &Path| {
            let (width, height, channels, data) =
                super::super::files::read_png(p).unwrap_or_else(|e| panic!("{e}"));
            ImageU8 {
                width,
                height,
                channels,
                data: data.into_iter().map(|v| v as u8).collect(),
            }
        };
        let masks: Vec<ImageU8> = (5..9)
            .map(|fs| read(&truth.join("dynamic_masks/cam0").join(format!("{fs}.png"))))
            .collect();
        let pixels = (masks[0].width * masks[0].height) as f64;
        for (k, m) in masks.iter().enumerate() {
            let share = set(m) as f64 / pixels;
            assert!(
                share >= MIN_BALL_SHARE,
                "frameset {}: the ball covers {share:.4} of the view < {MIN_BALL_SHARE}",
                5 + k
            );
        }
        assert_ne!(masks[0], masks[2], "the ball's mask moves with it");
        assert_eq!(masks[1], masks[3]);
        assert!(truth.join("dynamic_masks/cam1/5.png").is_file());
        assert!(!truth.join("dynamic_masks/cam0/9.png").exists());
        // The still room's truth as before: object-free image and crate mask per camera.
        for d in ["clean", "masks"] {
            assert!(truth.join(d).join("cam0.png").is_file(), "{d}/cam0.png");
        }
        let scene: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(truth.join("scene.json")).unwrap())
                .unwrap();
        let mo = &scene["moving_object"];
        assert_eq!(mo["crossing_framesets"], 3, "{scene}");
        assert_eq!(mo["masks"], 5, "{scene}");
        assert_eq!(mo["path_t_of_frameset"]["7"], 1.0, "{scene}");
        // Where the ball is not, the frame is the still room's.
        let still = src.room_cache.get(&0).map(|c| c.1.clone()).unwrap();
        let near = |m: &ImageU8, i: usize| {
            let (w, h) = (m.width as i64, m.height as i64);
            let (x, y) = ((i as i64) % w, (i as i64) / w);
            (-2..=2).any(|dy| {
                (-2..=2).any(|dx| {
                    let (u, v) = (x + dx, y + dy);
                    u >= 0 && v >= 0 && u < w && v < h && m.data[(v * w + u) as usize] != 0
                })
            })
        };
        let differs_far = frames[0]
            .data
            .iter()
            .zip(&still.data)
            .enumerate()
            .filter(|(i, (a, b))| a != b && !near(&masks[0], *i))
            .count();
        // The ball's shadow on the floor also differs; it lies below and beside the ball.
        assert!(
            (differs_far as f64) < 0.5 * set(&masks[0]) as f64,
            "{differs_far} pixels away from the ball differ from the still room"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn without_a_moving_object_the_room_is_rendered_once() {
        let rig = small_rig("");
        let (mut src, control) = studio(&rig, &StudioOptions::default()).unwrap();
        assert!(control.moving_object().is_none());
        control.begin(StudioShow::Room, 0);
        let a = image(src.render(&request(&rig, 0, 1000)));
        assert_eq!(src.room_cache.len(), 1, "cached");
        let b = image(src.render(&request(&rig, 0, 5 * src.period_ns + 1000)));
        assert_eq!(a, b, "a still room looks the same in every slot");
        assert!(lock(&src.shared).dynamic_truth.is_empty());
        let dir =
            std::env::temp_dir().join(format!("parallax-studio-still-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        control.finish(&dir, &[(0, 0, Some(0), true)]).unwrap();
        assert!(!dir.join(TRUTH_DIR).join("dynamic_masks").exists());
        let scene: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(TRUTH_DIR).join("scene.json")).unwrap(),
        )
        .unwrap();
        assert!(scene["moving_object"].is_null(), "{scene}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
