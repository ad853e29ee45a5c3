//! Reading a session back: manifest, rows, frames.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::encode::{decode_file, parse_format, StoredImage};
use super::manifest::{Manifest, FRAMES_FILE};
use super::rows::{FrameRow, FRAMES_HEADER};
use super::RecordError;

/// `frames.csv` split into parsed rows, the byte length of the valid prefix and what follows it.
#[derive(Clone, Debug, Default)]
pub struct ParsedRows {
    pub rows: Vec<FrameRow>,
    /// Bytes of header + complete, parseable lines.
    pub valid_len: u64,
    /// Bytes after the valid prefix (a torn last line, or garbage).
    pub torn_bytes: u64,
}

/// Parses `frames.csv` text, stopping at the first incomplete or unparseable line.
pub fn parse_rows(bytes: &[u8], where_: &str) -> Result<ParsedRows, RecordError> {
    let header = format!("{FRAMES_HEADER}\n");
    if !bytes.starts_with(header.as_bytes()) {
        return Err(RecordError::Format {
            path: where_.to_string(),
            what: "missing or wrong header".into(),
        });
    }
    let mut out = ParsedRows {
        valid_len: header.len() as u64,
        ..Default::default()
    };
    let mut pos = header.len();
    while pos < bytes.len() {
        let Some(nl) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            break;
        };
        let Ok(line) = std::str::from_utf8(&bytes[pos..pos + nl]) else {
            break;
        };
        match FrameRow::parse(line, where_) {
            Ok(row) => out.rows.push(row),
            Err(_) => break,
        }
        pos += nl + 1;
        out.valid_len = pos as u64;
    }
    out.torn_bytes = bytes.len() as u64 - out.valid_len;
    Ok(out)
}

/// A recorded session opened for reading.
pub struct SessionReader {
    dir: PathBuf,
    manifest: Manifest,
    rows: Vec<FrameRow>,
}

impl SessionReader {
    /// Opens `dir`; needs a readable manifest (run `session check --repair` first after a crash).
    pub fn open(dir: &Path) -> Result<SessionReader, RecordError> {
        let manifest = Manifest::load(dir)?;
        let path = dir.join(FRAMES_FILE);
        let bytes = std::fs::read(&path).map_err(|e| RecordError::io(&path, e))?;
        let rows = parse_rows(&bytes, &path.display().to_string())?.rows;
        Ok(SessionReader {
            dir: dir.to_path_buf(),
            manifest,
            rows,
        })
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Every stored frame, in write order.
    pub fn rows(&self) -> &[FrameRow] {
        &self.rows
    }

    /// Rows grouped by frameset index.
    pub fn framesets(&self) -> BTreeMap<u64, Vec<&FrameRow>> {
        let mut m: BTreeMap<u64, Vec<&FrameRow>> = BTreeMap::new();
        for r in &self.rows {
            m.entry(r.frameset).or_default().push(r);
        }
        m
    }

    /// Framesets with one unflagged frame from every manifest camera.
    pub fn complete_framesets(&self) -> Vec<u64> {
        let n = self.manifest.cameras.len();
        self.framesets()
            .into_iter()
            .filter(|(_, rows)| {
                rows.len() == n
                    && rows.iter().all(|r| r.flags & SKIP_FLAGS == 0)
                    && self
                        .manifest
                        .cameras
                        .iter()
                        .all(|c| rows.iter().any(|r| r.camera == c.id))
            })
            .map(|(k, _)| k)
            .collect()
    }

    /// Reads and decodes one stored frame, checking its size against the row.
    pub fn load(&self, row: &FrameRow) -> Result<StoredImage, String> {
        load_row(&self.dir, row)
    }

    /// The framesets a consumer can use, in index order: within `range` (inclusive), no frame
    /// flagged (ERROR / CORRUPT / INCOMPLETE, or OUT_OF_SYNC: a studio frameset whose hosts
    /// did not fire as one), and a frame from every camera in `cameras`;
    /// with counts of what was left out. Calibration, reconstruction and export all choose
    /// framesets by this one rule.
    pub fn usable_framesets(
        &self,
        range: Option<(u64, u64)>,
        cameras: &[&str],
    ) -> (Vec<(u64, Vec<&FrameRow>)>, FramesetCounts) {
        let mut counts = FramesetCounts::default();
        let mut used = Vec::new();
        for (index, rows) in self.framesets() {
            if range.is_some_and(|(a, b)| index < a || index > b) {
                continue;
            }
            counts.framesets += 1;
            let bad = rows.iter().filter(|r| r.flags & BAD_FLAGS != 0).count();
            if bad > 0 {
                counts.corrupt_framesets_skipped += 1;
                counts.corrupt_frames += bad;
                continue;
            }
            if rows.iter().any(|r| r.flags & OUT_OF_SYNC != 0) {
                counts.out_of_sync_framesets_skipped += 1;
                continue;
            }
            if !cameras.iter().all(|c| rows.iter().any(|r| r.camera == *c)) {
                counts.incomplete_framesets_skipped += 1;
                continue;
            }
            counts.used += 1;
            used.push((index, rows));
        }
        (used, counts)
    }

    /// The file of `row` inside the recording; a path that leaves it is refused.
    pub fn row_path(&self, row: &FrameRow) -> Result<PathBuf, RecordError> {
        row_path(&self.dir, row)
    }
}

/// What [`SessionReader::usable_framesets`] kept and left out.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FramesetCounts {
    /// Framesets within the range.
    pub framesets: usize,
    /// Framesets kept.
    pub used: usize,
    /// Framesets missing a frame of one of the cameras.
    pub incomplete_framesets_skipped: usize,
    /// Framesets with a flagged frame.
    pub corrupt_framesets_skipped: usize,
    /// Flagged frames in those framesets.
    pub corrupt_frames: usize,
    /// Framesets flagged OUT_OF_SYNC (by a studio gather: trigger spread, clock step).
    pub out_of_sync_framesets_skipped: usize,
}

