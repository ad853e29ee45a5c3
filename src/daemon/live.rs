//! Work the daemon does beside capture while it records: live calibration guidance during a
//! calibration session (the target detector on the previews' full-resolution frames,
//! `parallax_calib::guide`), and drift detection during a scene session with a calibration
//! (`parallax_calib::drift`). One worker thread; the pipeline's grouping thread only hands it
//! clones of framesets through a queue of one (a frameset arriving while the worker is busy is
//! skipped), so capture never waits for it.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, Receiver, Sender};
use parallax_calib::dataset::{Board, CameraSpec, RigTolerance};
use parallax_calib::detect::{detector_for, Detector, GrayImage};
use parallax_calib::drift::{DriftDetector, DriftOptions, DriftStatus};
use parallax_calib::guide::{Guide, GuideOptions, GuideReport};
use parallax_calib::{CalibratedCamera, Target};
use parallax_core::{Frame, ImageU8, Rig};
use serde::Serialize;

use crate::capture::frameset::Frameset;
use crate::capture::pipeline::{
    frame_image, EventEmitter, FeatureDetector, FramesetTap, Pipeline, PREVIEW_INTERVAL,
};
use crate::record::{Event, SessionKind};

/// What `/status` shows of the live work (`calibration_guide`, `drift`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct LiveStatus {
    pub calibration_guide: Option<GuideReport>,
    pub drift: Option<DriftStatus>,
    /// The last error of the live work (a detector or solver failure), if any.
    pub error: Option<String>,
    /// Framesets handed to the worker and not yet finished (0: what it shows is up to date
    /// with every frameset it took; a frameset offered while it was busy was skipped).
    pub jobs_pending: usize,
}

/// What the daemon was started with for the live work.
pub struct LiveOptions {
    /// The calibration target (guidance is off without one).
    pub target: Option<Target>,
    pub guide: GuideOptions,
    /// The calibration the scene recordings are checked against (drift is off without one).
    pub calibration: Option<Vec<CalibratedCamera>>,
    pub drift: DriftOptions,
}

/// The live worker's handle.
pub struct Live {
    status: Arc<Mutex<LiveStatus>>,
    pending: Arc<AtomicUsize>,
    handle: Option<JoinHandle<()>>,
    stop: Option<Sender<Job>>,
}

struct Job {
    session: String,
    kind: SessionKind,
    set: Frameset<Frame>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Hands framesets to the worker (see the module docs).
struct Tap {
    tx: Sender<Job>,
    pending: Arc<AtomicUsize>,
    guide: bool,
    drift_every: Option<u64>,
    /// Guidance looks at most once per preview interval.
    next_guide: Instant,
}

impl FramesetTap for Tap {
    fn offer(&mut self, recording: Option<(&str, SessionKind)>, set: &Frameset<Frame>) {
        let Some((session, kind)) = recording else {
            return;
        };
        let wanted = match kind {
            SessionKind::Calibration => self.guide && Instant::now() >= self.next_guide,
            SessionKind::Scene => self
                .drift_every
                .is_some_and(|n| set.index.is_multiple_of(n)),
            #[allow(unreachable_patterns)]
            _ => false,
        };
        if !wanted || !self.tx.is_empty() {
            return;
        }
        if kind == SessionKind::Calibration {
            self.next_guide = Instant::now() + PREVIEW_INTERVAL;
        }
        self.pending.fetch_add(1, Ordering::SeqCst);
        if self
            .tx
            .try_send(Job {
                session: session.to_string(),
                kind,
                set: set.clone(),
            })
            .is_err()
        {
            self.pending.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

/// Per camera, the corners the guide last detected (`None`: no target seen yet).
type SharedCorners = Arc<Mutex<Vec<Option<Vec<[f64; 2]>>>>>;

/// The guide's latest corners per camera, for the pipeline's coverage grid in `/status`.
struct Corners(SharedCorners);

impl FeatureDetector for Corners {
    fn detect(&mut self, camera: usize, _image: &ImageU8) -> Vec<[f64; 2]> {
        lock(&self.0)
            .get_mut(camera)
            .and_then(|c| c.take())
            .unwrap_or_default()
    }
}

/// The guide's camera specs from a rig: ids = rig indices (as `parallax calibrate --session`
/// numbers them), nominal lenses' focal lengths as estimates, nominal poses as priors.
pub fn guide_cameras(rig: &Rig) -> anyhow::Result<Vec<CameraSpec>> {
    rig.cameras
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let f = c
                .lens
                .as_ref()
                .and_then(|l| l.intrinsics.first().copied())
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "rig camera `{}` has no nominal lens: live calibration guidance needs \
                         its focal length",
                        c.id
                    )
                })?;
            Ok(CameraSpec {
                id: i as i64,
                image_width: c.settings.width,
                image_height: c.settings.height,
                focal_estimate_px: f,
                nominal_rt_cam_from_rig: rig.nominal_cam_from_rig(i),
                lensmodel: None,
            })
        })
        .collect()
}

