//! Every recorder encoding round-trips through the writer, the reader and `session check`:
//! GREY8 (bytes as a camera delivers them), RGB8 and 16-bit frames come back bit-exact, and
//! a `.pxc` frame replaced by a decompression bomb is reported unreadable with the reason.

use std::path::PathBuf;

use parallax_capture::record::codec::read_header;
use parallax_capture::record::encode::{format_name, StoredImage};
use parallax_capture::record::{
    check_session, ImageEncoding, SessionOptions, SessionReader, SessionWriter,
};
use parallax_capture::{CloseReason, FrameTiming, Frameset, Member};
use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::{Frame, FrameFlags, Image, Rig, Rng};

const W: u32 = 40;
const H: u32 = 30;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-enc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Cameras c0..c4: every layout the recorder stores (8-bit grey, RGB, 16-bit depth, GREY16 as
/// little-endian bytes, a Bayer mosaic as bytes).
const CAMERA_FORMATS: [&str; 5] = ["GREY8", "RGB8", "DEPTH16_MM", "GREY16", "BAYER_RGGB8"];

fn rig() -> Rig {
    let mut t = String::from(
        "[rig]\nid = \"enc\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\nrate_hz = 10.0\n\n\
         [storage]\nroot = \"sessions\"\nmin_free_mb = 0\n\n",
    );
    for (i, f) in CAMERA_FORMATS.iter().enumerate() {
        t += &format!(
            "[[camera]]\nid = \"c{i}\"\nbackend = \"sim\"\nserial = \"E{i}\"\nresolution = [{W}, {H}]\n\
             pixel_format = \"{f}\"\nfps = 10.0\nexposure_us = 1000.0\n\n"
        );
    }
    Rig::parse(&t, "enc.toml").unwrap()
}

/// Smooth content with sensor-like noise, so the codecs have something to do.
fn smooth(n: usize, scale: f64, seed: u64) -> Vec<f64> {
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|i| scale * (0.5 + 0.4 * (i as f64 * 0.07).sin()) + rng.gauss(scale * 0.01))
        .collect()
}

fn frame(camera: &str, format: PixelFormat, payload: Payload, k: u64) -> Frame {
    Frame {
        camera_id: camera.into(),
        sequence: k,
        trigger_seq: Some(k),
        device_ns: k as i64,
        host_mono_ns: k as i64,
        realtime_ns: k as i64,
        exposure_us: 1000.0,
        gain_db: 0.0,
        flags: FrameFlags::TS_MID_EXPOSURE,
        pixel_format: format,
        width: W,
        height: H,
        payload,
    }
}

fn frameset(k: u64) -> Frameset<Frame> {
    let n = (W * H) as usize;
    let grey: Vec<u8> = smooth(n, 255.0, k)
        .iter()
        .map(|v| v.clamp(0.0, 255.0) as u8)
        .collect();
    let rgb: Vec<u8> = smooth(3 * n, 255.0, k + 100)
        .iter()
        .map(|v| v.clamp(0.0, 255.0) as u8)
        .collect();
    let deep: Vec<u16> = smooth(n, 4000.0, k + 200)
        .iter()
        .map(|v| v.max(0.0) as u16)
        .collect();
    let grey16: Vec<u8> = smooth(n, 4095.0, k + 300)
        .iter()
        .flat_map(|v| (v.max(0.0) as u16).to_le_bytes())
        .collect();
    // A mosaic: the colours' responses differ, so neighbouring samples jump every pixel.
    let bayer: Vec<u8> = smooth(n, 200.0, k + 400)
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let (x, y) = (i as u32 % W, i as u32 / W);
            let gain = [[0.55, 1.0], [1.0, 0.75]][(y & 1) as usize][(x & 1) as usize];
            (v * gain).clamp(0.0, 255.0) as u8
        })
        .collect();
    let frames = [
        frame("c0", PixelFormat::Grey8, Payload::Bytes(grey), k),
        frame(
            "c1",
            PixelFormat::Rgb8,
            Payload::U8(Image {
                width: W,
                height: H,
                channels: 3,
                data: rgb,
            }),
            k,
        ),
        frame(
            "c2",
            PixelFormat::Depth16Mm,
            Payload::U16(Image {
                width: W,
                height: H,
                channels: 1,
                data: deep,
            }),
            k,
        ),
        frame("c3", PixelFormat::Grey16, Payload::Bytes(grey16), k),
        frame("c4", PixelFormat::BayerRggb8, Payload::Bytes(bayer), k),
    ];
    Frameset {
        index: k,
        trigger_seq: Some(k),
        ref_ns: k as i64,
        members: frames
            .into_iter()
            .map(|f| {
                Some(Member {
                    time_ns: k as i64,
                    from_device_clock: false,
                    timing: FrameTiming {
                        sequence: k,
                        trigger_seq: Some(k),
                        device_ns: k as i64,
                        host_mono_ns: k as i64,
                        bad: false,
                        restarted: false,
                    },
                    item: f,
                })
            })
            .collect(),
        skew_ns: 0,
        closed_by: CloseReason::Complete,
    }
}

