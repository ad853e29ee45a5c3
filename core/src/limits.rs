//! Bounds on what a user-named file may make us read or allocate: one home for the checks
//! every decoder and reader shares, so that no input under a few MB can make a command use
//! gigabytes or block forever before it refuses.
//!
//! * [`open_regular`] opens without blocking and refuses FIFOs, devices, sockets and
//!   directories (a FIFO named as a frame would hang the reader; `/dev/zero` never ends).
//! * [`read_bounded`] / [`read_file`] read at most a given number of bytes and say so when a
//!   file is larger, naming it.
//! * [`check_pixels`] compares an image's header dimensions with the pixel budget
//!   ([`pixel_budget`]) *before* any decoder allocates the pixels: a 400 KB PNG can declare
//!   20000 × 20000 pixels (1.2 GB of RGB).

use std::fs::{File, Metadata};
use std::io::Read;
use std::path::{Path, PathBuf};

use crate::rig::MAX_SENSOR_PIXELS;

/// Environment variable overriding the default pixel budget (pixels per image).
pub const PIXEL_BUDGET_ENV: &str = "PARALLAX_MAX_PIXELS";

/// Default pixel budget: the largest sensor a rig file may declare, so every image a rig can
/// record decodes and nothing larger is attempted.
pub const DEFAULT_PIXEL_BUDGET: u64 = MAX_SENSOR_PIXELS;

/// Largest image file read whole: a [`MAX_SENSOR_PIXELS`] image, 3 channels of 16 bits,
/// stored uncompressed (TIFF, PPM), with room for headers.
pub const MAX_IMAGE_FILE_BYTES: u64 = MAX_SENSOR_PIXELS * 6 + (1 << 20);

/// Largest text/JSON/CSV/TOML file read whole (rig files, observations, transforms.json,
/// pose logs): far above any real one (a 100k-frame transforms.json is ~60 MB).
pub const MAX_TEXT_FILE_BYTES: u64 = 256 << 20;

/// Why a file was refused.
#[derive(Debug, thiserror::Error)]
pub enum LimitError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: is a {kind}, not a regular file")]
    NotRegular { path: PathBuf, kind: &'static str },
    #[error("{path}: {size} bytes or more, over the limit of {max} bytes for this kind of file")]
    TooLarge { path: PathBuf, size: u64, max: u64 },
    #[error(
        "{path}: image declares {width}x{height} = {pixels} pixels, over the pixel budget of \
         {budget} (the largest sensor a rig may declare; set {PIXEL_BUDGET_ENV} to change it)"
    )]
    Pixels {
        path: PathBuf,
        width: u64,
        height: u64,
        pixels: u64,
        budget: u64,
    },
    #[error("{PIXEL_BUDGET_ENV}={value}: want a positive integer number of pixels")]
    BadBudget { value: String },
}

fn kind_of(meta: &Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "directory"
    } else if t.is_fifo() {
        "FIFO"
    } else if t.is_char_device() {
        "character device"
    } else if t.is_block_device() {
        "block device"
    } else if t.is_socket() {
        "socket"
    } else {
        "special file"
    }
}

/// Opens `path` for reading without blocking on a FIFO and refuses anything but a regular
/// file (symlinks are followed).
pub fn open_regular(path: &Path) -> Result<(File, Metadata), LimitError> {
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| LimitError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::OpenOptions::new()
        .read(true)
        // A FIFO without a writer would block `open` itself.
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(path)
        .map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if !meta.is_file() {
        return Err(LimitError::NotRegular {
            path: path.to_path_buf(),
            kind: kind_of(&meta),
        });
    }
    Ok((file, meta))
}

/// Reads all of `reader` (the file `path`, for messages) if it holds at most `max` bytes.
pub fn read_bounded(reader: impl Read, path: &Path, max: u64) -> Result<Vec<u8>, LimitError> {
    let mut out = Vec::new();
    reader
        .take(max.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(|source| LimitError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    if out.len() as u64 > max {
        return Err(LimitError::TooLarge {
            path: path.to_path_buf(),
            size: out.len() as u64,
            max,
        });
    }
    Ok(out)
}

/// Reads the regular file `path` whole if it holds at most `max` bytes.
pub fn read_file(path: &Path, max: u64) -> Result<Vec<u8>, LimitError> {
    let (file, meta) = open_regular(path)?;
    if meta.len() > max {
        return Err(LimitError::TooLarge {
            path: path.to_path_buf(),
            size: meta.len(),
            max,
        });
    }
    read_bounded(file, path, max)
}

/// Reads the regular text file `path` (at most [`MAX_TEXT_FILE_BYTES`]) as UTF-8.
pub fn read_text(path: &Path) -> Result<String, LimitError> {
    let bytes = read_file(path, MAX_TEXT_FILE_BYTES)?;
    String::from_utf8(bytes).map_err(|e| LimitError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e.utf8_error()),
    })
}

/// The pixel budget: [`PIXEL_BUDGET_ENV`] when set, else [`DEFAULT_PIXEL_BUDGET`].
pub fn pixel_budget() -> Result<u64, LimitError> {
    match std::env::var(PIXEL_BUDGET_ENV) {
        Ok(v) => match v.trim().parse::<u64>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(LimitError::BadBudget { value: v }),
        },
        Err(_) => Ok(DEFAULT_PIXEL_BUDGET),
    }
}

/// Refuses an image of `width` × `height` (from its header) over the pixel budget.
pub fn check_pixels(path: &Path, width: u64, height: u64) -> Result<(), LimitError> {
    let budget = pixel_budget()?;
    let pixels = width.saturating_mul(height);
    if pixels > budget {
        return Err(LimitError::Pixels {
            path: path.to_path_buf(),
            width,
            height,
            pixels,
            budget,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("parallax-limits-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn fifo_and_devices_are_refused_without_blocking() {
        let d = tmp("fifo");
        let fifo = d.join("frame.png");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read_file(&fifo, 100).unwrap_err().to_string();
        assert!(e.contains("FIFO") && e.contains("frame.png"), "{e}");
        let e = read_file(Path::new("/dev/zero"), 100)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("character device") && e.contains("/dev/zero"),
            "{e}"
        );
        let e = read_file(&d, 100).unwrap_err().to_string();
        assert!(e.contains("directory"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn oversize_files_are_refused_by_name() {
        let d = tmp("big");
        let f = d.join("big.json");
        std::fs::write(&f, vec![b' '; 101]).unwrap();
        let e = read_file(&f, 100).unwrap_err().to_string();
        assert!(e.contains("big.json") && e.contains("100 bytes"), "{e}");
        assert_eq!(read_file(&f, 101).unwrap().len(), 101);
        let e = read_bounded(std::io::repeat(0), &f, 10).unwrap_err();
        assert!(matches!(e, LimitError::TooLarge { .. }));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn pixel_budget_refuses_bombs_and_keeps_the_largest_sensor() {
        let p = Path::new("bomb.png");
        assert!(check_pixels(p, 20000, 20000).is_err());
        assert!(check_pixels(p, 1, 1 << 40).is_err());
        assert!(check_pixels(p, 1 << 40, 1 << 40).is_err(), "no overflow");
        let side = (MAX_SENSOR_PIXELS as f64).sqrt() as u64;
        assert!(check_pixels(p, side, side).is_ok());
        assert!(
            check_pixels(p, 14204, 10652).is_ok(),
            "a 151 MP medium-format back"
        );
        let e = check_pixels(p, 20000, 20000).unwrap_err().to_string();
        assert!(e.contains("bomb.png") && e.contains("20000x20000"), "{e}");
    }
}
