//! Raster images of the report: PNG/PFM decoding (bounded), box-filter downscaling, mosaics
//! with guide lines, colour-mapped depth and disparity, mask outlines, PNG encoding.

use std::path::Path;

use parallax_core::limits::{check_pixels, read_file, MAX_IMAGE_FILE_BYTES};

use crate::ReportError;

/// An 8-bit RGB image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// One channel of floats (depth in metres, disparity in px, mask in [0, 1]); NaN = no value.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

fn bad(path: &Path, what: impl Into<String>) -> ReportError {
    ReportError::Image {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

/// Decoded PNG: channels and samples normalised to [0, 1] (16-bit keeps its precision).
struct Decoded {
    width: u32,
    height: u32,
    channels: usize,
    samples: Vec<f32>,
    /// Largest sample value of the bit depth (255 or 65535).
    max_raw: f32,
    raw16: Option<Vec<u16>>,
}

fn decode_png(path: &Path) -> Result<Decoded, ReportError> {
    let bytes = read_file(path, MAX_IMAGE_FILE_BYTES)?;
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec
        .read_info()
        .map_err(|e| bad(path, format!("not a PNG: {e}")))?;
    let info = reader.info();
    check_pixels(path, info.width as u64, info.height as u64)?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(path, format!("PNG data: {e}")))?;
    let channels = frame.color_type.samples();
    let (w, h) = (frame.width, frame.height);
    let n = w as usize * h as usize * channels;
    let (samples, max_raw, raw16) = match frame.bit_depth {
        png::BitDepth::Sixteen => {
            let raw: Vec<u16> = buf[..2 * n]
                .chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect();
            (
                raw.iter().map(|&v| v as f32 / 65535.0).collect(),
                65535.0,
                Some(raw),
            )
        }
        _ => (
            buf[..n].iter().map(|&v| v as f32 / 255.0).collect(),
            255.0,
            None,
        ),
    };
    Ok(Decoded {
        width: w,
        height: h,
        channels,
        samples,
        max_raw,
        raw16,
    })
}

/// Reads a PNG as RGB (grey is replicated, alpha dropped).
pub fn load_rgb(path: &Path) -> Result<Rgb, ReportError> {
    let d = decode_png(path)?;
    let mut data = Vec::with_capacity(d.width as usize * d.height as usize * 3);
    for px in d.samples.chunks_exact(d.channels) {
        let to8 = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
        match d.channels {
            1 | 2 => {
                let g = to8(px[0]);
                data.extend_from_slice(&[g, g, g]);
            }
            _ => data.extend_from_slice(&[to8(px[0]), to8(px[1]), to8(px[2])]),
        }
    }
    Ok(Rgb {
        width: d.width,
        height: d.height,
        data,
    })
}

/// Reads a one-channel PNG as raw sample values × `scale` (a 16-bit depth PNG in mm with
/// `scale = 1e-3` gives metres); 0 is "no value" (NaN).
pub fn load_plane(path: &Path, scale: f32) -> Result<Plane, ReportError> {
    let d = decode_png(path)?;
    let raw: Vec<f32> = match &d.raw16 {
        Some(r) => r.iter().step_by(d.channels).map(|&v| v as f32).collect(),
        None => d
            .samples
            .iter()
            .step_by(d.channels)
            .map(|&v| v * d.max_raw)
            .collect(),
    };
    Ok(Plane {
        width: d.width,
        height: d.height,
        data: raw
            .into_iter()
            .map(|v| if v == 0.0 { f32::NAN } else { v * scale })
            .collect(),
    })
}

/// Reads a PFM (`Pf`, one channel; bottom row first, as the format stores it) top row first.
pub fn load_pfm(path: &Path) -> Result<Plane, ReportError> {
    let bytes = read_file(path, MAX_IMAGE_FILE_BYTES)?;
    let mut fields = Vec::new();
    let mut pos = 0;
    while fields.len() < 4 && pos < bytes.len() {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        fields.push(String::from_utf8_lossy(&bytes[start..pos]).to_string());
    }
    pos += 1; // the single whitespace byte before the data
    if fields.len() < 4 || fields[0] != "Pf" {
        return Err(bad(path, "not a one-channel PFM (`Pf` header)"));
    }
    let parse = |s: &str, what: &str| -> Result<u32, ReportError> {
        s.parse()
            .map_err(|_| bad(path, format!("PFM {what} `{s}` is not a number")))
    };
    let (w, h) = (parse(&fields[1], "width")?, parse(&fields[2], "height")?);
    check_pixels(path, w as u64, h as u64)?;
    let scale: f32 = fields[3]
        .parse()
        .map_err(|_| bad(path, format!("PFM scale `{}` is not a number", fields[3])))?;
    let n = w as usize * h as usize;
    let body = bytes
        .get(pos..pos + 4 * n)
        .ok_or_else(|| bad(path, format!("PFM data shorter than {w}x{h} floats")))?;
    let mut data = vec![0f32; n];
    for (i, c) in body.chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if scale < 0.0 {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        let (x, y) = (i % w as usize, i / w as usize);
        data[(h as usize - 1 - y) * w as usize + x] = if v.is_finite() { v } else { f32::NAN };
    }
    Ok(Plane {
        width: w,
        height: h,
        data,
    })
}

impl Rgb {
    pub fn new(width: u32, height: u32, fill: [u8; 3]) -> Rgb {
        Rgb {
            width,
            height,
            data: fill
                .iter()
                .copied()
                .cycle()
                .take(width as usize * height as usize * 3)
                .collect(),
        }
    }

    /// Box-filtered copy at most `max_w` wide (aspect kept); no upscaling.
    pub fn fit_width(&self, max_w: u32) -> Rgb {
        if self.width <= max_w || self.width == 0 {
            return self.clone();
        }
        let w = max_w.max(1);
        let h = ((self.height as u64 * w as u64) / self.width as u64).max(1) as u32;
        self.resize(w, h)
    }

    /// Box-filtered (down) or nearest (up) resize to `w × h`.
    pub fn resize(&self, w: u32, h: u32) -> Rgb {
        let mut out = Rgb::new(w, h, [0, 0, 0]);
        let (sx, sy) = (self.width as f64 / w as f64, self.height as f64 / h as f64);
        for y in 0..h {
            let y0 = (y as f64 * sy) as u32;
            let y1 = (((y + 1) as f64 * sy) as u32).clamp(y0 + 1, self.height);
            for x in 0..w {
                let x0 = (x as f64 * sx) as u32;
                let x1 = (((x + 1) as f64 * sx) as u32).clamp(x0 + 1, self.width);
                let mut acc = [0u32; 3];
                for yy in y0..y1 {
                    for xx in x0..x1 {
                        let o = ((yy * self.width + xx) * 3) as usize;
                        for (a, &v) in acc.iter_mut().zip(&self.data[o..o + 3]) {
                            *a += v as u32;
                        }
                    }
                }
                let n = (y1 - y0) * (x1 - x0);
                let o = ((y * w + x) * 3) as usize;
                for (d, a) in out.data[o..o + 3].iter_mut().zip(acc) {
                    *d = (a / n.max(1)) as u8;
                }
            }
        }
        out
    }

    pub fn put(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.width && (y as u32) < self.height {
            let o = ((y as u32 * self.width + x as u32) * 3) as usize;
            self.data[o..o + 3].copy_from_slice(&rgb);
        }
    }

    /// Pastes `src` with its top-left corner at (x, y).
    pub fn blit(&mut self, src: &Rgb, x: u32, y: u32) {
        for sy in 0..src.height {
            for sx in 0..src.width {
                let o = ((sy * src.width + sx) * 3) as usize;
                self.put(
                    (x + sx) as i64,
                    (y + sy) as i64,
                    [src.data[o], src.data[o + 1], src.data[o + 2]],
                );
            }
        }
    }

    /// A horizontal line across the whole width, drawn with alternating dashes.
    pub fn hline(&mut self, y: u32, rgb: [u8; 3]) {
        for x in 0..self.width {
            if (x / 6) % 2 == 0 {
                self.put(x as i64, y as i64, rgb);
            }
        }
    }

    /// A vertical dashed line across the whole height.
    pub fn vline(&mut self, x: u32, rgb: [u8; 3]) {
        for y in 0..self.height {
            if (y / 6) % 2 == 0 {
                self.put(x as i64, y as i64, rgb);
            }
        }
    }

    /// Draws the boundary of `mask > 0.5` (same size as `self`) in `rgb`, 2 px wide.
    pub fn outline(&mut self, mask: &Plane, rgb: [u8; 3]) {
        if (mask.width, mask.height) != (self.width, self.height) {
            return;
        }
        let (w, h) = (mask.width as i64, mask.height as i64);
        let inside = |x: i64, y: i64| {
            x >= 0 && y >= 0 && x < w && y < h && mask.data[(y * w + x) as usize] > 0.5
        };
        for y in 0..h {
            for x in 0..w {
                if inside(x, y)
                    && (!inside(x - 1, y)
                        || !inside(x + 1, y)
                        || !inside(x, y - 1)
                        || !inside(x, y + 1))
                {
                    self.put(x, y, rgb);
                    self.put(x + 1, y, rgb);
                    self.put(x, y + 1, rgb);
                }
            }
        }
    }

    /// PNG bytes (8-bit RGB). Filters are chosen per row and deflate runs at its best
    /// level: plots (flat colours, thin lines) come out about half the size of the default
    /// settings', and every image of the report is encoded once.
    pub fn to_png(&self) -> Result<Vec<u8>, ReportError> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_compression(png::Compression::Best);
            enc.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
            let mut wr = enc.write_header().map_err(|e| ReportError::Image {
                path: "<encoded PNG>".into(),
                what: e.to_string(),
            })?;
            wr.write_image_data(&self.data)
                .map_err(|e| ReportError::Image {
                    path: "<encoded PNG>".into(),
                    what: e.to_string(),
                })?;
        }
        Ok(out)
    }
}

