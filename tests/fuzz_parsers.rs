//! Property tests over every parser a user can feed (issue 13): rig TOML, observations JSON,
//! transforms.json, Record3D / Stray / .r3d, image headers and the HTTP API's Host/Origin rule
//! and bodies. Inputs are valid files with random edits (numbers replaced by extreme values,
//! bytes flipped, truncation) and plain random bytes. The properties: nothing panics, and
//! whatever is accepted satisfies the invariants the rest of the program relies on.
//!
//! Each property runs a few hundred cases at most ([`CASES`]) with a fixed seed-free but
//! bounded budget, so the file runs in the normal `cargo test`.

use std::path::Path;

use proptest::prelude::*;

/// Cases per property: enough to hit every edit kind on every field many times, few enough to
/// keep the file at a few seconds in a debug build.
const CASES: u32 = 256;
/// Cases for properties that write files and run a whole ingest or decoder per case.
const FILE_CASES: u32 = 64;

/// Numbers a hostile or careless file holds.
fn extreme() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("1e300".to_string()),
        Just("-1e300".to_string()),
        Just("1e-300".to_string()),
        Just("0".to_string()),
        Just("-1".to_string()),
        Just("4294967295".to_string()),
        Just("18446744073709551615".to_string()),
        any::<f64>().prop_map(|v| format!("{v:e}")),
        any::<i64>().prop_map(|v| v.to_string()),
    ]
}

/// Byte offsets of the numbers in `text` (runs of digits, '.', 'e', '-', '+').
fn number_spans(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() && (i == 0 || !b[i - 1].is_ascii_alphanumeric()) {
            let s = if i > 0 && b[i - 1] == b'-' { i - 1 } else { i };
            let mut e = i;
            while e < b.len()
                && (b[e].is_ascii_digit() || matches!(b[e], b'.' | b'e' | b'-' | b'+'))
            {
                e += 1;
            }
            out.push((s, e));
            i = e;
        } else {
            i += 1;
        }
    }
    out
}

/// `text` with the `k`-th number (mod the count) replaced by `v`.
fn replace_number(text: &str, k: usize, v: &str) -> String {
    let spans = number_spans(text);
    if spans.is_empty() {
        return text.to_string();
    }
    let (s, e) = spans[k % spans.len()];
    format!("{}{v}{}", &text[..s], &text[e..])
}

/// `bytes` with random edits: flips, truncation.
fn mangle(bytes: &[u8], flips: &[(usize, u8)], cut: Option<usize>) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for &(i, v) in flips {
        if !b.is_empty() {
            let n = b.len();
            b[i % n] ^= v;
        }
    }
    if let Some(c) = cut {
        let n = b.len().max(1);
        b.truncate(c % n);
    }
    b
}

