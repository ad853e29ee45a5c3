//! Frame files of one frameset, stored by a few threads at once, optionally with direct I/O.
//!
//! Encoding (PNG) and writing are spread over [`STORE_THREADS`] scoped threads: PNG is CPU-bound
//! and a single synchronous writer keeps only one request in flight at the disk. With
//! `direct_io` the block-aligned bulk of each file bypasses the page cache (`O_DIRECT`) from an
//! aligned scratch buffer and the remainder is written through the cache: on a virtual disk
//! whose buffered writeback is slower than the device, this is what sustains a multi-camera
//! rig. File systems that refuse `O_DIRECT` (tmpfs on older kernels), at open or at the first
//! transfer, get buffered writes. Direct I/O is the sessions' default
//! ([`super::writer::DIRECT_IO_DEFAULT`]).

use std::borrow::Cow;
use std::fs::OpenOptions;
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::io::AsRawFd;
use std::path::Path;

use parallax_core::Frame;

use super::encode::encode_frame;
use super::writer::ImageEncoding;
use super::RecordError;

/// Threads a frameset's files are spread over: two cores encode PNG twice as fast, and four
/// requests in flight keep a virtual disk's queue busy; more gains nothing on 16 cameras.
pub const STORE_THREADS: usize = 4;

/// `O_DIRECT` transfers must start at, and span, multiples of the logical block size, from
/// memory aligned the same way; 4096 covers 512-byte and 4K-native devices alike.
pub const DIRECT_IO_ALIGN: usize = 4096;

/// One frame to store: its path without extension (relative to the session) and the frame.
pub(crate) struct StoreJob<'a> {
    pub stem: String,
    pub frame: &'a Frame,
    pub camera: &'a str,
}

/// What was stored for one job: the path relative to the session, and its size in bytes.
pub(crate) type Stored = Result<(String, u64), RecordError>;

/// Reusable aligned scratch buffers, one per thread.
#[derive(Default)]
pub(crate) struct Scratch {
    bufs: Vec<Vec<u8>>,
}

