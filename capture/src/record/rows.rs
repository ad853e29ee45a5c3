//! `frames.csv` rows: one per stored frame.

use super::RecordError;

/// Header line of `frames.csv`.
pub const FRAMES_HEADER: &str = "frameset,camera,seq,trigger_seq,device_ns,host_mono_ns,realtime_ns,exposure_us,gain_db,flags,width,height,pixel_format,file";

/// One stored frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRow {
    /// Frameset index in the session.
    pub frameset: u64,
    pub camera: String,
    /// Device sequence number.
    pub seq: u64,
    pub trigger_seq: Option<u64>,
    pub device_ns: i64,
    pub host_mono_ns: i64,
    pub realtime_ns: i64,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// `FrameFlags` bits.
    pub flags: u32,
    pub width: u32,
    pub height: u32,
    pub pixel_format: String,
    /// Path relative to the session directory.
    pub file: String,
}

impl FrameRow {
    /// The CSV line, with its newline.
    pub fn to_line(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            self.frameset,
            self.camera,
            self.seq,
            self.trigger_seq.map(|s| s.to_string()).unwrap_or_default(),
            self.device_ns,
            self.host_mono_ns,
            self.realtime_ns,
            self.exposure_us,
            self.gain_db,
            self.flags,
            self.width,
            self.height,
            self.pixel_format,
            self.file
        )
    }

    /// Parses one line (without its newline). `where_` names it in errors.
    pub fn parse(line: &str, where_: &str) -> Result<FrameRow, RecordError> {
        let f: Vec<&str> = line.split(',').collect();
        let bad = |what: &str| RecordError::Format {
            path: where_.to_string(),
            what: what.to_string(),
        };
        if f.len() != 14 {
            return Err(bad(&format!("{} fields, want 14", f.len())));
        }
        fn num<T: std::str::FromStr>(s: &str, name: &str, where_: &str) -> Result<T, RecordError> {
            s.parse().map_err(|_| RecordError::Format {
                path: where_.to_string(),
                what: format!("{name} `{s}` is not a number"),
            })
        }
        Ok(FrameRow {
            frameset: num(f[0], "frameset", where_)?,
            camera: f[1].to_string(),
            seq: num(f[2], "seq", where_)?,
            trigger_seq: if f[3].is_empty() {
                None
            } else {
                Some(num(f[3], "trigger_seq", where_)?)
            },
            device_ns: num(f[4], "device_ns", where_)?,
            host_mono_ns: num(f[5], "host_mono_ns", where_)?,
            realtime_ns: num(f[6], "realtime_ns", where_)?,
            exposure_us: num(f[7], "exposure_us", where_)?,
            gain_db: num(f[8], "gain_db", where_)?,
            flags: num(f[9], "flags", where_)?,
            width: num(f[10], "width", where_)?,
            height: num(f[11], "height", where_)?,
            pixel_format: f[12].to_string(),
            file: f[13].to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let row = FrameRow {
            frameset: 7,
            camera: "cam0".into(),
            seq: 9,
            trigger_seq: None,
            device_ns: -5,
            host_mono_ns: 123,
            realtime_ns: 1_700_000_000_000_000_000,
            exposure_us: 4000.5,
            gain_db: 1.25,
            flags: 0x102,
            width: 64,
            height: 48,
            pixel_format: "GREY8".into(),
            file: "cams/cam0/00000007.png".into(),
        };
        let line = row.to_line();
        assert_eq!(FrameRow::parse(line.trim_end(), "t").unwrap(), row);
        assert_eq!(FRAMES_HEADER.split(',').count(), 14);
        assert!(FrameRow::parse("1,2,3", "t").is_err());
    }
}