fn tmp(name: &str) -> std::path::PathBuf {
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let d = std::env::temp_dir().join(format!("parallax-fuzz-{}-{name}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const RIG: &str = r#"[rig]
id = "f"
sync_tolerance_us = 100.0

[trigger]
source = "software"
rate_hz = 10.0

[[camera]]
id = "a"
backend = "sim"
serial = "S-A"
resolution = [640, 480]
pixel_format = "GREY8"
fps = 30.0
exposure_us = 1000.0
gain_db = 3.0
lens = { model = "LENSMODEL_PINHOLE", intrinsics = [500.0, 500.0, 319.5, 239.5] }

[[camera]]
id = "b"
backend = "sim"
serial = "S-B"
resolution = [640, 480]
pixel_format = "GREY8"
fps = 30.0
exposure_us = 1000.0
cam_from_rig = { rotation_deg = [0.0, 1.0, 0.0], translation_mm = [-120.0, 0.0, 0.0] }

[storage]
min_free_mb = 100

[sim]
seed = 1
drop_rate = 0.01
"#;

const OBSERVATIONS: &str = r#"{"format": "calib-bench-dataset", "format_version": 1, "name": "f",
 "cameras": [{"id": 0, "image_width": 640, "image_height": 480, "focal_estimate_px": 500.0}],
 "board": {"type": "chessboard", "rows": 3, "cols": 4, "spacing_m": 0.03},
 "observations": [{"camera": 0, "frame": 0, "corners": [[1.5, 2.5], null, [3.0, 4.0], [5.0, 6.0],
   [1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0], [5.0, 5.0], [6.0, 6.0], [7.0, 7.0], [8.0, 8.0]]}]}"#;

const TRANSFORMS: &str = r#"{"fl_x": 100.0, "fl_y": 101.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48,
 "camera_model": "OPENCV", "k1": 0.1, "k2": -0.01, "p1": 0.001, "p2": 0.0,
 "parallax_scene_box": {"min": [-1.0, -1.0, -1.0], "max": [1.0, 1.0, 1.0]},
 "frames": [{"file_path": "a.png", "transform_matrix": [[1,0,0,0.5],[0,0.6,-0.8,0.2],[0,0.8,0.6,3],[0,0,0,1]]},
            {"file_path": "b.png", "transform_matrix": [[0,-1,0,1],[1,0,0,2],[0,0,1,3],[0,0,0,1]], "fl_x": 90.0}]}"#;

proptest! {
    #![proptest_config(ProptestConfig { cases: CASES, ..ProptestConfig::default() })]

    /// Rig TOML: no panic; an accepted rig has only finite, physical numbers.
    #[test]
    fn rig_toml_edits(k in 0usize..200, v in extreme(), flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..3)) {
        let text = replace_number(RIG, k, &v);
        let bytes = mangle(text.as_bytes(), &flips, None);
        let text = String::from_utf8_lossy(&bytes);
        if let Ok(rig) = parallax_core::Rig::parse(&text, "fuzz.toml") {
            use parallax_core::rig::{MAX_SENSOR_PIXELS, RATE_RANGE_HZ};
            if let Some(r) = rig.trigger.rate_hz {
                prop_assert!(r.is_finite() && r >= RATE_RANGE_HZ.0 && r <= RATE_RANGE_HZ.1);
            }
            let mut serials = std::collections::HashSet::new();
            for c in &rig.cameras {
                let s = &c.settings;
                prop_assert!(s.fps.is_finite() && s.exposure_us.is_finite() && s.gain_db.is_finite());
                prop_assert!(u64::from(s.width) * u64::from(s.height) <= MAX_SENSOR_PIXELS);
                if let Some(rt) = &c.cam_from_rig {
                    prop_assert!(rt.r.iter().chain(rt.t.iter()).all(|x| x.is_finite()), "{rt:?}");
                }
                prop_assert!(serials.insert(format!("{:?}{:?}", c.backend, c.device)), "duplicate device");
            }
        }
    }

    /// Rig TOML from random bytes: an error, never a panic.
    #[test]
    fn rig_toml_random_bytes(b in prop::collection::vec(any::<u8>(), 0..512)) {
        let _ = parallax_core::Rig::parse(&String::from_utf8_lossy(&b), "fuzz.toml");
    }

    /// Observations JSON: no panic on edits.
    #[test]
    fn observations_json_edits(k in 0usize..100, v in extreme(), flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..3), cut in prop::option::of(any::<usize>())) {
        let text = replace_number(OBSERVATIONS, k, &v);
        let bytes = mangle(text.as_bytes(), &flips, cut);
        let _ = parallax_calib::dataset::Dataset::from_json_str(&String::from_utf8_lossy(&bytes), "fuzz.json");
    }

    /// transforms.json: an accepted file has finite, orthonormal poses and positive focals.
    #[test]
    fn transforms_json_edits(k in 0usize..100, v in extreme(), flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..2)) {
        let text = replace_number(TRANSFORMS, k, &v);
        let bytes = mangle(text.as_bytes(), &flips, None);
        let text = String::from_utf8_lossy(&bytes);
        if let Ok(tj) = parallax_recon::dataset::parse_transforms(&text, Path::new("fuzz.json")) {
            for f in &tj.frames {
                prop_assert!(parallax_recon::dataset::check_transform_matrix(&f.transform_matrix).is_ok());
                for fl in [f.intrinsics.fl_x, tj.intrinsics.fl_x].into_iter().flatten() {
                    prop_assert!(fl.is_finite() && fl > 0.0);
                }
            }
            if let Some(b) = tj.parallax_scene_box {
                prop_assert!(b.check().is_ok());
            }
        }
    }

    /// The daemon's Host/Origin rule: random header values never panic, and only the bound
    /// address (or an allowed name) passes.
    #[test]
    fn host_and_origin_rule(host in prop::collection::vec(any::<u8>(), 0..40), port in any::<u16>()) {
        let g = parallax::daemon::HostGuard {
            bound: "127.0.0.1:7878".parse().unwrap(),
            allow_hosts: vec!["rig.example".into()],
        };
        let h = String::from_utf8_lossy(&host).to_string();
        let allowed = |v: &str| {
            let rest = v.split_once("://").map_or(v, |(_, r)| r).trim();
            let name = rest.rsplit_once(':').map_or(rest, |(n, _)| n);
            let name = name.trim().trim_start_matches('[').trim_end_matches(']').to_ascii_lowercase();
            ["127.0.0.1", "localhost", "rig.example"].contains(&name.as_str())
        };
        if g.host_ok(&h) {
            prop_assert!(allowed(&h), "Host {:?} passed", h);
        }
        for o in [format!("http://{h}:{port}"), format!("https://{h}"), format!("http://attacker{h}.example:{port}")] {
            if g.origin_ok(&o) {
                prop_assert!(allowed(&o), "Origin {:?} passed", o);
                if !o.contains("rig.example") {
                    prop_assert!(o.ends_with(":7878"), "Origin {:?} passed on another port", o);
                }
            }
        }
    }

    /// HTTP API bodies: `/record/start` JSON either parses or errors; never panics.
    #[test]
    fn record_start_bodies(b in prop::collection::vec(any::<u8>(), 0..200), k in 0usize..10, v in extreme()) {
        let _ = serde_json::from_slice::<parallax::record::SessionOptions>(&b);
        let text = replace_number(r#"{"id": "s1", "kind": "calibration", "encoding": "raw", "direct_io": true, "n": 1}"#, k, &v);
        let _ = serde_json::from_str::<parallax::record::SessionOptions>(&text);
    }
}

