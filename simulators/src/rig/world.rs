//! The simulated rig's state on a virtual clock: per-camera timing, faults, plug state and
//! frame queues. Shared by the backend, every open camera and the trigger behind one mutex.
//!
//! Timing model of one exposure of camera `c` (all true-time ns; true time = host monotonic):
//! * start: triggered `t_fire + latency_c + N(0, jitter_c)` (never before `t_fire`), or
//!   free-run `phase_c + k · period_c`, with `period_c = (1/fps) / (1 + drift_c)` (the sensor
//!   runs on the device clock);
//! * `device_ns = device_clock_c(start + exposure / 2)` — the mid-exposure stamp, flagged
//!   `TS_MID_EXPOSURE`, with `device_clock(t) = t · (1 + drift_ppm·1e-6) + offset`;
//! * arrival `host_mono_ns = start + exposure + host_latency_c + N(0, host_jitter_c)`, kept in
//!   FIFO order per camera; `realtime_ns = host_mono_ns + REALTIME_EPOCH_NS`.
//!
//! Faults: a frame is dropped (its device sequence number is used, it never arrives) with
//! `drop_rate`, or starts a burst of `burst_len` drops with `burst_rate`; a delivered frame is
//! corrupt (ERROR|CORRUPT, bottom quarter of the image zeroed or bytes truncated) with
//! `corrupt_rate`. Unplug events count exposure slots (trigger number, or free-run frame
//! index): from `at_frame` the camera is gone (open handles return Disconnected forever,
//! queued frames are lost), from `at_frame + down_frames` it is back with a new enumeration
//! index, the same serial, and its sequence restarting at 0.

use std::collections::VecDeque;

use parallax_core::frame::{Frame, FrameFlags, Payload, PixelFormat};
use parallax_core::image::ImageU8;
use parallax_core::rig::{CameraSettings, CameraSpec, CameraTrigger, DeviceMatch, Rig};
use parallax_core::rig::{SimCamera, TriggerKind, UnplugEvent};
use parallax_core::time::NS_PER_SEC;
use parallax_core::Rng;

use super::source::{FrameSource, RenderRequest};

/// Host wall clock at virtual time 0: 2026-01-01T00:00:00Z, so realtime stamps look real.
pub const REALTIME_EPOCH_NS: i64 = 1_767_225_600 * NS_PER_SEC;

/// Rng stream labels per camera (`camera_index * STREAMS + label`), distinct from core's.
const STREAMS: u64 = 8;
const STREAM_TIMING: u64 = 3;
const STREAM_FAULTS: u64 = 4;
const STREAM_PHASE: u64 = 5;
const STREAM_PIXELS: u64 = 6;

/// One simulated camera device.
pub(crate) struct CamState {
    pub spec: CameraSpec,
    pub truth: SimCamera,
    pub info_serial: Option<String>,
    pub info_by_id: Option<String>,
    pub info_ip: Option<String>,
    pub enum_index: u32,
    pub plugged: bool,
    /// Bumped at every unplug: handles from an older epoch are dead.
    pub epoch: u64,
    /// Whether a handle of the current epoch is open.
    pub open: bool,
    pub streaming: bool,
    pub settings: CameraSettings,
    /// Next device sequence number (counts from stream start, restarts on replug).
    pub device_seq: u64,
    /// Exposures since creation, for the renderer and free-run unplug slots.
    pub frame_index: u64,
    pub burst_left: u32,
    pub restarted: bool,
    pub queue: VecDeque<Frame>,
    pub last_arrival_ns: i64,
    /// Free-run: true time of the first exposure slot, and the next slot number.
    pub free_phase_ns: i64,
    pub free_next_slot: u64,
    rng_timing: Rng,
    rng_faults: Rng,
}

impl CamState {
    pub fn free_running(&self, rig_trigger: TriggerKind) -> bool {
        self.settings.trigger == CameraTrigger::FreeRun || rig_trigger == TriggerKind::FreeRun
    }

    /// True start time of free-run slot `k`.
    pub fn free_slot_start_ns(&self, k: u64) -> i64 {
        let period_ns = NS_PER_SEC as f64 / self.settings.fps / (1.0 + self.truth.drift_ppm * 1e-6);
        self.free_phase_ns + (k as f64 * period_ns).round() as i64
    }
}