/// Encodes and writes every job under `dir`; results in job order. A job that fails leaves no
/// file behind; the others are written regardless (the caller decides what to keep).
pub(crate) fn store_frames(
    dir: &Path,
    jobs: &[StoreJob<'_>],
    encoding: ImageEncoding,
    direct_io: bool,
    throttle: Option<&Throttle>,
    scratch: &mut Scratch,
) -> Vec<Stored> {
    if jobs.is_empty() {
        return Vec::new();
    }
    let per_thread = jobs.len().div_ceil(STORE_THREADS);
    let chunks: Vec<&[StoreJob<'_>]> = jobs.chunks(per_thread).collect();
    if scratch.bufs.len() < chunks.len() {
        scratch.bufs.resize_with(chunks.len(), Vec::new);
    }
    let run = |chunk: &[StoreJob<'_>], buf: &mut Vec<u8>| -> Vec<Stored> {
        chunk
            .iter()
            .map(|j| store_one(dir, j, encoding, direct_io, throttle, buf))
            .collect()
    };
    if chunks.len() == 1 {
        return run(chunks[0], &mut scratch.bufs[0]);
    }
    std::thread::scope(|s| {
        let handles: Vec<_> = chunks
            .iter()
            .zip(scratch.bufs.iter_mut())
            .map(|(chunk, buf)| {
                let run = &run;
                s.spawn(move || run(chunk, buf))
            })
            .collect();
        handles
            .into_iter()
            .zip(&chunks)
            .flat_map(|(h, chunk)| {
                h.join().unwrap_or_else(|_| {
                    chunk
                        .iter()
                        .map(|j| {
                            Err(RecordError::Invalid(format!(
                                "camera `{}`: storing thread panicked",
                                j.camera
                            )))
                        })
                        .collect()
                })
            })
            .collect()
    })
}

fn store_one(
    dir: &Path,
    job: &StoreJob<'_>,
    encoding: ImageEncoding,
    direct_io: bool,
    throttle: Option<&Throttle>,
    scratch: &mut Vec<u8>,
) -> Stored {
    let (ext, data): (&str, Cow<'_, [u8]>) = encode_frame(job.frame, encoding)
        .map_err(|what| RecordError::Invalid(format!("camera `{}`: {what}", job.camera)))?;
    let rel = format!("{}.{ext}", job.stem);
    let path = dir.join(&rel);
    if let Some(t) = throttle {
        t.wait_for(data.len());
    }
    if let Err(e) = write_file(&path, &data, direct_io, scratch) {
        let _ = std::fs::remove_file(&path);
        return Err(RecordError::io(&path, e));
    }
    Ok((rel, data.len() as u64))
}

/// A disk of a given speed, shared by the storing threads: each write waits until a device
/// serving `bytes_per_s` one request after another would have finished it (no burst credit:
/// a frame that arrives while the device is idle still takes its transfer time).
pub(crate) struct Throttle {
    bytes_per_s: f64,
    /// When the emulated device is next idle.
    busy_until: std::sync::Mutex<std::time::Instant>,
}

impl Throttle {
    pub(crate) fn new(bytes_per_s: f64) -> Throttle {
        Throttle {
            bytes_per_s,
            busy_until: std::sync::Mutex::new(std::time::Instant::now()),
        }
    }

    /// Queues `bytes` on the emulated device and sleeps until they are through.
    pub(crate) fn wait_for(&self, bytes: usize) {
        let now = std::time::Instant::now();
        let done = {
            let Ok(mut busy) = self.busy_until.lock() else {
                return;
            };
            let start = (*busy).max(now);
            *busy = start + std::time::Duration::from_secs_f64(bytes as f64 / self.bytes_per_s);
            *busy
        };
        if done > now {
            std::thread::sleep(done - now);
        }
    }
}

/// Writes `data` to a new file at `path`: with `direct_io`, the aligned bulk with `O_DIRECT`
/// and the tail through the page cache.
pub(crate) fn write_file(
    path: &Path,
    data: &[u8],
    direct_io: bool,
    scratch: &mut Vec<u8>,
) -> std::io::Result<()> {
    let bulk = data.len() / DIRECT_IO_ALIGN * DIRECT_IO_ALIGN;
    if !direct_io || bulk == 0 {
        return write_buffered(path, data);
    }
    let opened = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .custom_flags(libc::O_DIRECT)
        .open(path);
    let mut f = match opened {
        Ok(f) => f,
        // The file system does not do direct I/O.
        Err(e) if e.raw_os_error() == Some(libc::EINVAL) => return write_buffered(path, data),
        Err(e) => return Err(e),
    };
    if scratch.len() < bulk + DIRECT_IO_ALIGN {
        scratch.resize(bulk + DIRECT_IO_ALIGN, 0);
    }
    let off = scratch.as_ptr().align_offset(DIRECT_IO_ALIGN);
    let buf = &mut scratch[off..off + bulk];
    buf.copy_from_slice(&data[..bulk]);
    match f.write_all(buf) {
        Ok(()) => {}
        // Opened with O_DIRECT but the first transfer refused (a stacked or network file
        // system, a device with larger blocks): nothing was written; store it buffered.
        Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {
            drop(f);
            return write_buffered(path, data);
        }
        Err(e) => return Err(e),
    }
    if bulk < data.len() {
        let fd = f.as_raw_fd();
        // SAFETY: `fd` is open for the lifetime of `f`; F_GETFL/F_SETFL take and return ints.
        let flags = unsafe { libc::fcntl(fd, libc::F_GETFL) };
        if flags < 0 || unsafe { libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_DIRECT) } < 0 {
            return Err(std::io::Error::last_os_error());
        }
        f.write_all(&data[bulk..])?;
    }
    Ok(())
}

/// Writes through the page cache and starts writeback of the file at once, as `dd` streams:
/// the disk stays busy between the writer's periodic syncs instead of receiving a second of
/// dirty pages at each one.
fn write_buffered(path: &Path, data: &[u8]) -> std::io::Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(data)?;
    // SAFETY: the fd is open for the lifetime of `f`. Failure only loses the early start.
    unsafe { libc::sync_file_range(f.as_raw_fd(), 0, 0, libc::SYNC_FILE_RANGE_WRITE) };
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct and buffered writes of sizes around the alignment store the same bytes.
    #[test]
    fn direct_writes_round_trip() {
        let dir = std::env::temp_dir().join(format!("parallax-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut scratch = Vec::new();
        for len in [
            0,
            1,
            DIRECT_IO_ALIGN - 1,
            DIRECT_IO_ALIGN,
            DIRECT_IO_ALIGN + 1,
            1920 * 1080,
        ] {
            let data: Vec<u8> = (0..len).map(|i| (i * 31 % 251) as u8).collect();
            for direct in [false, true] {
                let p = dir.join(format!("{len}-{direct}.raw"));
                write_file(&p, &data, direct, &mut scratch).unwrap();
                let back = std::fs::read(&p).unwrap();
                assert_eq!(back.len(), len, "len {len} direct {direct}");
                assert!(back == data, "len {len} direct {direct}: contents differ");
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
