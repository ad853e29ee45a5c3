//! Writes one session directory (layout and crash model: [`super`]).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::time::Instant;

use parallax_core::{Frame, Rig};
use serde::{Deserialize, Serialize};

use super::atomic::{free_bytes, sync_dir, write_atomic};
use super::encode::format_name;
use super::events::{Event, EventRecord};
use super::manifest::*;
use super::rows::{FrameRow, FRAMES_HEADER};
use super::store::{store_frames, Scratch, StoreJob, Throttle};
use super::RecordError;
use crate::frameset::Frameset;
use parallax_core::time::{host_mono_now_ns, realtime_now_ns};

/// Data is flushed to stable storage (syncfs + frames.csv) and the manifest counts refreshed at
/// least this often: bounds what a power cut can lose to one second.
pub const SYNC_INTERVAL_NS: i64 = 1_000_000_000;

/// Space held back in `.reserve` from the start of a session and released when the disk fills,
/// so the final manifest and the disk-full event can still be written. A manifest of 64 cameras
/// is ~10 KiB; 128 KiB leaves room for a tmpfs block size and the events line.
pub const RESERVE_BYTES: usize = 128 * 1024;

const RESERVE_FILE: &str = ".reserve";

/// How uncompressed 8/16-bit frames are stored (MJPEG is always stored as received, float
/// depth and YUYV raw). All lossless; they trade writer CPU for disk bandwidth. Measured by
/// `parallax bench capture` phase 5 (ratio; encode MB/s per core, one thread):
///
/// | images | png | rice | lz4 |
/// |---|---|---|---|
/// | sim board 1080p GREY8 | 1.64, 568 | 1.77, 304 | 1.08, 150 |
/// | real 8-bit TIFFs (Bouguet) | 1.78, 518 | 2.02, 284 | 1.11, 185 |
/// | sim room GREY16 (12-bit) | 1.26, 402 | 1.91, 601 | 1.02, 263 |
/// | real TUM VI GREY16 | 1.22, 430 | 1.38, 538 | 1.28, 145 |
/// | sim room Bayer RGGB8 (as grey) | 1.00, 535 | 1.72, 288 | 1.01, 301 |
///
/// The default stays PNG: on GREY8, what rigs record, it costs half of Rice's CPU per MB
/// for 90 % of its ratio, and every image tool reads it. Rice is the choice for 16-bit frames
/// (best ratio and fastest) and where disk, not CPU, is short.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageEncoding {
    /// Lossless PNG (`png` crate, fast zlib).
    #[default]
    Png,
    /// Bytes as received (no CPU; largest).
    Raw,
    /// Median-edge prediction + Rice codes in a `.pxc` container ([`super::codec`]): the best
    /// ratio of the candidates on every format measured.
    Rice,
    /// LZ4 in a `.pxc` container: cheap to decode, but noise leaves it little to find.
    Lz4,
}

impl ImageEncoding {
    /// Manifest spelling.
    pub fn name(self) -> &'static str {
        match self {
            ImageEncoding::Png => "png",
            ImageEncoding::Raw => "raw",
            ImageEncoding::Rice => "rice",
            ImageEncoding::Lz4 => "lz4",
        }
    }

    /// Every encoding, for benchmarks and tests that cover them all.
    pub const ALL: [ImageEncoding; 4] = [
        ImageEncoding::Raw,
        ImageEncoding::Png,
        ImageEncoding::Rice,
        ImageEncoding::Lz4,
    ];
}

