//! Raw rig file → [`Rig`]: maps serde/TOML errors to located [`RigError`]s and runs the
//! checks serde cannot (uniqueness, device matches, units in strings, cross references).

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use toml::Spanned;

use super::error::{Loc, RigError};
use super::raw::{self, RawBackend, RawCameraTrigger, RawFile, RawLens, RawMotionKind};
use super::sim::{self, CameraInput, SimConfig, SimMotion, SimMovingObject, UnplugEvent};
use super::{
    ActionCommand, Backend, CameraSettings, CameraSpec, CameraTrigger, DepthStream, DeviceMatch,
    NominalLens, PoseTolerance, Rig, RigFrame, Storage, TriggerConfig, TriggerKind,
    DEFAULT_MIN_FREE_MB, DEFAULT_STORAGE_ROOT, GAIN_RANGE_DB, LENS_MODELS, MAX_RIG_TRANSLATION_MM,
    MAX_ROTATION_DEG, MAX_SENSOR_PIXELS, MAX_SENSOR_SIDE, RATE_RANGE_HZ,
};

const RAD_PER_DEG: f64 = std::f64::consts::PI / 180.0;
const M_PER_MM: f64 = 1e-3;
const NS_PER_US: f64 = 1e3;

/// The rig-frame camera's nominal pose must be identity; written poses are rounded to µm and
/// millidegrees in practice, so anything below 1e-9 (m or rad) is identity.
const IDENTITY_TOL: f64 = 1e-9;

/// A moving object's crossing takes at least two framesets: one at each end of its path.
const MIN_CROSSING_FRAMESETS: u32 = 2;

/// Unit suffixes recognised in key names and in unit-bearing strings, to tell a wrong unit
/// from a plain typo.
const UNIT_WORDS: [&str; 24] = [
    "mm", "cm", "m", "km", "um", "nm", "in", "inch", "ft", "us", "ms", "s", "ns", "min", "deg",
    "rad", "mrad", "hz", "khz", "px", "ppm", "db", "mb", "gb",
];

/// Text and name of the file being checked, to turn byte offsets into locations.
struct Src<'a> {
    text: &'a str,
    path: String,
}

impl Src<'_> {
    fn line_of(&self, offset: usize) -> usize {
        let end = offset.min(self.text.len());
        self.text.as_bytes()[..end]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1
    }

    /// The table header enclosing `offset` (`[rig]`, `[[camera]] #3`, with a 1-based count
    /// for arrays of tables).
    fn table_at(&self, offset: usize) -> String {
        let end = offset.min(self.text.len());
        let mut header = String::new();
        let mut counts: HashMap<String, usize> = HashMap::new();
        let mut pos = 0;
        for line in self.text.split_inclusive('\n') {
            if pos > end {
                break;
            }
            let body = line.split('#').next().unwrap_or("").trim();
            if is_header(body) {
                if body.starts_with("[[") {
                    let n = counts.entry(body.to_string()).or_insert(0);
                    *n += 1;
                    header = format!("{body} #{n}");
                } else if let Some(parent) = array_parent(body, &counts) {
                    header = format!("{body} (in {parent})");
                } else {
                    header = body.to_string();
                }
            }
            pos += line.len();
        }
        header
    }

    fn loc(&self, offset: usize) -> Box<Loc> {
        Box::new(Loc {
            path: self.path.clone(),
            line: self.line_of(offset),
            table: self.table_at(offset),
        })
    }

    fn loc_span(&self, span: &Range<usize>) -> Box<Loc> {
        self.loc(span.start)
    }

    /// The key whose value starts at `offset` (`key = <value>`), or the first key on that line.
    fn key_before(&self, offset: usize) -> String {
        let bytes = self.text.as_bytes();
        let mut i = offset.min(bytes.len());
        while i > 0 && bytes[i - 1].is_ascii_whitespace() && bytes[i - 1] != b'\n' {
            i -= 1;
        }
        if i > 0 && bytes[i - 1] == b'=' {
            i -= 1;
            while i > 0 && (bytes[i - 1] == b' ' || bytes[i - 1] == b'\t') {
                i -= 1;
            }
            let end = i;
            while i > 0 && is_key_byte(bytes[i - 1]) {
                i -= 1;
            }
            if i < end {
                return self.text[i..end].to_string();
            }
        }
        let line_start = self.text[..offset.min(self.text.len())]
            .rfind('\n')
            .map_or(0, |p| p + 1);
        let line = &self.text[line_start..];
        match line.find('=') {
            Some(eq) => line[..eq].trim().to_string(),
            None => "?".to_string(),
        }
    }
}