pub(crate) struct World {
    pub seed: u64,
    pub now_ns: i64,
    pub trigger_kind: TriggerKind,
    pub trigger_period_ns: i64,
    pub armed: bool,
    pub trigger_seq: u64,
    pub next_enum_index: u32,
    pub cams: Vec<CamState>,
    pub unplug: Vec<UnplugEvent>,
    pub source: Box<dyn FrameSource>,
}

/// Serial a sim camera reports: its `serial` match, else one derived from rig and camera id.
fn sim_serial(rig: &Rig, spec: &CameraSpec) -> String {
    match &spec.device {
        DeviceMatch::Serial(s) => s.clone(),
        _ => format!("SIM-{}-{}", rig.id, spec.id),
    }
}

impl World {
    pub fn new(rig: &Rig, source: Box<dyn FrameSource>) -> Option<World> {
        let sim = rig.sim.as_ref()?;
        let trigger_period_ns = rig
            .trigger
            .rate_hz
            .map_or(0, |hz| (NS_PER_SEC as f64 / hz).round() as i64);
        let mut cams = Vec::new();
        let mut next_enum_index = 0;
        for (spec, truth) in rig.cameras.iter().zip(&sim.cameras) {
            if spec.backend != parallax_core::rig::Backend::Sim {
                continue;
            }
            let base = spec.index as u64 * STREAMS;
            let mut phase_rng = Rng::derive(sim.seed, base + STREAM_PHASE);
            let period_ns = NS_PER_SEC as f64 / spec.settings.fps;
            cams.push(CamState {
                info_serial: Some(sim_serial(rig, spec)),
                info_by_id: match &spec.device {
                    DeviceMatch::ById(p) => Some(p.clone()),
                    _ => None,
                },
                info_ip: match &spec.device {
                    DeviceMatch::Ip(ip) => Some(ip.clone()),
                    _ => None,
                },
                spec: spec.clone(),
                truth: truth.clone(),
                enum_index: next_enum_index,
                plugged: true,
                epoch: 0,
                open: false,
                streaming: false,
                settings: spec.settings.clone(),
                device_seq: 0,
                frame_index: 0,
                burst_left: 0,
                restarted: false,
                queue: VecDeque::new(),
                last_arrival_ns: i64::MIN,
                free_phase_ns: (phase_rng.uniform() * period_ns).round() as i64,
                free_next_slot: 0,
                rng_timing: Rng::derive(sim.seed, base + STREAM_TIMING),
                rng_faults: Rng::derive(sim.seed, base + STREAM_FAULTS),
            });
            next_enum_index += 1;
        }
        Some(World {
            seed: sim.seed,
            now_ns: 0,
            trigger_kind: rig.trigger.kind,
            trigger_period_ns,
            armed: false,
            trigger_seq: 0,
            next_enum_index,
            cams,
            unplug: sim.unplug.clone(),
            source,
        })
    }

    /// Applies unplug/replug for camera `ci` at exposure slot `slot`; returns whether it is
    /// plugged for that slot.
    fn update_plug(&mut self, ci: usize, slot: u64) -> bool {
        let rig_index = self.cams[ci].spec.index;
        let down = self.unplug.iter().any(|u| {
            u.camera == rig_index && slot >= u.at_frame && slot < u.at_frame + u.down_frames
        });
        let cam = &mut self.cams[ci];
        if down && cam.plugged {
            cam.plugged = false;
            cam.epoch += 1;
            cam.open = false;
            cam.streaming = false;
            cam.queue.clear();
        } else if !down && !cam.plugged {
            cam.plugged = true;
            cam.enum_index = self.next_enum_index;
            self.next_enum_index += 1;
            cam.device_seq = 0;
            cam.restarted = true;
            cam.settings = cam.spec.settings.clone();
        }
        cam.plugged
    }

