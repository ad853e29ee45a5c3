//! Pixel formats of the simulated backend beyond what the frame source draws: a camera the
//! rig file declares `BAYER_*8` delivers one channel of mosaic samples (the source's colour
//! image sampled through its colour filters, with the filters' responses), a `GREY16` one a
//! 16-bit image.

use std::time::Duration;

use parallax_core::capture::{CaptureBackend, TriggerSource};
use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::rig::Rig;
use parallax_core::{BayerPattern, CfaColour, Image};
use parallax_sim::rig::{FrameSource, RenderRequest, SimBackend};

const POLL: Duration = Duration::from_millis(500);
const W: u32 = 8;
const H: u32 = 6;
/// The flat colour the test source draws (R, G, B).
const FLAT: [u8; 3] = [200, 100, 40];

/// Draws a flat RGB colour (grey for GREY8); records which formats it was asked for.
struct Flat;

impl FrameSource for Flat {
    fn supports(&self, f: PixelFormat) -> bool {
        matches!(f, PixelFormat::Grey8 | PixelFormat::Rgb8)
    }
    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        let rgb = req.pixel_format == PixelFormat::Rgb8;
        Payload::U8(Image {
            width: req.width,
            height: req.height,
            channels: if rgb { 3 } else { 1 },
            data: if rgb {
                FLAT.repeat((req.width * req.height) as usize)
            } else {
                vec![FLAT[1]; (req.width * req.height) as usize]
            },
        })
    }
}

fn rig(formats: &[&str]) -> Rig {
    let mut t = String::from(
        "[rig]\nid = \"fmt\"\nsync_tolerance_us = 100.0\n\n[trigger]\nsource = \"software\"\nrate_hz = 30.0\n\n",
    );
    for (i, f) in formats.iter().enumerate() {
        t += &format!(
            "[[camera]]\nid = \"c{i}\"\nbackend = \"sim\"\nserial = \"SN{i}\"\nresolution = [{W}, {H}]\n\
             pixel_format = \"{f}\"\nfps = 30.0\nexposure_us = 1000.0\n\n"
        );
    }
    // No noise, vignetting or drops: the samples are the source's, through the sensor model.
    t += "[sim]\nseed = 1\n";
    Rig::parse(&t, "formats.toml").unwrap_or_else(|e| panic!("{e}"))
}

fn one_frame(rig: &Rig, camera: usize) -> parallax_core::Frame {
    let mut backend = SimBackend::with_source(rig, Box::new(Flat)).expect("backend");
    let mut cam = backend.open(&rig.cameras[camera]).expect("open");
    cam.start().expect("start");
    let mut trigger = backend.trigger();
    trigger.arm().expect("arm");
    trigger.fire().expect("fire");
    cam.next_frame(POLL).expect("frame")
}

#[test]
fn bayer_cameras_deliver_their_mosaic() {
    let names = ["BAYER_RGGB8", "BAYER_BGGR8", "BAYER_GRBG8", "BAYER_GBRG8"];
    let rig = rig(&names);
    for (i, pattern) in BayerPattern::ALL.into_iter().enumerate() {
        assert_eq!(rig.cameras[i].settings.pixel_format, pattern.format8());
        let f = one_frame(&rig, i);
        assert_eq!(f.pixel_format, pattern.format8(), "{}", names[i]);
        let Payload::U8(img) = &f.payload else {
            panic!("{}: payload {:?}", names[i], f.payload)
        };
        assert_eq!((img.width, img.height, img.channels), (W, H, 1));
        // Each site holds its own colour's sample, scaled by that filter's response: red
        // 200 · 0.55, green 100 · 1.0, blue 40 · 0.75.
        for y in 0..H {
            for x in 0..W {
                let want = match pattern.colour_at(x, y) {
                    CfaColour::Red => 110,
                    CfaColour::Green => 100,
                    CfaColour::Blue => 30,
                };
                assert_eq!(img.get(x, y, 0), want, "{} ({x},{y})", names[i]);
            }
        }
    }
}

#[test]
fn grey16_cameras_deliver_16_bit_frames() {
    let rig = rig(&["GREY16"]);
    let f = one_frame(&rig, 0);
    assert_eq!(f.pixel_format, PixelFormat::Grey16);
    let Payload::U16(img) = &f.payload else {
        panic!("payload {:?}", f.payload)
    };
    assert_eq!((img.width, img.height, img.channels), (W, H, 1));
    // 8-bit 100 spread over the 16-bit range.
    assert!(
        img.data.iter().all(|&v| v == 100 * 257),
        "{:?}",
        &img.data[..4]
    );
}