fn is_key_byte(b: u8) -> bool {
    b.is_ascii_alphanumeric() || b == b'_' || b == b'-'
}

fn is_header(body: &str) -> bool {
    body.starts_with('[')
        && body.ends_with(']')
        && body
            .trim_matches(|c| c == '[' || c == ']')
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "_-. \"'".contains(c))
        && !body.trim_matches(|c| c == '[' || c == ']').is_empty()
}

/// For `[camera.sim]`, the array-of-tables element it belongs to (`[[camera]] #3`).
fn array_parent(body: &str, counts: &HashMap<String, usize>) -> Option<String> {
    let inner = body.trim_matches(|c| c == '[' || c == ']');
    let first = inner.split('.').next()?.trim();
    let key = format!("[[{first}]]");
    counts.get(&key).map(|n| format!("{key} #{n}"))
}

/// The first backquoted word of a serde message (`unknown field `x`, …` → `x`).
fn backquoted(msg: &str) -> Option<&str> {
    let start = msg.find('`')? + 1;
    let len = msg[start..].find('`')?;
    Some(&msg[start..start + len])
}

/// `translation_cm` → `("translation", "cm")` when the suffix is a unit word.
fn split_unit(key: &str) -> Option<(&str, &str)> {
    let (stem, unit) = key.rsplit_once('_')?;
    UNIT_WORDS
        .contains(&unit.to_ascii_lowercase().as_str())
        .then_some((stem, unit))
}

/// `"12 cm"` / `"12cm"` / `"-3.5 deg"` → true: a number followed by a unit word.
fn is_number_with_unit(s: &str) -> bool {
    let s = s.trim();
    let split = s
        .find(|c: char| !(c.is_ascii_digit() || "+-.eE".contains(c)))
        .unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    num.parse::<f64>().is_ok() && UNIT_WORDS.contains(&unit.trim().to_ascii_lowercase().as_str())
}

fn map_de_error(src: &Src<'_>, e: &toml::de::Error) -> RigError {
    let span = e.span().unwrap_or(0..0);
    let loc = src.loc_span(&span);
    let msg = e.message().trim().to_string();
    if let Some(rest) = msg.strip_prefix("unknown field ") {
        let field = backquoted(rest).unwrap_or("?").to_string();
        let expected = rest
            .split_once(", expected ")
            .map(|(_, x)| x.trim_start_matches("one of ").to_string())
            .unwrap_or_else(|| "no keys here".to_string());
        if let Some((stem, unit)) = split_unit(&field) {
            let same_stem: Vec<&str> = expected
                .split([',', ' '])
                .map(|k| k.trim_matches('`'))
                .filter(|k| !k.is_empty() && *k != "or")
                .filter(|k| split_unit(k).is_some_and(|(s, _)| s == stem))
                .collect();
            if !same_stem.is_empty() {
                let hint = format!(
                    "`{unit}` is not a unit this key takes; write {} (the unit is part of the key \
                     name; the value is a bare number)",
                    same_stem
                        .iter()
                        .map(|k| format!("`{k}`"))
                        .collect::<Vec<_>>()
                        .join(" or ")
                );
                return RigError::WrongUnit { loc, field, hint };
            }
        }
        return RigError::UnknownField {
            loc,
            field,
            expected,
        };
    }
    if let Some(rest) = msg.strip_prefix("missing field ") {
        let field = backquoted(rest).unwrap_or("?").to_string();
        return RigError::MissingField { loc, field };
    }
    let field = src.key_before(span.start);
    if let Some(rest) = msg.strip_prefix("invalid type: string ") {
        let value = rest
            .split(", expected")
            .next()
            .unwrap_or("")
            .trim_matches('"');
        if is_number_with_unit(value) {
            let hint = format!(
                "value \"{value}\" carries a unit; write a bare number in the unit of the key \
                 name (`{field}`)"
            );
            return RigError::WrongUnit { loc, field, hint };
        }
    }
    RigError::BadValue {
        loc,
        field,
        message: msg,
    }
}