    /// One exposure of camera `ci` starting at true time `start_ns`.
    fn expose(&mut self, ci: usize, start_ns: i64, trigger_seq: Option<u64>) {
        let seed = self.seed;
        let cam = &mut self.cams[ci];
        let frame_index = cam.frame_index;
        cam.frame_index += 1;
        let s = cam.settings.clone();
        let exposure_ns = (s.exposure_us * 1e3).round() as i64;
        let mid_ns = start_ns + exposure_ns / 2;
        let device_ns = cam.truth.device_ns(mid_ns);
        let host_delay = cam.truth.host_latency_ns + cam.rng_timing.gauss(cam.truth.host_jitter_ns);
        let arrival = (start_ns + exposure_ns + host_delay.max(0.0).round() as i64)
            .max(cam.last_arrival_ns.saturating_add(1));

        // Faults: always draw all three numbers so one rate does not shift the others' streams.
        let (u_burst, u_drop, u_corrupt) = (
            cam.rng_faults.uniform(),
            cam.rng_faults.uniform(),
            cam.rng_faults.uniform(),
        );
        let sequence = cam.device_seq;
        cam.device_seq += 1;
        let dropped = if cam.burst_left > 0 {
            cam.burst_left -= 1;
            true
        } else if u_burst < cam.truth.burst_rate && cam.truth.burst_len > 0 {
            cam.burst_left = cam.truth.burst_len - 1;
            true
        } else {
            u_drop < cam.truth.drop_rate
        };
        if dropped {
            return;
        }
        cam.last_arrival_ns = arrival;
        let corrupt = u_corrupt < cam.truth.corrupt_rate;

        let req = RenderRequest {
            camera_index: cam.spec.index,
            camera_id: &cam.spec.id,
            frame_index,
            time_ns: mid_ns,
            width: s.width,
            height: s.height,
            pixel_format: drawn_format(s.pixel_format),
            exposure_us: s.exposure_us,
            gain_db: s.gain_db,
            blur_px: cam.truth.blur_px,
        };
        let mut payload = self.source.render(&req);
        let cam = &mut self.cams[ci];
        if let Payload::U8(img) = &mut payload {
            let mut rng = Rng::derive(
                seed,
                (cam.spec.index as u64 * STREAMS + STREAM_PIXELS) << 32
                    | (frame_index & 0xFFFF_FFFF),
            );
            apply_sensor(img, &cam.truth, s.exposure_us, s.gain_db, &mut rng);
        }
        let mut payload = read_out(payload, s.pixel_format);
        let mut flags = FrameFlags::TS_MID_EXPOSURE;
        if corrupt {
            flags |= FrameFlags::ERROR | FrameFlags::CORRUPT;
            damage(&mut payload);
        }
        if cam.restarted {
            flags |= FrameFlags::RESTARTED;
            cam.restarted = false;
        }
        cam.queue.push_back(Frame {
            camera_id: cam.spec.id.clone(),
            sequence,
            trigger_seq,
            device_ns,
            host_mono_ns: arrival,
            realtime_ns: arrival + REALTIME_EPOCH_NS,
            exposure_us: s.exposure_us,
            gain_db: s.gain_db,
            flags,
            pixel_format: s.pixel_format,
            width: s.width,
            height: s.height,
            payload,
        });
    }

    /// A trigger at the current time for every triggered camera.
    pub fn fire(&mut self) -> u64 {
        let (seq, now) = (self.trigger_seq, self.now_ns);
        self.fire_at(seq, now);
        seq
    }

    /// Trigger `seq` at true time `t_fire` (which may lie before the clock: a trigger box's
    /// pulse is reported after its edge) for every triggered camera; the next [`Self::fire`]
    /// is `seq + 1`.
    pub fn fire_at(&mut self, seq: u64, t_fire: i64) {
        self.trigger_seq = seq + 1;
        for ci in 0..self.cams.len() {
            if self.cams[ci].free_running(self.trigger_kind) {
                continue;
            }
            if !self.update_plug(ci, seq) || !self.cams[ci].streaming {
                continue;
            }
            let cam = &mut self.cams[ci];
            let delay =
                cam.truth.trigger_latency_ns + cam.rng_timing.gauss(cam.truth.trigger_jitter_ns);
            let start = t_fire + delay.max(0.0).round() as i64;
            self.expose(ci, start, Some(seq));
        }
    }

    /// Moves the clock to `t_ns` (never back), running free-run exposures that start by then.
    pub fn advance_to(&mut self, t_ns: i64) {
        if t_ns < self.now_ns {
            return;
        }
        for ci in 0..self.cams.len() {
            if !self.cams[ci].free_running(self.trigger_kind) {
                continue;
            }
            loop {
                let slot = self.cams[ci].free_next_slot;
                let start = self.cams[ci].free_slot_start_ns(slot);
                if start > t_ns {
                    break;
                }
                self.cams[ci].free_next_slot += 1;
                if self.update_plug(ci, slot) && self.cams[ci].streaming {
                    self.expose(ci, start, None);
                }
            }
        }
        self.now_ns = t_ns;
    }
}