/// What a frame should read back as.
fn expected(f: &Frame) -> StoredImage {
    match &f.payload {
        Payload::Bytes(b) if f.pixel_format == PixelFormat::Grey16 => StoredImage::U16(Image {
            width: W,
            height: H,
            channels: 1,
            data: b
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect(),
        }),
        Payload::Bytes(b) => StoredImage::U8(Image {
            width: W,
            height: H,
            channels: 1,
            data: b.clone(),
        }),
        Payload::U8(i) => StoredImage::U8(i.clone()),
        Payload::U16(i) => StoredImage::U16(i.clone()),
        Payload::F32(_) => unreachable!("no float frames here"),
    }
}

#[test]
fn every_encoding_round_trips_through_writer_reader_and_check() {
    let root = tmp("all");
    let rig = rig();
    for encoding in ImageEncoding::ALL {
        let opts = SessionOptions {
            id: Some(encoding.name().into()),
            encoding,
            direct_io: false,
            ..Default::default()
        };
        let mut w = SessionWriter::create(&root, &rig, &opts).unwrap();
        let sets: Vec<_> = (0..3).map(frameset).collect();
        for s in &sets {
            w.write_frameset(s).unwrap();
        }
        let m = w.finish("test").unwrap();
        assert_eq!(m.encoding, encoding.name());
        let dir = root.join(encoding.name());
        let reader = SessionReader::open(&dir).unwrap();
        assert_eq!(
            reader.rows().len(),
            3 * CAMERA_FORMATS.len(),
            "{encoding:?}"
        );
        for row in reader.rows() {
            let set = &sets[row.frameset as usize];
            let f = set
                .members
                .iter()
                .flatten()
                .map(|m| &m.item)
                .find(|f| f.camera_id == row.camera)
                .unwrap();
            let got = reader.load(row).unwrap();
            assert!(
                got == expected(f),
                "{encoding:?}: {} does not read back bit-exact",
                row.file
            );
            let ext = row.file.rsplit('.').next().unwrap();
            let want_ext = match encoding {
                ImageEncoding::Png => "png",
                ImageEncoding::Raw => "raw",
                ImageEncoding::Rice | ImageEncoding::Lz4 => "pxc",
            };
            assert_eq!(ext, want_ext, "{encoding:?}: {}", row.file);
            // The row carries the format; a Bayer frame's container says it is a mosaic
            // (same-colour prediction), a GREY16 one holds 2-byte samples.
            assert_eq!(
                row.pixel_format,
                format_name(f.pixel_format),
                "{}",
                row.file
            );
            if ext == "pxc" {
                let bytes = std::fs::read(dir.join(&row.file)).unwrap();
                let h = read_header(&bytes).unwrap();
                let mosaic = f.pixel_format.bayer_pattern().is_some();
                assert_eq!(h.layout.mosaic, mosaic, "{encoding:?}: {}", row.file);
                if f.pixel_format == PixelFormat::Grey16 {
                    assert_eq!(h.sample_bytes, 2, "{encoding:?}: {}", row.file);
                }
            }
        }
        let report = check_session(&dir, false).unwrap();
        assert!(report.is_clean(), "{encoding:?}: {report:?}");
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// A `.pxc` frame swapped for a bomb (declaring 20000² pixels, or 12000² in a few bytes) is
/// listed unreadable by `session check`, with the reason, and nothing large is allocated.
#[test]
fn session_check_reports_pxc_bombs() {
    let root = tmp("bomb");
    let rig = rig();
    let opts = SessionOptions {
        id: Some("b".into()),
        encoding: ImageEncoding::Rice,
        direct_io: false,
        ..Default::default()
    };
    let mut w = SessionWriter::create(&root, &rig, &opts).unwrap();
    for k in 0..2 {
        w.write_frameset(&frameset(k)).unwrap();
    }
    w.finish("test").unwrap();
    let dir = root.join("b");
    let header = |codec: u8, side: u32| {
        let mut b = b"PXC1".to_vec();
        b.extend_from_slice(&[codec, 1, 1, 0]);
        b.extend_from_slice(&side.to_le_bytes());
        b.extend_from_slice(&side.to_le_bytes());
        b.extend_from_slice(&[0u8; 256]);
        b
    };
    std::fs::write(dir.join("cams/c0/00000000.pxc"), header(1, 20_000)).unwrap();
    std::fs::write(dir.join("cams/c0/00000001.pxc"), header(2, 12_000)).unwrap();
    let report = check_session(&dir, false).unwrap();
    let why = |f: &str| {
        report
            .rows_unreadable
            .iter()
            .find(|(file, _)| file.ends_with(f))
            .map(|(_, w)| w.clone())
            .unwrap_or_else(|| panic!("{f} not reported: {report:?}"))
    };
    let a = why("c0/00000000.pxc");
    assert!(a.contains("pixel budget"), "{a}");
    let b = why("c0/00000001.pxc");
    assert!(b.contains("cannot hold") && b.contains("bomb"), "{b}");
    assert_eq!(report.rows_unreadable.len(), 2, "{report:?}");
    let _ = std::fs::remove_dir_all(&root);
}