/// How to start a session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionOptions {
    /// Directory name under the storage root; generated from the UTC time when `None`.
    pub id: Option<String>,
    #[serde(default)]
    pub kind: SessionKind,
    pub calibration_id: Option<String>,
    #[serde(default)]
    pub encoding: ImageEncoding,
    /// Write the block-aligned bulk of each frame file with `O_DIRECT`, bypassing the page
    /// cache (see [`super::store`]); buffered where the file system refuses it. On by default
    /// (JSON: omitted = `true`): a camera rig streams far more than the page cache can hold,
    /// and measured here direct writes kept up with the rig and with `dd` where buffered ones
    /// reached about half of `dd` (`parallax bench capture`, phase 2).
    #[serde(default = "direct_io_default")]
    pub direct_io: bool,
    /// Caps the rate the recorder writes frame files at, MB/s (10^6 bytes), as a disk of
    /// that speed would: leaves bandwidth to other work, and lets `parallax bench capture`
    /// measure the rig a slower disk sustains. `None` (default): as fast as the disk takes.
    #[serde(default)]
    pub write_limit_mb_s: Option<f64>,
    /// The command line that started the session (recorded in the manifest; see
    /// `parallax_core::command`): `parallax session record …`, or for a daemon the
    /// `parallax ctl … record start …` its API request amounts to. `None`: not known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
}

/// [`SessionOptions::direct_io`] when not given.
pub const DIRECT_IO_DEFAULT: bool = true;

fn direct_io_default() -> bool {
    DIRECT_IO_DEFAULT
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions {
            id: None,
            kind: SessionKind::default(),
            calibration_id: None,
            encoding: ImageEncoding::default(),
            direct_io: DIRECT_IO_DEFAULT,
            write_limit_mb_s: None,
            command: None,
        }
    }
}

/// Whether `id` is safe as a single path component and a CSV field.
pub fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 128
        && !id.starts_with('.')
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// UTC `YYYYMMDDTHHMMSSZ` for a realtime ns.
pub fn utc_stamp(realtime_ns: i64) -> String {
    let secs = realtime_ns.div_euclid(1_000_000_000);
    let days = secs.div_euclid(86_400);
    let sod = secs.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (proleptic Gregorian).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        sod / 3600,
        sod / 60 % 60,
        sod % 60
    )
}

/// What a session holds, whatever produced it: a rig file for the daemon, a phone export for
/// `parallax ingest`.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionLayout {
    pub rig_id: String,
    /// Rig file text, copied to `rig.toml`; `None` when the source has none (manifest
    /// `rig_file` is then empty).
    pub rig_toml: Option<String>,
    /// One per camera, in frameset member order; ids name the `cams/` directories.
    pub cameras: Vec<ManifestCamera>,
}

impl SessionLayout {
    /// The layout of a recording of `rig`.
    pub fn from_rig(rig: &Rig) -> SessionLayout {
        SessionLayout {
            rig_id: rig.id.clone(),
            rig_toml: Some(rig.source_toml.clone()),
            cameras: rig
                .cameras
                .iter()
                .map(|c| ManifestCamera {
                    id: c.id.clone(),
                    serial: match &c.device {
                        parallax_core::capture::DeviceMatch::Serial(s) => Some(s.clone()),
                        _ => None,
                    },
                    width: c.settings.width,
                    height: c.settings.height,
                    pixel_format: format_name(c.settings.pixel_format).to_string(),
                })
                .collect(),
        }
    }
}

/// An open session being written.
pub struct SessionWriter {
    dir: PathBuf,
    manifest: Manifest,
    cameras: Vec<String>,
    encoding: ImageEncoding,
    direct_io: bool,
    throttle: Option<Throttle>,
    scratch: Scratch,
    csv: File,
    csv_len: u64,
    events: File,
    reserve: Option<PathBuf>,
    last_sync: Instant,
    closed: bool,
    /// The rig's `[storage] min_free_mb` in bytes: refused below at start, stopped below at
    /// every sync. 0 for sessions not recorded from a rig.
    min_free_bytes: u64,
}

/// Bytes in the MB of `[storage] min_free_mb` (MiB).
const BYTES_PER_MB: u64 = 1 << 20;