/// The rig's tolerance as the dataset prior's (per component, the loosest camera's).
pub fn rig_tolerance(rig: &Rig) -> Option<RigTolerance> {
    let tols: Vec<_> = rig.cameras.iter().filter_map(|c| c.tolerance).collect();
    (!tols.is_empty()).then(|| RigTolerance {
        rot_deg: tols
            .iter()
            .map(|t| t.rot_rad.to_degrees())
            .fold(0.0, f64::max),
        trans_mm: tols.iter().map(|t| t.trans_m * 1e3).fold(0.0, f64::max),
    })
}

fn board_of(target: &Target) -> Option<Board> {
    match *target {
        Target::Chessboard {
            rows,
            cols,
            square_m,
        } => Some(Board {
            rows: rows as usize,
            cols: cols as usize,
            spacing_m: square_m,
        }),
        // AprilGrid corners sit on a finer lattice (see calib's session docs); not yet here.
        Target::Aprilgrid { .. } => None,
    }
}

impl Live {
    /// Starts the worker and installs its tap (and the coverage detector) on `pipeline`.
    pub fn start(pipeline: &Pipeline, opts: LiveOptions) -> anyhow::Result<Live> {
        let rig = pipeline.rig().clone();
        let status = Arc::new(Mutex::new(LiveStatus::default()));
        let guide_setup = match &opts.target {
            Some(t) => {
                let board = board_of(t).ok_or_else(|| {
                    anyhow::anyhow!(
                        "live calibration guidance supports chessboard targets only (for now)"
                    )
                })?;
                Some((t.clone(), board, guide_cameras(&rig)?))
            }
            None => None,
        };
        let drift = match opts.calibration {
            Some(cams) => Some(DriftDetector::new(cams, opts.drift.clone())?),
            None => None,
        };
        let (tx, rx) = bounded::<Job>(1);
        let corners = Arc::new(Mutex::new(vec![None; rig.cameras.len()]));
        if guide_setup.is_some() {
            pipeline.set_detector(Box::new(Corners(corners.clone())));
        }
        let pending = Arc::new(AtomicUsize::new(0));
        pipeline.set_tap(Box::new(Tap {
            tx: tx.clone(),
            pending: pending.clone(),
            guide: guide_setup.is_some(),
            drift_every: drift.is_some().then_some(opts.drift.subsample),
            next_guide: Instant::now(),
        }));
        let worker = Worker {
            rig,
            status: status.clone(),
            emitter: pipeline.event_emitter(),
            guide_setup,
            guide_opts: opts.guide,
            guide: None,
            drift,
            session: String::new(),
            corners,
            pending: pending.clone(),
        };
        let handle = std::thread::Builder::new()
            .name("live".into())
            .spawn(move || worker.run(rx))?;
        Ok(Live {
            status,
            pending,
            handle: Some(handle),
            stop: Some(tx),
        })
    }

    pub fn status(&self) -> LiveStatus {
        let mut s = lock(&self.status).clone();
        s.jobs_pending = self.pending.load(Ordering::SeqCst);
        s
    }
}

impl Drop for Live {
    fn drop(&mut self) {
        // The tap in the pipeline keeps a sender; the worker polls for shutdown.
        self.stop.take();
        if let Some(h) = self.handle.take() {
            if h.is_finished() {
                let _ = h.join();
            }
        }
    }
}

/// How often the worker checks whether its queue's senders are gone.
const WORKER_POLL: Duration = Duration::from_millis(200);

struct Worker {
    rig: Rig,
    status: Arc<Mutex<LiveStatus>>,
    emitter: EventEmitter,
    guide_setup: Option<(Target, Board, Vec<CameraSpec>)>,
    guide_opts: GuideOptions,
    guide: Option<Guide>,
    drift: Option<DriftDetector>,
    session: String,
    corners: SharedCorners,
    /// The tap's count of jobs handed over and not finished.
    pending: Arc<AtomicUsize>,
}