/// Exposure scaling, gain, vignetting and gaussian noise on an 8-bit image, in place.
fn apply_sensor(
    img: &mut ImageU8,
    truth: &SimCamera,
    exposure_us: f64,
    gain_db: f64,
    rng: &mut Rng,
) {
    let scale = exposure_us / truth.reference_exposure_us * 10f64.powf(gain_db / 20.0);
    let identity =
        (scale - 1.0).abs() < 1e-12 && truth.vignetting == 0.0 && truth.pixel_noise_dn == 0.0;
    if identity {
        return;
    }
    let cx = (img.width as f64 - 1.0) / 2.0;
    let cy = (img.height as f64 - 1.0) / 2.0;
    let r2_corner = (cx * cx + cy * cy).max(1.0);
    for y in 0..img.height {
        for x in 0..img.width {
            let r2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
            let g = scale * (1.0 - truth.vignetting * r2 / r2_corner);
            for c in 0..img.channels {
                let v = img.get(x, y, c) as f64 * g + rng.gauss(truth.pixel_noise_dn);
                img.set(x, y, c, v.round().clamp(0.0, 255.0) as u8);
            }
        }
    }
}

/// What a corrupt frame looks like: images lose their bottom quarter (a torn transfer), raw
/// bytes are cut to half (a truncated JPEG).
fn damage(payload: &mut Payload) {
    fn zero_bottom<T: Copy + Default>(data: &mut [T]) {
        let n = data.len();
        for v in &mut data[n - n / 4..] {
            *v = T::default();
        }
    }
    match payload {
        Payload::Bytes(b) => b.truncate(b.len() / 2),
        Payload::U8(i) => zero_bottom(&mut i.data),
        Payload::U16(i) => zero_bottom(&mut i.data),
        Payload::F32(i) => zero_bottom(&mut i.data),
    }
}

/// Formats the sim can deliver when the source can draw them (see [`drawn_format`]).
pub(crate) fn check_format(source: &dyn FrameSource, f: PixelFormat) -> bool {
    source.supports(drawn_format(f))
}

/// What the frame source draws for a camera delivering `f`: a Bayer sensor sees the scene in
/// colour (RGB8, sampled through its mosaic by [`read_out`]), a GREY16 sensor in GREY8
/// (widened by [`read_out`]); every other format is drawn as itself.
pub(crate) fn drawn_format(f: PixelFormat) -> PixelFormat {
    match f {
        f if f.bayer_pattern().is_some() => PixelFormat::Rgb8,
        PixelFormat::Grey16 => PixelFormat::Grey8,
        f => f,
    }
}

/// Raw response (R, G, B) of a colour sensor's sites to the simulated scene's white, before any
/// white balance: green filters pass most, red and blue less (daylight on typical CMOS
/// sensors: R/G ≈ 0.5–0.6, B/G ≈ 0.7–0.8). So a simulated mosaic jumps from site to site as a
/// real one does, and a reader that does not demosaic sees the 2×2 pattern.
const CFA_RESPONSE: [f32; 3] = [0.55, 1.0, 0.75];

/// The sensor's readout of a drawn (and noised) image in the camera's format `f`: a Bayer
/// camera keeps each pixel's own colour (one channel, scaled by [`CFA_RESPONSE`]), a GREY16 camera spreads the 8-bit
/// value over the full 16-bit range (`v · 257`, so 255 → 65535). Other payloads pass.
pub(crate) fn read_out(payload: Payload, f: PixelFormat) -> Payload {
    match (payload, f.bayer_pattern()) {
        (Payload::U8(img), Some(pattern)) => {
            let mut raw = parallax_core::bayer::mosaic(&img, pattern);
            for y in 0..raw.height {
                for x in 0..raw.width {
                    let gain = match pattern.colour_at(x, y) {
                        parallax_core::CfaColour::Red => CFA_RESPONSE[0],
                        parallax_core::CfaColour::Green => CFA_RESPONSE[1],
                        parallax_core::CfaColour::Blue => CFA_RESPONSE[2],
                    };
                    let i = (y * raw.width + x) as usize;
                    raw.data[i] = (f32::from(raw.data[i]) * gain).round() as u8;
                }
            }
            Payload::U8(raw)
        }
        (Payload::U8(img), None) if f == PixelFormat::Grey16 && img.channels == 1 => {
            Payload::U16(parallax_core::Image {
                width: img.width,
                height: img.height,
                channels: 1,
                data: img.data.iter().map(|&v| u16::from(v) * 257).collect(),
            })
        }
        (p, _) => p,
    }
}
