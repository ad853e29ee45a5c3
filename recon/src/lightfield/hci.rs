//! HCI 4D light-field benchmark format (Honauer et al., ACCV 2016), so anyone can score the
//! output with the benchmark's own toolkit: a scene folder of `input_CamNNN.png` (NNN =
//! 9·row + col on the 9 × 9 grid, centre 040), an optional `parameters.cfg` (INI), and
//! disparity as little-endian float PFM stored bottom row first, in pixels per grid step,
//! positive = nearer than the focus plane. A centre pixel (x, y) with disparity d appears in
//! view (row, col) at x − (col − 4)·d, y − (row − 4)·d: with centres (col, row) in grid steps
//! this is [`super::map_pixel`] with δz = 0.

use super::{ArrayGeometry, LfView, LightField};
use crate::error::{ReconError, Result};
use crate::io::read_png;
use std::collections::BTreeMap;
use std::path::Path;

/// Side of the benchmark's view grid.
pub const GRID: u32 = 9;
/// Index of the centre view.
pub const CENTRE_VIEW: u32 = 40;
/// The benchmark leaves this many border pixels out of every score (at 512 × 512).
pub const EVAL_BORDER_PX: usize = 15;
/// Range searched when a scene has no `parameters.cfg`: the ±4 px per step that covers the
/// benchmark's scenes (and that learned methods on it assume).
pub const DEFAULT_DISP_RANGE: (f64, f64) = (-4.0, 4.0);

/// `parameters.cfg`, the fields used here.
#[derive(Clone, Debug, Default)]
pub struct HciParameters {
    pub disp_min: Option<f64>,
    pub disp_max: Option<f64>,
    pub focal_length_mm: Option<f64>,
    pub sensor_size_mm: Option<f64>,
    pub baseline_mm: Option<f64>,
    pub focus_distance_m: Option<f64>,
}

/// Parses `parameters.cfg` (INI: `[section]`, `key = value`); unknown keys are ignored, a
/// known key with a non-numeric value is an error naming file and line.
pub fn read_parameters(path: &Path) -> Result<HciParameters> {
    let text = std::fs::read_to_string(path).map_err(|e| ReconError::io(path, e))?;
    let mut p = HciParameters::default();
    for (n, line) in text.lines().enumerate() {
        let Some((k, v)) = line.split_once('=') else {
            continue;
        };
        let (k, v) = (k.trim(), v.trim());
        let slot = match k {
            "disp_min" => &mut p.disp_min,
            "disp_max" => &mut p.disp_max,
            "focal_length_mm" => &mut p.focal_length_mm,
            "sensor_size_mm" => &mut p.sensor_size_mm,
            "baseline_mm" => &mut p.baseline_mm,
            "focus_distance_m" => &mut p.focus_distance_m,
            _ => continue,
        };
        *slot = Some(v.parse::<f64>().map_err(|_| {
            ReconError::dataset(
                path,
                format!("line {}: `{k}` = `{v}` is not a number", n + 1),
            )
        })?);
    }
    Ok(p)
}

/// An HCI scene: the views found (any subset of the 9 × 9 grid) and its parameters.
pub struct HciScene {
    pub light_field: LightField,
    pub parameters: Option<HciParameters>,
}

impl HciScene {
    /// Searched disparity range: `parameters.cfg`'s, else [`DEFAULT_DISP_RANGE`].
    pub fn disparity_range(&self) -> (f64, f64) {
        match &self.parameters {
            Some(HciParameters {
                disp_min: Some(a),
                disp_max: Some(b),
                ..
            }) if a < b => (*a, *b),
            _ => DEFAULT_DISP_RANGE,
        }
    }
}