impl Plane {
    /// The 2nd and 98th percentile of the finite values (a robust colour range), or `None`.
    pub fn robust_range(&self) -> Option<(f32, f32)> {
        let mut v: Vec<f32> = self
            .data
            .iter()
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f32::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let (lo, hi) = (q(ROBUST_RANGE_LO), q(ROBUST_RANGE_HI));
        Some(if hi > lo { (lo, hi) } else { (lo, lo + 1.0) })
    }

    /// Colour-mapped with the calibration maps' ramp over [lo, hi]; NaN drawn dark grey.
    pub fn colorize(&self, lo: f32, hi: f32) -> Rgb {
        let mut out = Rgb::new(self.width, self.height, NO_VALUE_RGB);
        let span = (hi - lo).max(f32::EPSILON);
        for (i, &v) in self.data.iter().enumerate() {
            if v.is_finite() {
                let rgb = parallax_calib::report::ramp_rgb(((v - lo) / span) as f64);
                out.data[3 * i..3 * i + 3].copy_from_slice(&rgb);
            }
        }
        out
    }
}

/// Colour of pixels without a value (no depth, no disparity).
pub const NO_VALUE_RGB: [u8; 3] = [40, 40, 40];
/// Robust colour range of depth and disparity maps: a few wild pixels (sky, occlusion edges)
/// must not flatten the rest into one colour.
pub const ROBUST_RANGE_LO: f64 = 0.02;
pub const ROBUST_RANGE_HI: f64 = 0.98;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_resize_and_outline() {
        let dir = std::env::temp_dir().join(format!("parallax-report-img-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut im = Rgb::new(8, 4, [10, 20, 30]);
        im.put(0, 0, [255, 0, 0]);
        let p = dir.join("a.png");
        std::fs::write(&p, im.to_png().unwrap()).unwrap();
        let back = load_rgb(&p).unwrap();
        assert_eq!(back, im);
        let small = back.fit_width(4);
        assert_eq!((small.width, small.height), (4, 2));
        // The top-left 2x2 block averages one red pixel with three of the fill.
        // R (255 + 3·10)/4, G (0 + 3·20)/4, B (0 + 3·30)/4.
        assert_eq!(&small.data[0..3], &[71, 15, 22]);
        let mask = Plane {
            width: 8,
            height: 4,
            data: (0..32)
                .map(|i| if (2..6).contains(&(i % 8)) { 1.0 } else { 0.0 })
                .collect(),
        };
        let mut o = Rgb::new(8, 4, [0, 0, 0]);
        o.outline(&mask, [0, 255, 0]);
        assert_eq!(
            &o.data[3 * 2..3 * 2 + 3],
            &[0, 255, 0],
            "left edge of the mask"
        );
        assert_eq!(&o.data[0..3], &[0, 0, 0], "outside stays");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn pfm_is_read_top_row_first_and_bad_headers_are_named() {
        let dir = std::env::temp_dir().join(format!("parallax-report-pfm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("d.pfm");
        let mut b = b"Pf\n2 2\n-1.0\n".to_vec();
        for v in [1.0f32, 2.0, 3.0, 4.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&p, &b).unwrap();
        let pl = load_pfm(&p).unwrap();
        assert_eq!(pl.data, vec![3.0, 4.0, 1.0, 2.0]);
        std::fs::write(&p, b"P6\n2 2\n").unwrap();
        let e = load_pfm(&p).unwrap_err().to_string();
        assert!(e.contains("d.pfm") && e.contains("Pf"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