fn gray_of(img: &ImageU8) -> GrayImage {
    let ch = img.channels.max(1) as usize;
    let mut g = GrayImage::new(img.width, img.height);
    for (o, px) in g.data.iter_mut().zip(img.data.chunks_exact(ch)) {
        *o = px.iter().map(|&v| v as f32).sum::<f32>() / (255.0 * ch as f32);
    }
    g
}

impl Worker {
    fn run(mut self, rx: Receiver<Job>) {
        let detector = self.guide_setup.as_ref().map(|(t, _, _)| detector_for(t));
        loop {
            match rx.recv_timeout(WORKER_POLL) {
                Ok(job) => {
                    if job.session != self.session {
                        self.session = job.session.clone();
                        self.guide = None;
                        if let Some(d) = self.drift.as_mut() {
                            d.reset();
                        }
                    }
                    let r = match job.kind {
                        SessionKind::Calibration => match &detector {
                            Some(d) => self.guide_step(d.as_ref(), &job.set),
                            None => Ok(()),
                        },
                        _ => self.drift_step(&job.set),
                    };
                    if let Err(e) = r {
                        lock(&self.status).error = Some(format!("{e:#}"));
                    }
                    self.pending.fetch_sub(1, Ordering::SeqCst);
                }
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => return,
            }
        }
    }

    fn guide_step(&mut self, det: &dyn Detector, set: &Frameset<Frame>) -> anyhow::Result<()> {
        let Some((target, board, cams)) = &self.guide_setup else {
            return Ok(());
        };
        if self.guide.is_none() {
            self.guide = Some(Guide::new(cams.clone(), *board, self.guide_opts.clone())?);
        }
        let mut views = vec![None; cams.len()];
        for (c, m) in set.members.iter().enumerate().take(cams.len()) {
            let Some(m) = m else { continue };
            if m.item.flags.is_bad() {
                continue;
            }
            let Some(img) = frame_image(&m.item) else {
                continue;
            };
            let obs = det.detect(&gray_of(&img), target)?;
            if let Some(o) = obs.filter(|o| o.anchored) {
                lock(&self.corners)[c] = Some(o.points.iter().map(|p| p.q).collect());
                views[c] = Some(o.dense(target));
            }
        }
        let Some(guide) = self.guide.as_mut() else {
            return Ok(());
        };
        if !guide.add_frameset(views)? {
            return Ok(());
        }
        let report = guide.update();
        let next = report.next_pose.as_ref().map(|p| {
            format!(
                "camera {}: board centre at ({:.0}%, {:.0}%) of the image, tilted {:.0}° about {}",
                self.rig
                    .cameras
                    .get(p.camera as usize)
                    .map_or(p.camera.to_string(), |c| c.id.clone()),
                p.centre_frac[0] * 100.0,
                p.centre_frac[1] * 100.0,
                p.tilt_deg,
                p.tilt_axis
            )
        });
        self.emitter.emit(Event::CalibrationGuidance {
            poses: report.poses,
            done: report.done,
            worst_sigma_px: report.worst_sigma_px,
            next,
        });
        lock(&self.status).calibration_guide = Some(report);
        Ok(())
    }

    fn drift_step(&mut self, set: &Frameset<Frame>) -> anyhow::Result<()> {
        let Some(det) = self.drift.as_mut() else {
            return Ok(());
        };
        // Calibration ids are rig indices.
        let imgs: Vec<Option<ImageU8>> = det
            .camera_ids()
            .iter()
            .map(|&id| {
                let m = set.members.get(id as usize)?.as_ref()?;
                if m.item.flags.is_bad() {
                    return None;
                }
                frame_image(&m.item)
            })
            .collect();
        let refs: Vec<Option<&ImageU8>> = imgs.iter().map(|i| i.as_ref()).collect();
        let sample = det.process(set.index, &refs)?;
        for a in &sample.alerts {
            self.emitter.emit(Event::CameraDrift {
                camera: self
                    .rig
                    .cameras
                    .get(a.camera as usize)
                    .map_or(a.camera.to_string(), |c| c.id.clone()),
                frameset: a.frameset,
                rotation_deg: a.rotation_deg,
                angle_deg: a.angle_deg,
                tolerance_deg: a.tolerance_deg,
            });
        }
        lock(&self.status).drift = Some(det.status());
        Ok(())
    }
}