impl SessionWriter {
    /// Creates `root/<id>/` with the rig copy, the reserve, an initial manifest and empty
    /// `frames.csv` / `events.jsonl`.
    pub fn create(
        root: &Path,
        rig: &Rig,
        opts: &SessionOptions,
    ) -> Result<SessionWriter, RecordError> {
        let started = realtime_now_ns();
        let id = match &opts.id {
            Some(id) if valid_id(id) => id.clone(),
            Some(id) => return Err(RecordError::InvalidId { id: id.clone() }),
            None => {
                let base = utc_stamp(started);
                let mut id = base.clone();
                let mut n = 1;
                while root.join(&id).exists() {
                    n += 1;
                    id = format!("{base}-{n}");
                }
                id
            }
        };
        let layout = SessionLayout::from_rig(rig);
        check_camera_ids(&layout)?;
        std::fs::create_dir_all(root).map_err(|e| RecordError::io(root, e))?;
        let min_free_bytes = rig.storage.min_free_mb.saturating_mul(BYTES_PER_MB);
        if let Ok(free) = free_bytes(root) {
            if free < min_free_bytes {
                return Err(RecordError::BelowReserve {
                    root: root.display().to_string(),
                    free_mb: free / BYTES_PER_MB,
                    min_free_mb: rig.storage.min_free_mb,
                });
            }
        }
        let dir = root.join(&id);
        std::fs::create_dir(&dir).map_err(|e| {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                RecordError::SessionExists {
                    id: id.clone(),
                    root: root.display().to_string(),
                }
            } else {
                RecordError::io(&dir, e)
            }
        })?;
        match Self::init(dir.clone(), id, started, &layout, opts) {
            Ok(mut w) => {
                w.min_free_bytes = min_free_bytes;
                Ok(w)
            }
            Err(e) => {
                // The directory is ours and new: a start that failed half way (disk full)
                // leaves nothing behind that `session check` could not read.
                let _ = std::fs::remove_dir_all(&dir);
                Err(e)
            }
        }
    }

    /// Creates a session in `dir` itself (which may exist if it is empty), named after its last
    /// path component; `opts.id` is ignored. For sessions not recorded from a rig (ingest).
    pub fn create_at(
        dir: &Path,
        layout: &SessionLayout,
        opts: &SessionOptions,
    ) -> Result<SessionWriter, RecordError> {
        let started = realtime_now_ns();
        check_camera_ids(layout)?;
        let id = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        match std::fs::read_dir(dir) {
            Ok(mut entries) => {
                if entries.next().is_some() {
                    return Err(RecordError::DirNotEmpty {
                        path: dir.display().to_string(),
                    });
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                std::fs::create_dir_all(dir).map_err(|e| RecordError::io(dir, e))?
            }
            Err(e) => return Err(RecordError::io(dir, e)),
        }
        Self::init(dir.to_path_buf(), id, started, layout, opts)
    }

    /// Fills the new, empty `dir`: camera directories, reserve, rig copy, initial manifest,
    /// `frames.csv` header, `events.jsonl`.
    fn init(
        dir: PathBuf,
        id: String,
        started: i64,
        layout: &SessionLayout,
        opts: &SessionOptions,
    ) -> Result<SessionWriter, RecordError> {
        for cam in &layout.cameras {
            let p = dir.join(CAMS_DIR).join(&cam.id);
            std::fs::create_dir_all(&p).map_err(|e| RecordError::io(&p, e))?;
        }
        let reserve = dir.join(RESERVE_FILE);
        write_atomic(&reserve, &vec![0u8; RESERVE_BYTES])
            .map_err(|e| RecordError::io(&reserve, e))?;
        let rig_file = match &layout.rig_toml {
            Some(text) => {
                let rig_path = dir.join(RIG_FILE);
                write_atomic(&rig_path, text.as_bytes())
                    .map_err(|e| RecordError::io(&rig_path, e))?;
                RIG_FILE.to_string()
            }
            None => String::new(),
        };

        let manifest = Manifest {
            format: MANIFEST_FORMAT.to_string(),
            session_id: id,
            kind: opts.kind,
            rig_id: layout.rig_id.clone(),
            rig_file,
            calibration_id: opts.calibration_id.clone(),
            encoding: opts.encoding.name().to_string(),
            started_realtime_ns: started,
            stopped_realtime_ns: None,
            state: SessionState::Recording,
            stop_reason: None,
            cameras: layout.cameras.clone(),
            counts: SessionCounts::default(),
            command: opts.command.clone(),
        };
        manifest.store(&dir)?;
        let open_append = |name: &str| -> Result<File, RecordError> {
            let p = dir.join(name);
            OpenOptions::new()
                .create(true)
                .append(true)
                .open(&p)
                .map_err(|e| RecordError::io(&p, e))
        };
        let mut csv = open_append(FRAMES_FILE)?;
        let header = format!("{FRAMES_HEADER}\n");
        csv.write_all(header.as_bytes())
            .map_err(|e| RecordError::io(&dir.join(FRAMES_FILE), e))?;
        let events = open_append(EVENTS_FILE)?;
        sync_dir(&dir).map_err(|e| RecordError::io(&dir, e))?;
        let mut w = SessionWriter {
            cameras: layout.cameras.iter().map(|c| c.id.clone()).collect(),
            encoding: opts.encoding,
            direct_io: opts.direct_io,
            throttle: match opts.write_limit_mb_s {
                None => None,
                Some(r) if r > 0.0 && r.is_finite() => Some(Throttle::new(r * 1e6)),
                Some(r) => {
                    return Err(RecordError::Invalid(format!(
                        "write_limit_mb_s = {r}: want a positive number of MB/s"
                    )))
                }
            },
            scratch: Scratch::default(),
            csv,
            csv_len: header.len() as u64,
            events,
            reserve: Some(reserve),
            last_sync: Instant::now(),
            closed: false,
            min_free_bytes: 0,
            manifest,
            dir,
        };
        w.log(Event::Started)?;
        Ok(w)
    }

    /// The session directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest as it stands (counts as of the last write).
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Whether the writer stopped (disk full, error or finish).
    pub fn is_closed(&self) -> bool {
        self.closed
    }

    /// Replaces the drop counters reported in the manifest.
    pub fn set_dropped(&mut self, dropped: BTreeMap<String, u64>) {
        self.manifest.counts.frames_dropped = dropped;
    }

    /// Appends one event line.
    pub fn log(&mut self, event: Event) -> Result<(), RecordError> {
        let rec = EventRecord {
            host_mono_ns: host_mono_now_ns(),
            realtime_ns: realtime_now_ns(),
            event,
        };
        let mut line =
            serde_json::to_string(&rec).map_err(|e| RecordError::Invalid(e.to_string()))?;
        line.push('\n');
        let r = self.events.write_all(line.as_bytes());
        r.map_err(|e| RecordError::io(&self.dir.join(EVENTS_FILE), e))
    }

    /// Stores every frame of a frameset, then its rows. On a full disk the session is closed
    /// cleanly (state `disk_full`) and [`RecordError::DiskFull`] returned.
    pub fn write_frameset(&mut self, set: &Frameset<Frame>) -> Result<(), RecordError> {
        if self.closed {
            return Err(RecordError::Invalid("session is closed".into()));
        }
        match self.write_frameset_inner(set) {
            Ok(()) => {
                if self.last_sync.elapsed().as_nanos() as i64 >= SYNC_INTERVAL_NS {
                    self.sync()?;
                }
                Ok(())
            }
            Err(e @ RecordError::DiskFull { .. }) => {
                self.close_disk_full();
                Err(e)
            }
            Err(e) => {
                let _ = self.log(Event::Error {
                    camera: None,
                    message: e.to_string(),
                });
                Err(e)
            }
        }
    }

    fn write_frameset_inner(&mut self, set: &Frameset<Frame>) -> Result<(), RecordError> {
        let mut lines = String::new();
        let mut bytes = 0u64;
        let mut written: Vec<PathBuf> = Vec::new();
        let mut missing = Vec::new();
        let mut bad = Vec::new();
        let mut corrupt_events = Vec::new();
        let cam_ids: Vec<String> = (0..set.members.len())
            .map(|c| {
                self.cameras
                    .get(c)
                    .cloned()
                    .unwrap_or_else(|| format!("cam{c}"))
            })
            .collect();
        let mut jobs = Vec::new();
        for (slot, cam_id) in set.members.iter().zip(&cam_ids) {
            match slot {
                Some(m) => jobs.push(StoreJob {
                    stem: format!("{CAMS_DIR}/{cam_id}/{:08}", set.index),
                    frame: &m.item,
                    camera: cam_id,
                }),
                None => missing.push(cam_id.clone()),
            }
        }
        let stored = store_frames(
            &self.dir,
            &jobs,
            self.encoding,
            self.direct_io,
            self.throttle.as_ref(),
            &mut self.scratch,
        );
        let mut first_err = None;
        let mut files = Vec::with_capacity(stored.len());
        for r in stored {
            match r {
                Ok((rel, n)) => {
                    written.push(self.dir.join(&rel));
                    files.push((rel, n));
                }
                Err(e) => {
                    first_err.get_or_insert(e);
                }
            }
        }
        if let Some(e) = first_err {
            for p in &written {
                let _ = std::fs::remove_file(p);
            }
            return Err(e);
        }
        for (job, (rel, n)) in jobs.iter().zip(files) {
            let frame = job.frame;
            let cam_id = job.camera.to_string();
            bytes += n;
            if frame.flags.is_bad() {
                bad.push(cam_id.clone());
                corrupt_events.push(Event::CorruptFrame {
                    camera: cam_id.clone(),
                    seq: frame.sequence,
                    flags: frame.flags.0,
                });
            }
            lines += &FrameRow {
                frameset: set.index,
                camera: cam_id,
                seq: frame.sequence,
                trigger_seq: frame.trigger_seq,
                device_ns: frame.device_ns,
                host_mono_ns: frame.host_mono_ns,
                realtime_ns: frame.realtime_ns,
                exposure_us: frame.exposure_us,
                gain_db: frame.gain_db,
                flags: frame.flags.0,
                width: frame.width,
                height: frame.height,
                pixel_format: format_name(frame.pixel_format).to_string(),
                file: rel,
            }
            .to_line();
        }
        // One write per frameset: a crash tears at most this frameset's rows.
        if let Err(e) = self.csv.write_all(lines.as_bytes()) {
            let _ = self.csv.set_len(self.csv_len);
            for p in &written {
                let _ = std::fs::remove_file(p);
            }
            return Err(RecordError::io(&self.dir.join(FRAMES_FILE), e));
        }
        self.csv_len += lines.len() as u64;
        let counts = &mut self.manifest.counts;
        counts.frames_written += written.len() as u64;
        counts.framesets_written += 1;
        counts.bytes_written += bytes;
        if set.is_complete() {
            counts.framesets_complete += 1;
        } else {
            counts.framesets_incomplete += 1;
            self.log(Event::IncompleteFrameset {
                frameset: set.index,
                trigger_seq: set.trigger_seq,
                missing,
                bad,
            })?;
        }
        for e in corrupt_events {
            self.log(e)?;
        }
        Ok(())
    }

    /// Flushes data to stable storage and refreshes the manifest.
    pub fn sync(&mut self) -> Result<(), RecordError> {
        // syncfs first: image files become durable before the rows that point at them.
        // SAFETY: the fd is open for the lifetime of `self.csv`.
        unsafe { libc::syncfs(self.csv.as_raw_fd()) };
        self.csv
            .sync_data()
            .map_err(|e| RecordError::io(&self.dir.join(FRAMES_FILE), e))?;
        self.last_sync = Instant::now();
        if self.min_free_bytes > 0 {
            if let Ok(free) = free_bytes(&self.dir) {
                if free < self.min_free_bytes {
                    let reason = format!(
                        "free space {} MB fell below [storage] min_free_mb = {}",
                        free / BYTES_PER_MB,
                        self.min_free_bytes / BYTES_PER_MB
                    );
                    let _ = self.log(Event::DiskFull {
                        free_bytes: Some(free),
                    });
                    let _ = self.close(SessionState::DiskFull, Some(reason));
                    return Err(RecordError::DiskFull {
                        path: self.dir.display().to_string(),
                    });
                }
            }
        }
        match self.manifest.store(&self.dir) {
            Err(e @ RecordError::DiskFull { .. }) => {
                self.close_disk_full();
                Err(e)
            }
            r => r,
        }
    }

    fn close_disk_full(&mut self) {
        if let Some(r) = self.reserve.take() {
            let _ = std::fs::remove_file(r);
        }
        let free = free_bytes(&self.dir).ok();
        let _ = self.log(Event::DiskFull { free_bytes: free });
        let _ = self.close(SessionState::DiskFull, Some("disk full".into()));
    }

    fn close(&mut self, state: SessionState, reason: Option<String>) -> Result<(), RecordError> {
        self.closed = true;
        let _ = self.csv.sync_data();
        let _ = self.events.sync_data();
        self.manifest.state = state;
        self.manifest.stop_reason = reason;
        self.manifest.stopped_realtime_ns = Some(realtime_now_ns());
        self.manifest.store(&self.dir)?;
        if let Some(r) = self.reserve.take() {
            let _ = std::fs::remove_file(r);
        }
        Ok(())
    }

    /// Ends the session as failed (state `failed`, `reason` in `stop_reason`): logs it, syncs,
    /// writes the final manifest. Everything written so far stays listed and readable.
    pub fn fail(mut self, reason: &str) -> Result<Manifest, RecordError> {
        if !self.closed {
            self.log(Event::Error {
                camera: None,
                message: reason.to_string(),
            })?;
            // SAFETY: the fd is open for the lifetime of `self.csv`.
            unsafe { libc::syncfs(self.csv.as_raw_fd()) };
            self.close(SessionState::Failed, Some(reason.to_string()))?;
        }
        Ok(self.manifest.clone())
    }

    /// Stops the session: logs the stop, syncs, writes the final manifest. A session already
    /// closed by a full disk keeps its `disk_full` state.
    pub fn finish(mut self, reason: &str) -> Result<Manifest, RecordError> {
        if !self.closed {
            self.log(Event::Stopped {
                reason: reason.to_string(),
            })?;
            unsafe { libc::syncfs(self.csv.as_raw_fd()) };
            self.close(SessionState::Stopped, None)?;
        }
        Ok(self.manifest.clone())
    }
}

/// Camera ids become directory names and CSV fields.
fn check_camera_ids(layout: &SessionLayout) -> Result<(), RecordError> {
    match layout.cameras.iter().find(|c| !valid_id(&c.id)) {
        Some(bad) => Err(RecordError::Invalid(format!(
            "camera id `{}` cannot name a directory",
            bad.id
        ))),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamp_known_dates() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        // 2026-12-13 10:15:30 UTC
        assert_eq!(utc_stamp(1_797_156_930 * 1_000_000_000), "20261213T101530Z");
        assert_eq!(utc_stamp(951_782_400 * 1_000_000_000), "20000229T000000Z");
    }

    #[test]
    fn ids() {
        assert!(valid_id("cam0"));
        assert!(valid_id("2026-12-13_a.b"));
        assert!(!valid_id("../x"));
        assert!(!valid_id(".hidden"));
        assert!(!valid_id("a,b"));
        assert!(!valid_id(""));
    }
}