pub(super) fn parse(text: &str, path: &Path) -> Result<Rig, RigError> {
    let src = Src {
        text,
        path: path.display().to_string(),
    };
    // Syntax first, so schema messages never have to explain broken TOML.
    if let Err(e) = text.parse::<toml::Table>() {
        let span = e.span().unwrap_or(0..0);
        return Err(RigError::Syntax {
            loc: src.loc_span(&span),
            message: e.message().trim().to_string(),
        });
    }
    let raw: RawFile = toml::from_str(text).map_err(|e| map_de_error(&src, &e))?;
    build(&src, raw, path.to_path_buf())
}

fn invalid(loc: Box<Loc>, field: &str, message: impl Into<String>) -> RigError {
    RigError::Invalid {
        loc,
        field: field.to_string(),
        message: message.into(),
    }
}

/// Rejects `/dev/videoN` in any device-match key.
fn check_dev_video(
    src: &Src<'_>,
    camera: &str,
    field: &str,
    v: &Spanned<String>,
) -> Result<(), RigError> {
    if v.get_ref().trim().starts_with("/dev/video") {
        return Err(RigError::DevVideo {
            loc: src.loc_span(&v.span()),
            field: field.to_string(),
            camera: camera.to_string(),
            value: v.get_ref().clone(),
        });
    }
    Ok(())
}

/// Exactly one of serial / by_id / ip, none of them `/dev/videoN`.
fn device_match(
    src: &Src<'_>,
    owner: &str,
    serial: &Option<Spanned<String>>,
    by_id: &Option<Spanned<String>>,
    ip: &Option<Spanned<String>>,
) -> Result<Option<DeviceMatch>, RigError> {
    let given: Vec<(&str, &Spanned<String>)> = [("serial", serial), ("by_id", by_id), ("ip", ip)]
        .into_iter()
        .filter_map(|(k, v)| v.as_ref().map(|v| (k, v)))
        .collect();
    for (k, v) in &given {
        check_dev_video(src, owner, k, v)?;
    }
    match given.as_slice() {
        [] => Ok(None),
        [(k, v)] => {
            let s = v.get_ref().trim().to_string();
            if s.is_empty() {
                return Err(invalid(src.loc_span(&v.span()), k, "empty device match"));
            }
            Ok(Some(match *k {
                "serial" => DeviceMatch::Serial(s),
                "by_id" => {
                    if !s.starts_with("/dev/v4l/by-id/") && !s.starts_with("/dev/serial/by-id/") {
                        return Err(invalid(
                            src.loc_span(&v.span()),
                            k,
                            format!(
                                "`{s}` is not a by-id link; expected /dev/v4l/by-id/… (cameras) \
                                 or /dev/serial/by-id/… (trigger boxes)"
                            ),
                        ));
                    }
                    DeviceMatch::ById(s)
                }
                _ => DeviceMatch::Ip(s),
            }))
        }
        [_, (k2, v2), ..] => Err(invalid(
            src.loc_span(&v2.span()),
            k2,
            format!(
                "`{owner}` has more than one device match ({}); give exactly one",
                given.iter().map(|(k, _)| *k).collect::<Vec<_>>().join(", ")
            ),
        )),
    }
}