/// Reads every `input_CamNNN.png` of `dir` (8- or 16-bit RGB/RGBA/grey) and `parameters.cfg`
/// if present. Errors name the file: no views, an index beyond the grid, mixed sizes.
pub fn read_scene(dir: &Path) -> Result<HciScene> {
    let rd = std::fs::read_dir(dir).map_err(|e| ReconError::io(dir, e))?;
    let mut found: BTreeMap<u32, std::path::PathBuf> = BTreeMap::new();
    for entry in rd {
        let path = entry.map_err(|e| ReconError::io(dir, e))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if let Some(idx) = name
            .strip_prefix("input_Cam")
            .and_then(|r| r.strip_suffix(".png"))
            .and_then(|r| r.parse::<u32>().ok())
        {
            if idx >= GRID * GRID {
                return Err(ReconError::dataset(
                    &path,
                    format!("view index {idx} is beyond the 9x9 grid"),
                ));
            }
            found.insert(idx, path);
        }
    }
    if found.is_empty() {
        return Err(ReconError::dataset(dir, "no input_CamNNN.png views"));
    }
    let mut views = Vec::with_capacity(found.len());
    for (idx, path) in &found {
        let img = read_png(path)?.to_unit_f32();
        let rgb = match img.channels {
            3 => img,
            1 | 2 | 4 => {
                let c = img.channels as usize;
                let mut out = parallax_core::ImageF32::new(img.width, img.height, 3);
                for (o, p) in out.data.chunks_exact_mut(3).zip(img.data.chunks_exact(c)) {
                    if c <= 2 {
                        o.copy_from_slice(&[p[0]; 3]);
                    } else {
                        o.copy_from_slice(&p[..3]);
                    }
                }
                out
            }
            c => return Err(ReconError::dataset(path, format!("{c} channels"))),
        };
        let (row, col) = (idx / GRID, idx % GRID);
        let half = (GRID / 2) as f64;
        views.push(LfView {
            id: *idx,
            centre: [col as f64 - half, row as f64 - half, 0.0],
            rgb,
        });
    }
    let (w, h) = (views[0].rgb.width, views[0].rgb.height);
    if let Some(bad) = views.iter().find(|v| v.rgb.width != w || v.rgb.height != h) {
        return Err(ReconError::dataset(
            &found[&bad.id],
            format!(
                "{}x{} differs from the first view's {w}x{h}",
                bad.rgb.width, bad.rgb.height
            ),
        ));
    }
    let geometry = ArrayGeometry {
        inv_f_px: 0.0,
        cx: 0.5 * (w as f64 - 1.0),
        cy: 0.5 * (h as f64 - 1.0),
        pitch_m: None,
    };
    let cfg = dir.join("parameters.cfg");
    let parameters = if cfg.exists() {
        Some(read_parameters(&cfg)?)
    } else {
        None
    };
    Ok(HciScene {
        light_field: LightField::new(geometry, views)?,
        parameters,
    })
}

/// Writes a single-channel float PFM (little-endian, bottom row first, header scale −1).
pub fn write_pfm(path: &Path, width: u32, height: u32, data: &[f32]) -> Result<()> {
    if data.len() != width as usize * height as usize {
        return Err(ReconError::Config(format!(
            "{}: {} samples for {width}x{height}",
            path.display(),
            data.len()
        )));
    }
    let mut bytes = format!("Pf\n{width} {height}\n-1\n").into_bytes();
    for y in (0..height as usize).rev() {
        for v in &data[y * width as usize..(y + 1) * width as usize] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(path, bytes).map_err(|e| ReconError::io(path, e))
}

/// Reads a single-channel float PFM (either endianness; rows returned top first).
pub fn read_pfm(path: &Path) -> Result<(u32, u32, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| ReconError::io(path, e))?;
    let bad = |m: &str| ReconError::dataset(path, format!("PFM: {m}"));
    // Header: three whitespace-separated tokens lines: "Pf", "W H", "scale".
    let mut tokens = Vec::new();
    let mut pos = 0usize;
    while tokens.len() < 4 && pos < bytes.len() {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        tokens.push(String::from_utf8_lossy(&bytes[start..pos]).into_owned());
    }
    pos += 1; // the single whitespace byte after the scale
    if tokens.len() < 4 {
        return Err(bad("truncated header"));
    }
    if tokens[0] != "Pf" {
        return Err(bad(&format!(
            "`{}`: only single-channel `Pf` is supported",
            tokens[0]
        )));
    }
    let w: u32 = tokens[1].parse().map_err(|_| bad("bad width"))?;
    let h: u32 = tokens[2].parse().map_err(|_| bad("bad height"))?;
    let scale: f64 = tokens[3].parse().map_err(|_| bad("bad scale"))?;
    let n = w as usize * h as usize;
    if w == 0 || h == 0 || bytes.len() < pos + 4 * n {
        return Err(bad(&format!(
            "{w}x{h} needs {} data bytes, file has {}",
            4 * n,
            bytes.len().saturating_sub(pos)
        )));
    }
    let mut out = vec![0.0f32; n];
    for (i, c) in bytes[pos..pos + 4 * n].chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if scale < 0.0 {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        let (y, x) = (i / w as usize, i % w as usize);
        out[(h as usize - 1 - y) * w as usize + x] = v;
    }
    Ok((w, h, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pfm_round_trip_and_bad_files() {
        let dir = crate::test_util::temp_dir("lf_pfm");
        let p = dir.join("d.pfm");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.25 - 1.0).collect();
        write_pfm(&p, 4, 3, &data).unwrap();
        let (w, h, back) = read_pfm(&p).unwrap();
        assert_eq!((w, h), (4, 3));
        assert_eq!(back, data);
        std::fs::write(&p, b"Pf\n4 3\n-1\n\0\0").unwrap();
        let e = read_pfm(&p).unwrap_err().to_string();
        assert!(e.contains("d.pfm") && e.contains("data bytes"), "{e}");
        std::fs::write(
            dir.join("parameters.cfg"),
            "[meta]\ndisp_min = -1.5\ndisp_max = oops\n",
        )
        .unwrap();
        let e = read_parameters(&dir.join("parameters.cfg"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 3") && e.contains("disp_max"), "{e}");
    }
}