/// A valid 8-bit grey PNG of `w` × `h`.
fn png_bytes(w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().unwrap();
    wr.write_image_data(&vec![7u8; (w * h) as usize]).unwrap();
    drop(wr);
    out
}

/// PNG `bytes` with the IHDR width and height replaced (CRC fixed so the decoder reads on).
fn png_with_size(bytes: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut b = bytes.to_vec();
    // Signature (8) + length (4) + "IHDR" (4): width at 16, height at 20, CRC at 29.
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = {
        let mut c = flate2::Crc::new();
        c.update(&b[12..29]);
        c.sum()
    };
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    b
}

proptest! {
    #![proptest_config(ProptestConfig { cases: FILE_CASES, ..ProptestConfig::default() })]

    /// Image headers: every decoder a user reaches refuses a declared size over the budget
    /// from the header, and never panics on edited or truncated files.
    #[test]
    fn image_headers(w in 1u32..100_000, h in 1u32..100_000, flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..3), cut in prop::option::of(any::<usize>())) {
        let d = tmp("img");
        let base = png_with_size(&png_bytes(8, 8), w, h);
        let over = u64::from(w) * u64::from(h) > parallax_core::limits::DEFAULT_PIXEL_BUDGET;
        let p = d.join("x.png");
        std::fs::write(&p, &base).unwrap();
        let calib = parallax_calib::detect::imageio::load_gray(&p);
        let recon = parallax_recon::io::read_png(&p);
        if over {
            prop_assert!(calib.as_ref().err().is_some_and(|e| e.to_string().contains("pixel budget")));
            prop_assert!(recon.as_ref().err().is_some_and(|e| e.to_string().contains("pixel budget")));
        }
        let bytes = mangle(&base, &flips, cut);
        std::fs::write(&p, &bytes).unwrap();
        let _ = parallax_calib::detect::imageio::load_gray(&p);
        let _ = parallax_recon::io::read_png(&p);
        for ext in ["jpg", "tif"] {
            let q = d.join(format!("x.{ext}"));
            std::fs::write(&q, &bytes).unwrap();
            let _ = parallax_calib::detect::imageio::load_gray(&q);
        }
        let _ = parallax::record::encode::decode_file(&bytes, "png", parallax_core::PixelFormat::Grey8, w, h);
        let _ = std::fs::remove_dir_all(&d);
    }

    /// `.pxc` recording frames (Rice, LZ4, stored; 8/16-bit; grey, RGB, mosaic): a declared
    /// size over the budget is refused from the header by every reader; edited or truncated
    /// files never panic, and whatever decodes is no larger than the codec's bound on its
    /// file (so a bomb cannot allocate beyond it).
    #[test]
    fn pxc_frames(codec in 0u8..3, deep in any::<bool>(), layout in 0usize..3, w in 1u32..100_000, h in 1u32..100_000, flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..4), cut in prop::option::of(any::<usize>())) {
        use parallax::record::codec::{self, Codec, Layout, Samples};
        let codec = [Codec::Stored, Codec::Rice, Codec::Lz4][codec as usize];
        let layout = [Layout::MONO, Layout::interleaved(3), Layout::MOSAIC][layout];
        let (iw, ih) = (24u32, 10u32);
        let n = (iw * ih) as usize * layout.channels as usize;
        let mut bytes = Vec::new();
        if deep {
            let s: Vec<u16> = (0..n).map(|i| (i * 37 % 4096) as u16).collect();
            codec::encode(codec, iw, ih, layout, Samples::U16(&s), &mut bytes).unwrap();
        } else {
            let s: Vec<u8> = (0..n).map(|i| (i * 7 % 251) as u8).collect();
            codec::encode(codec, iw, ih, layout, Samples::U8(&s), &mut bytes).unwrap();
        }
        let d = tmp("pxc");
        let p = d.join("x.pxc");
        // The same file declaring w x h.
        let mut big = bytes.clone();
        big[8..12].copy_from_slice(&w.to_le_bytes());
        big[12..16].copy_from_slice(&h.to_le_bytes());
        std::fs::write(&p, &big).unwrap();
        let calib = parallax_calib::detect::imageio::load(&parallax_calib::detect::imageio::ImageSource::File(p.clone()));
        let rec = parallax::record::encode::decode_file(&big, "pxc", parallax_core::PixelFormat::Grey8, w, h);
        if u64::from(w) * u64::from(h) > parallax_core::limits::DEFAULT_PIXEL_BUDGET {
            prop_assert!(calib.as_ref().err().is_some_and(|e| e.to_string().contains("pixel budget") && e.to_string().contains("x.pxc")), "{:?}", calib.err());
            prop_assert!(rec.as_ref().err().is_some_and(|e| e.contains("pixel budget")), "{:?}", rec.err());
        }
        for f in [&bytes, &big] {
            let m = mangle(f, &flips, cut);
            if let Ok(img) = codec::decode(&m) {
                let out_bytes = match &img {
                    codec::Decoded::U8(i) => i.data.len(),
                    codec::Decoded::U16(i) => 2 * i.data.len(),
                } as u64;
                let file = m.len() as u64;
                prop_assert!(out_bytes <= file.saturating_mul(codec::LZ4_MAX_EXPANSION), "{} bytes from a {}-byte file", out_bytes, file);
            }
            std::fs::write(&p, &m).unwrap();
            let _ = parallax_calib::detect::imageio::load(&parallax_calib::detect::imageio::ImageSource::File(p.clone()));
            // As a recording's frame, it decodes only to the image its row declares (issue 16:
            // the header is checked against the row first), whatever the edits made of it.
            for fmt in [parallax_core::PixelFormat::Grey8, parallax_core::PixelFormat::Grey16, parallax_core::PixelFormat::Rgb8, parallax_core::PixelFormat::BayerRggb8] {
                let (sb, want) = parallax::record::encode::pxc_layout(fmt).unwrap();
                match parallax::record::encode::decode_file(&m, "pxc", fmt, iw, ih) {
                    Ok(parallax::record::encode::StoredImage::U8(i)) => prop_assert!(sb == 1 && (i.width, i.height, i.channels) == (iw, ih, u32::from(want.channels)), "{fmt:?}: {}x{}x{}", i.width, i.height, i.channels),
                    Ok(parallax::record::encode::StoredImage::U16(i)) => prop_assert!(sb == 2 && (i.width, i.height, i.channels) == (iw, ih, 1), "{fmt:?}: {}x{}x{}", i.width, i.height, i.channels),
                    Ok(other) => prop_assert!(false, "{fmt:?}: {other:?}"),
                    Err(_) => {}
                }
            }
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    /// Stray CSVs: edits give an error naming the file, or an ingest whose poses and
    /// intrinsics are all finite.
    #[test]
    fn stray_csv_edits(which in 0usize..2, k in 0usize..400, v in extreme()) {
        let cap = parallax_sim::phone_export::PhoneCapture::synthetic(&Default::default());
        let d = tmp("stray");
        let input = d.join("in");
        parallax_sim::phone_export::write_stray(&cap, &input).unwrap();
        let file = ["odometry.csv", "camera_matrix.csv"][which];
        let p = input.join(file);
        let text = std::fs::read_to_string(&p).unwrap();
        std::fs::write(&p, replace_number(&text, k, &v)).unwrap();
        let out = d.join("out");
        if parallax::ingest::ingest(parallax::ingest::Format::Stray, &input, &out).is_ok() {
            let poses = std::fs::read_to_string(out.join("poses.csv")).unwrap();
            for field in poses.lines().skip(1).flat_map(|l| l.split(',')) {
                prop_assert!(field.parse::<f64>().is_ok_and(f64::is_finite), "poses.csv field {:?}", field);
            }
            let intr = std::fs::read_to_string(out.join("intrinsics.json")).unwrap();
            prop_assert!(!intr.contains("null") && !intr.contains("NaN"), "{}", intr);
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    /// Record3D metadata and .r3d archives: edits and random bytes never panic.
    #[test]
    fn r3d_edits(flips in prop::collection::vec((any::<usize>(), any::<u8>()), 1..4), cut in prop::option::of(any::<usize>())) {
        let cap = parallax_sim::phone_export::PhoneCapture::synthetic(&Default::default());
        let d = tmp("r3d");
        let r3d = d.join("c.r3d");
        parallax_sim::phone_export::write_r3d(&cap, &r3d).unwrap();
        let b = std::fs::read(&r3d).unwrap();
        std::fs::write(&r3d, mangle(&b, &flips, cut)).unwrap();
        let _ = parallax::ingest::ingest(parallax::ingest::Format::R3d, &r3d, &d.join("out"));
        let dir = d.join("export");
        parallax_sim::phone_export::write_record3d_export(&cap, &dir).unwrap();
        let meta = dir.join("metadata.json");
        let m = std::fs::read(&meta).unwrap();
        std::fs::write(&meta, mangle(&m, &flips, cut)).unwrap();
        let _ = parallax::ingest::ingest(parallax::ingest::Format::Record3d, &dir, &d.join("out2"));
        let _ = std::fs::remove_dir_all(&d);
    }
}