fn lens(src: &Src<'_>, field: &str, l: &Spanned<RawLens>) -> Result<NominalLens, RigError> {
    let loc = || src.loc_span(&l.span());
    let raw = l.get_ref();
    let upper = raw.model.trim().to_ascii_uppercase();
    let canonical = if upper.starts_with("LENSMODEL_") {
        upper
    } else {
        format!("LENSMODEL_{upper}")
    };
    let Some(&(name, n)) = LENS_MODELS.iter().find(|(m, _)| *m == canonical) else {
        return Err(invalid(
            loc(),
            field,
            format!(
                "unknown lens model `{}`; known: {}",
                raw.model,
                LENS_MODELS.map(|(m, _)| m).join(", ")
            ),
        ));
    };
    if raw.intrinsics.len() != n {
        return Err(invalid(
            loc(),
            field,
            format!(
                "{name} takes {n} intrinsics (fx fy cx cy + distortion, mrcal order), got {}",
                raw.intrinsics.len()
            ),
        ));
    }
    if raw.intrinsics.iter().any(|v| !v.is_finite()) || raw.intrinsics[0] <= 0.0 {
        return Err(invalid(
            loc(),
            field,
            "intrinsics must be finite with fx, fy > 0",
        ));
    }
    if raw.intrinsics[1] <= 0.0 {
        return Err(invalid(loc(), field, "fy must be > 0"));
    }
    Ok(NominalLens {
        model: name.to_string(),
        intrinsics: raw.intrinsics.clone(),
    })
}

fn check_rate(src: &Src<'_>, offset: usize, field: &str, v: Option<f64>) -> Result<(), RigError> {
    if let Some(p) = v {
        if !(0.0..=1.0).contains(&p) {
            return Err(invalid(
                src.loc(offset),
                field,
                format!("{p} is not a probability in [0, 1]"),
            ));
        }
    }
    Ok(())
}

/// The location of `key = …` inside the table starting at `table_off` (the table header when
/// the key is not written there).
fn key_loc(src: &Src<'_>, table_off: usize, key: &str) -> Box<Loc> {
    let start = table_off.min(src.text.len());
    let mut pos = start;
    for (i, line) in src.text[start..].split_inclusive('\n').enumerate() {
        let body = line.trim_start();
        if i > 0 && body.starts_with('[') {
            break;
        }
        if let Some(rest) = body.strip_prefix(key) {
            if rest.trim_start().starts_with('=') {
                return src.loc(pos + (line.len() - body.len()));
            }
        }
        pos += line.len();
    }
    src.loc(table_off)
}

/// A pose's numbers must be finite and physical: angles within ±[`MAX_ROTATION_DEG`],
/// translations within ±[`MAX_RIG_TRANSLATION_MM`].
fn check_pose(src: &Src<'_>, offset: usize, field: &str, p: &raw::RawPose) -> Result<(), RigError> {
    for (part, vals, max) in [
        ("rotation_deg", p.rotation_deg, MAX_ROTATION_DEG),
        ("translation_mm", p.translation_mm, MAX_RIG_TRANSLATION_MM),
    ] {
        if let Some(v) = vals.iter().find(|v| !(v.is_finite() && v.abs() <= max)) {
            return Err(invalid(
                src.loc(offset),
                field,
                format!("{part}: {v} must be finite and within ±{max}"),
            ));
        }
    }
    Ok(())
}

fn check_non_negative(
    src: &Src<'_>,
    offset: usize,
    fields: &[(&str, Option<f64>)],
) -> Result<(), RigError> {
    for (k, v) in fields {
        if let Some(v) = v {
            if !(v.is_finite() && *v >= 0.0) {
                return Err(invalid(src.loc(offset), k, format!("{v} must be >= 0")));
            }
        }
    }
    Ok(())
}

fn check_sim_camera(src: &Src<'_>, offset: usize, s: &raw::RawSimCamera) -> Result<(), RigError> {
    check_rate(src, offset, "drop_rate", s.drop_rate)?;
    check_rate(src, offset, "burst_rate", s.burst_rate)?;
    check_rate(src, offset, "corrupt_rate", s.corrupt_rate)?;
    check_rate(src, offset, "vignetting", s.vignetting)?;
    check_non_negative(
        src,
        offset,
        &[
            ("trigger_latency_us", s.trigger_latency_us),
            ("trigger_jitter_us", s.trigger_jitter_us),
            ("host_latency_us", s.host_latency_us),
            ("host_jitter_us", s.host_jitter_us),
            ("pixel_noise_dn", s.pixel_noise_dn),
            ("blur_px", s.blur_px),
        ],
    )
}