/// The file of `row` in session `dir`; `..` or an absolute path (a hostile or hand-edited
/// `frames.csv`) is refused.
pub fn row_path(dir: &Path, row: &FrameRow) -> Result<PathBuf, RecordError> {
    if row.file.contains("..") || row.file.starts_with('/') {
        return Err(RecordError::Format {
            path: dir.join(FRAMES_FILE).display().to_string(),
            what: format!("file `{}` leaves the recording", row.file),
        });
    }
    Ok(dir.join(&row.file))
}

/// `FrameFlags` bits that mark pixels as untrustworthy (ERROR | CORRUPT | INCOMPLETE).
pub const BAD_FLAGS: u32 = parallax_core::FrameFlags::ERROR.0
    | parallax_core::FrameFlags::CORRUPT.0
    | parallax_core::FrameFlags::INCOMPLETE.0;

/// `FrameFlags::OUT_OF_SYNC`: the pixels are fine, the frame's frameset is not one moment.
pub const OUT_OF_SYNC: u32 = parallax_core::FrameFlags::OUT_OF_SYNC.0;

/// Flags that take a frame's frameset out of every consumer's use: [`BAD_FLAGS`] and
/// [`OUT_OF_SYNC`]. Recordings from before OUT_OF_SYNC never have the bit set.
pub const SKIP_FLAGS: u32 = BAD_FLAGS | OUT_OF_SYNC;

/// Reads and decodes the file of `row` in session `dir`.
pub fn load_row(dir: &Path, row: &FrameRow) -> Result<StoredImage, String> {
    let path = row_path(dir, row).map_err(|e| e.to_string())?;
    let bytes =
        parallax_core::limits::read_file(&path, parallax_core::limits::MAX_IMAGE_FILE_BYTES)
            .map_err(|e| e.to_string())?;
    let ext = Path::new(&row.file)
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("");
    let format = parse_format(&row.pixel_format)
        .ok_or_else(|| format!("{}: unknown pixel format {}", row.file, row.pixel_format))?;
    let img = decode_file(&bytes, ext, format, row.width, row.height)
        .map_err(|e| format!("{}: {e}", row.file))?;
    let dims = match &img {
        StoredImage::U8(i) => Some((i.width, i.height)),
        StoredImage::U16(i) => Some((i.width, i.height)),
        _ => None,
    };
    if let Some((w, h)) = dims {
        if (w, h) != (row.width, row.height) {
            return Err(format!(
                "{}: {w}x{h}, row says {}x{}",
                row.file, row.width, row.height
            ));
        }
    }
    Ok(img)
}