fn build(src: &Src<'_>, raw: RawFile, path: PathBuf) -> Result<Rig, RigError> {
    let rig_offset = src.text.find("[rig]").unwrap_or(0);
    if raw.rig.id.trim().is_empty() {
        return Err(invalid(src.loc(rig_offset), "id", "rig id is empty"));
    }
    if !(raw.rig.sync_tolerance_us.is_finite() && raw.rig.sync_tolerance_us > 0.0) {
        return Err(invalid(
            src.loc(rig_offset),
            "sync_tolerance_us",
            "must be > 0",
        ));
    }

    // Trigger.
    let t = &raw.trigger;
    let t_off = t.source.span().start;
    let kind = match t.source.get_ref() {
        raw::RawTriggerKind::Software => TriggerKind::Software,
        raw::RawTriggerKind::Serial => TriggerKind::Serial,
        raw::RawTriggerKind::UsbHid => TriggerKind::UsbHid,
        raw::RawTriggerKind::GenicamAction => TriggerKind::GenicamAction,
        raw::RawTriggerKind::FreeRun => TriggerKind::FreeRun,
    };
    let device = device_match(src, "trigger", &t.serial, &t.by_id, &t.ip)?;
    match t.rate_hz {
        Some(r) if !(r.is_finite() && r >= RATE_RANGE_HZ.0 && r <= RATE_RANGE_HZ.1) => {
            return Err(invalid(
                key_loc(src, t_off, "rate_hz"),
                "rate_hz",
                format!(
                    "{r} must be in {}..={} Hz",
                    RATE_RANGE_HZ.0, RATE_RANGE_HZ.1
                ),
            ))
        }
        None if kind != TriggerKind::FreeRun => {
            return Err(RigError::MissingField {
                loc: src.loc(t_off),
                field: "rate_hz".into(),
            })
        }
        _ => {}
    }
    let need = |ok: bool, field: &str, why: &str| -> Result<(), RigError> {
        if ok {
            Ok(())
        } else {
            Err(invalid(src.loc(t_off), field, why.to_string()))
        }
    };
    match kind {
        TriggerKind::Serial => {
            need(
                device.is_some(),
                "by_id",
                "a serial trigger needs `by_id = \"/dev/serial/by-id/…\"` or `serial`",
            )?;
            need(t.baud.is_some(), "baud", "a serial trigger needs `baud`")?;
        }
        TriggerKind::UsbHid => need(
            device.is_some() || t.usb_vid_pid.is_some(),
            "usb_vid_pid",
            "a usb-hid trigger needs `usb_vid_pid = [vid, pid]` or `serial`",
        )?,
        TriggerKind::GenicamAction => need(
            t.action.is_some(),
            "action",
            "a genicam-action trigger needs `action = { device_key, group_key, group_mask }`",
        )?,
        _ => {}
    }
    let trigger = TriggerConfig {
        kind,
        rate_hz: t.rate_hz,
        device,
        baud: t.baud,
        usb_vid_pid: t.usb_vid_pid,
        action: t.action.as_ref().map(|a| ActionCommand {
            device_key: a.device_key,
            group_key: a.group_key,
            group_mask: a.group_mask,
        }),
    };

    // Cameras.
    if raw.camera.is_empty() {
        return Err(RigError::MissingField {
            loc: src.loc(src.text.len()),
            field: "camera".into(),
        });
    }
    let mut first_line: HashMap<String, usize> = HashMap::new();
    // (backend, serial) -> (camera id, line), for duplicate serials.
    let mut serials: Vec<((RawBackend, String), String, usize)> = Vec::new();
    let mut cameras = Vec::with_capacity(raw.camera.len());
    let mut sim_inputs = Vec::with_capacity(raw.camera.len());
    for (index, c_sp) in raw.camera.iter().enumerate() {
        let c = c_sp.get_ref();
        let c_off = c_sp.span().start;
        let id = c.id.get_ref().trim().to_string();
        let id_loc = src.loc_span(&c.id.span());
        if id.is_empty() {
            return Err(invalid(id_loc, "id", "camera id is empty"));
        }
        if let Some(&first) = first_line.get(&id) {
            return Err(RigError::DuplicateCameraId {
                loc: id_loc,
                id,
                first_line: first,
            });
        }
        first_line.insert(id.clone(), id_loc.line);

        let device = device_match(src, &id, &c.serial, &c.by_id, &c.ip)?.ok_or_else(|| {
            RigError::MissingField {
                loc: src.loc(c_off),
                field: "serial | by_id | ip".into(),
            }
        })?;

        if let DeviceMatch::Serial(serial) = &device {
            let key = (c.backend, serial.clone());
            if let Some(first) = serials.iter().find(|(k, _, _)| *k == key) {
                return Err(invalid(
                    key_loc(src, c_off, "serial"),
                    "serial",
                    format!(
                        "serial `{serial}` is also camera `{}`'s (line {}): one device cannot \
                         be two cameras",
                        first.1, first.2
                    ),
                ));
            }
            serials.push((key, id.clone(), id_loc.line));
        }

        let [w, h] = *c.resolution.get_ref();
        let (w64, h64) = (u64::from(w), u64::from(h));
        if w == 0
            || h == 0
            || w64 > MAX_SENSOR_SIDE
            || h64 > MAX_SENSOR_SIDE
            || w64 * h64 > MAX_SENSOR_PIXELS
        {
            return Err(invalid(
                src.loc_span(&c.resolution.span()),
                "resolution",
                format!(
                    "{w}x{h}: width and height must be 1..={MAX_SENSOR_SIDE} and at most \
                     {MAX_SENSOR_PIXELS} pixels in all"
                ),
            ));
        }
        let fps = *c.fps.get_ref();
        if !(fps.is_finite() && fps >= RATE_RANGE_HZ.0 && fps <= RATE_RANGE_HZ.1) {
            return Err(invalid(
                src.loc_span(&c.fps.span()),
                "fps",
                format!(
                    "{fps} must be in {}..={} Hz",
                    RATE_RANGE_HZ.0, RATE_RANGE_HZ.1
                ),
            ));
        }
        if !(c.gain_db.is_finite() && c.gain_db >= GAIN_RANGE_DB.0 && c.gain_db <= GAIN_RANGE_DB.1)
        {
            return Err(invalid(
                key_loc(src, c_off, "gain_db"),
                "gain_db",
                format!(
                    "{} must be in {}..={} dB",
                    c.gain_db, GAIN_RANGE_DB.0, GAIN_RANGE_DB.1
                ),
            ));
        }
        if let Some(p) = &c.cam_from_rig {
            check_pose(src, p.span().start, "cam_from_rig", p.get_ref())?;
        }
        let exposure_us = *c.exposure_us.get_ref();
        let period_us = 1e6 / fps;
        if !(exposure_us.is_finite() && exposure_us > 0.0 && exposure_us <= period_us) {
            return Err(invalid(
                src.loc_span(&c.exposure_us.span()),
                "exposure_us",
                format!("{exposure_us} µs must be > 0 and fit in one frame period ({period_us:.1} µs at {fps} fps)"),
            ));
        }

        let nominal_lens = c.lens.as_ref().map(|l| lens(src, "lens", l)).transpose()?;
        let cam_from_rig = c
            .cam_from_rig
            .as_ref()
            .map(|p| sim::pose_to_rt(p.get_ref()));
        let tolerance = match &c.tolerance {
            None => None,
            Some(tol) => {
                if cam_from_rig.is_none() {
                    return Err(RigError::ToleranceWithoutPose {
                        loc: src.loc_span(&tol.span()),
                        camera: id,
                    });
                }
                let t = tol.get_ref();
                check_non_negative(
                    src,
                    tol.span().start,
                    &[("rot_deg", Some(t.rot_deg)), ("trans_mm", Some(t.trans_mm))],
                )?;
                Some(PoseTolerance {
                    rot_rad: t.rot_deg * RAD_PER_DEG,
                    trans_m: t.trans_mm * M_PER_MM,
                })
            }
        };
        let depth = match &c.depth {
            None => None,
            Some(d) => {
                let r = d.get_ref();
                if !r.pixel_format.get_ref().is_depth() {
                    return Err(invalid(
                        src.loc_span(&r.pixel_format.span()),
                        "pixel_format",
                        "a depth stream takes DEPTH16_MM or DEPTH_F32_M",
                    ));
                }
                if r.resolution[0] == 0 || r.resolution[1] == 0 || r.range_m[0] >= r.range_m[1] {
                    return Err(invalid(
                        src.loc_span(&d.span()),
                        "depth",
                        "resolution must be > 0 and range_m = [near, far] with near < far",
                    ));
                }
                Some(DepthStream {
                    width: r.resolution[0],
                    height: r.resolution[1],
                    pixel_format: *r.pixel_format.get_ref(),
                    range_m: r.range_m,
                })
            }
        };
        let true_lens = match c.sim.as_ref() {
            Some(s) => {
                check_sim_camera(src, s.span().start, s.get_ref())?;
                s.get_ref()
                    .true_lens
                    .as_ref()
                    .map(|l| lens(src, "true_lens", l))
                    .transpose()?
            }
            None => None,
        };

        sim_inputs.push((true_lens, c.sim.as_ref().map(|s| s.get_ref().clone())));
        cameras.push(CameraSpec {
            id,
            index,
            line: src.line_of(c_off),
            backend: match c.backend {
                RawBackend::Sim => Backend::Sim,
                RawBackend::V4l => Backend::V4l,
                RawBackend::Nokhwa => Backend::Nokhwa,
                RawBackend::Genicam => Backend::Genicam,
                RawBackend::Phone => Backend::Phone,
            },
            device,
            settings: CameraSettings {
                width: w,
                height: h,
                pixel_format: c.pixel_format,
                fps,
                exposure_us,
                gain_db: c.gain_db,
                trigger: match c.trigger {
                    RawCameraTrigger::Rig => CameraTrigger::Rig,
                    RawCameraTrigger::FreeRun => CameraTrigger::FreeRun,
                },
                trigger_line: c.trigger_line.clone(),
            },
            lens: nominal_lens,
            cam_from_rig,
            tolerance,
            depth,
        });
    }

    // Rig frame.
    let rig_frame = match &raw.rig.rig_frame {
        Some(f) if f.get_ref() == "free" => RigFrame::Free,
        Some(f) => match cameras.iter().position(|c| &c.id == f.get_ref()) {
            Some(i) => RigFrame::Camera(i),
            None => {
                return Err(invalid(
                    src.loc_span(&f.span()),
                    "rig_frame",
                    format!("`{}` is neither a camera id nor \"free\"", f.get_ref()),
                ))
            }
        },
        None => RigFrame::Camera(0),
    };
    if let RigFrame::Camera(i) = rig_frame {
        let c = &cameras[i];
        if let Some(rt) = c.cam_from_rig {
            let off =
                rt.r.iter()
                    .chain(rt.t.iter())
                    .fold(0.0f64, |m, v| m.max(v.abs()));
            if off > IDENTITY_TOL {
                return Err(invalid(
                    src.loc_span(&raw.camera[i].span()),
                    "cam_from_rig",
                    format!(
                        "camera `{}` defines the rig frame, so its cam_from_rig must be identity \
                         (or set `[rig] rig_frame = \"free\"`)",
                        c.id
                    ),
                ));
            }
        }
    }

    // Storage.
    let storage = match &raw.storage {
        Some(s) => Storage {
            root: PathBuf::from(&s.root),
            min_free_mb: s.min_free_mb,
        },
        None => Storage {
            root: PathBuf::from(DEFAULT_STORAGE_ROOT),
            min_free_mb: DEFAULT_MIN_FREE_MB,
        },
    };

    // Simulation.
    let sim = match &raw.sim {
        None => None,
        Some(s_sp) => {
            let s = s_sp.get_ref();
            let s_off = s_sp.span().start;
            if !cameras.iter().any(|c| c.backend == Backend::Sim) {
                return Err(invalid(
                    src.loc(s_off),
                    "sim",
                    "[sim] given but no camera has backend = \"sim\"",
                ));
            }
            check_sim_camera(src, s_off, &s.defaults())?;
            check_non_negative(
                src,
                s_off,
                &[
                    ("clock_offset_spread_us", Some(s.clock_offset_spread_us)),
                    ("drift_spread_ppm", Some(s.drift_spread_ppm)),
                    ("lens_jitter.focal_rel", Some(s.lens_jitter.focal_rel)),
                    ("lens_jitter.center_px", Some(s.lens_jitter.center_px)),
                    (
                        "lens_jitter.distortion_abs",
                        Some(s.lens_jitter.distortion_abs),
                    ),
                    ("pose_jitter.rot_deg", Some(s.pose_jitter.rot_deg)),
                    ("pose_jitter.trans_mm", Some(s.pose_jitter.trans_mm)),
                    ("reference_exposure_us", s.reference_exposure_us),
                ],
            )?;
            let mut unplug = Vec::with_capacity(s.unplug.len());
            for u in &s.unplug {
                let Some(ci) = cameras.iter().position(|c| &c.id == u.camera.get_ref()) else {
                    return Err(invalid(
                        src.loc_span(&u.camera.span()),
                        "camera",
                        format!("unplug names unknown camera `{}`", u.camera.get_ref()),
                    ));
                };
                if u.down_frames == 0 {
                    return Err(invalid(
                        src.loc_span(&u.camera.span()),
                        "down_frames",
                        "must be > 0",
                    ));
                }
                unplug.push(UnplugEvent {
                    camera: ci,
                    at_frame: u.at_frame,
                    down_frames: u.down_frames,
                });
            }
            let motion = match &s.motion {
                None => SimMotion::Static,
                Some(m) => match m.kind {
                    RawMotionKind::Static => SimMotion::Static,
                    RawMotionKind::Orbit => {
                        if !(m.period_s > 0.0 && m.radius_m > 0.0) {
                            return Err(invalid(
                                src.loc(s_off),
                                "motion",
                                "an orbit needs radius_m > 0 and period_s > 0",
                            ));
                        }
                        SimMotion::Orbit {
                            radius_m: m.radius_m,
                            height_m: m.height_m,
                            period_s: m.period_s,
                            look_at_m: m.look_at_m,
                        }
                    }
                },
            };
            let moving_object = match &s.moving_object {
                None => None,
                Some(m) => {
                    let n = m.crossing_framesets.get_ref();
                    if *n < MIN_CROSSING_FRAMESETS {
                        return Err(invalid(
                            src.loc_span(&m.crossing_framesets.span()),
                            "moving_object.crossing_framesets",
                            format!(
                                "{n}: the object needs at least {MIN_CROSSING_FRAMESETS} \
                                 framesets to cross its path (one end, the other)"
                            ),
                        ));
                    }
                    Some(SimMovingObject {
                        crossing_framesets: *n,
                    })
                }
            };
            let sim_cams = cameras
                .iter()
                .zip(sim_inputs)
                .map(|(c, (true_lens, overrides))| {
                    sim::resolve_camera(
                        s,
                        c.index,
                        &CameraInput {
                            overrides: overrides.as_ref(),
                            nominal_lens: c.lens.as_ref(),
                            true_lens,
                            nominal_pose: c.nominal_cam_from_rig(rig_frame),
                            exposure_us: c.settings.exposure_us,
                            defines_rig_frame: rig_frame == RigFrame::Camera(c.index),
                        },
                    )
                })
                .collect();
            Some(SimConfig {
                seed: s.seed,
                cameras: sim_cams,
                unplug,
                motion,
                moving_object,
            })
        }
    };

    Ok(Rig {
        path,
        id: raw.rig.id.trim().to_string(),
        description: raw.rig.description.clone(),
        sync_tolerance_ns: (raw.rig.sync_tolerance_us * NS_PER_US).round() as i64,
        rig_frame,
        storage,
        trigger,
        cameras,
        sim,
        source_toml: src.text.to_string(),
    })
}
