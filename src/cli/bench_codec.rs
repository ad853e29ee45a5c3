//! The codec table of `parallax bench capture` (phase 5): every lossless candidate on the
//! simulator's images and on real ones, per pixel format — compression ratio, and encode and
//! decode MB/s of raw pixels per core, measured single-threaded on the thread's own CPU time
//! (the machine is shared: wall time would count other jobs' turns), with the wall-clock
//! figure and the load average beside it. Every encoding is decoded and compared with the
//! original before it is timed: a lossy or broken candidate fails the bench.
//!
//! Images: the simulator's calibration board (GREY8, blur + shot and read noise as the sim
//! backend adds them) and its room (linear RGB rendered once, then quantised to GREY8, to
//! 12-bit GREY16, and mosaiced to an RGGB Bayer pattern at 8 and 12 bits, each with the same
//! sensor noise); the real 8-bit TIFFs of Bouguet's calibration example (uncompressed camera
//! frames), OpenCV's stereo JPEGs (decoded: JPEG has smoothed their noise, so they flatter
//! every codec) and TUM VI's 16-bit frames. No real Bayer frames are in `../shared`.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use parallax_calib::detect::imageio::{self, ImageSource};
use parallax_calib::lens::{Lens, LensModelKind};
use parallax_capture::record::codec::{self, Codec, Layout, Samples};
use parallax_core::{ImageF32, Rt};
use parallax_sim::render::{imaging::gaussian_blur, Imaging, RayMap, Scene};
use parallax_sim::session::scene::{rig_pose, SceneCamera};
use parallax_sim::session::{SimSession, SimSessionOptions};

/// Full scale of the 12-bit sensor the GREY16 and 16-bit Bayer images imitate (machine-vision
/// Mono12 / BayerRG12, stored unpacked in 16 bits).
const TWELVE_BIT_MAX: f32 = 4095.0;

/// Sample storage of a test image.
#[derive(Clone, Debug)]
pub enum Pixels {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

/// One image of the table.
#[derive(Clone, Debug)]
pub struct TestImage {
    pub width: u32,
    pub height: u32,
    pub layout: Layout,
    pub pixels: Pixels,
}

impl TestImage {
    fn raw_bytes(&self) -> usize {
        match &self.pixels {
            Pixels::U8(v) => v.len(),
            Pixels::U16(v) => 2 * v.len(),
        }
    }
    fn samples(&self) -> Samples<'_> {
        match &self.pixels {
            Pixels::U8(v) => Samples::U8(v),
            Pixels::U16(v) => Samples::U16(v),
        }
    }
}

/// A row of the table: what the images are and the images.
pub struct ImageSet {
    pub source: &'static str,
    pub format: &'static str,
    pub images: Vec<TestImage>,
}

/// The simulator's board, `poses` views at `width × height`, GREY8 as the sim backend records
/// it (the session's default imaging: blur, shot and read noise, vignetting).
pub fn sim_board(width: u32, height: u32, poses: usize) -> anyhow::Result<Vec<TestImage>> {
    let f = 0.9 * width as f64;
    let lens = Lens::new(
        LensModelKind::Pinhole,
        vec![
            f,
            f,
            0.5 * (width as f64 - 1.0),
            0.5 * (height as f64 - 1.0),
        ],
    )?;
    let session = SimSession::new(SimSessionOptions::mono(lens, width, height))?;
    let rays = session.ray_map(0);
    let n = session.poses.len().max(1);
    Ok((0..poses)
        .map(|i| {
            let img = session.render(0, (i * n / poses.max(1)) % n, &rays);
            TestImage {
                width,
                height,
                layout: Layout::MONO,
                pixels: Pixels::U8(img.data),
            }
        })
        .collect())
}

/// The simulator's room seen from the scene path's first pose: linear RGB, blurred as the
/// session imaging blurs.
fn sim_room_rgb(width: u32, height: u32) -> ImageF32 {
    let f = 0.8 * width as f64;
    let cam = SceneCamera {
        id: "cam0".into(),
        opencv: [
            f,
            f,
            0.5 * (width as f64 - 1.0),
            0.5 * (height as f64 - 1.0),
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        cam_from_rig: Rt::IDENTITY,
        width,
        height,
    };
    let rays = RayMap::new(&cam.lens(), width, height, true);
    let world_from_cam = rig_pose(std::slice::from_ref(&cam), 0, 1, 0.0);
    let mut rgb = Scene::room(1, false).render(&rays, &world_from_cam, 1).rgb;
    // The room is lit to ~0.5 of full scale at best; expose it to use the sensor's range.
    let peak = rgb.data.iter().copied().fold(0.0f32, f32::max).max(1e-6);
    rgb.data
        .iter_mut()
        .for_each(|v| *v = (*v / peak * 0.9).min(1.0));
    gaussian_blur(&mut rgb, Imaging::default().blur_sigma_px);
    rgb
}

/// Quantises linear intensities in [0, 1] with the default sensor noise to `max`.
fn quantise(mut img: ImageF32, stream: u64, max: f32) -> Vec<f32> {
    Imaging::default().add_noise(&mut img, 1, stream);
    img.data
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * max).round())
        .collect()
}

/// The room as GREY8, 12-bit GREY16, and RGGB Bayer at 8 and 12 bits.
pub fn sim_room_sets(width: u32, height: u32) -> Vec<ImageSet> {
    let rgb = sim_room_rgb(width, height);
    let n = (width * height) as usize;
    let mut grey = ImageF32::new(width, height, 1);
    let mut bayer = ImageF32::new(width, height, 1);
    for i in 0..n {
        let px = &rgb.data[3 * i..3 * i + 3];
        grey.data[i] = (px[0] + px[1] + px[2]) / 3.0;
        let (x, y) = (i % width as usize, i / width as usize);
        // RGGB: R at (even, even), B at (odd, odd), G elsewhere.
        let c = match (y % 2, x % 2) {
            (0, 0) => 0,
            (1, 1) => 2,
            _ => 1,
        };
        bayer.data[i] = px[c];
    }
    let img = |layout, pixels| TestImage {
        width,
        height,
        layout,
        pixels,
    };
    let u8s = |v: Vec<f32>| Pixels::U8(v.into_iter().map(|v| v as u8).collect());
    let u16s = |v: Vec<f32>| Pixels::U16(v.into_iter().map(|v| v as u16).collect());
    vec![
        ImageSet {
            source: "sim room",
            format: "GREY8",
            images: vec![img(Layout::MONO, u8s(quantise(grey.clone(), 1, 255.0)))],
        },
        ImageSet {
            source: "sim room",
            format: "GREY16 (12-bit)",
            images: vec![img(Layout::MONO, u16s(quantise(grey, 2, TWELVE_BIT_MAX)))],
        },
        ImageSet {
            source: "sim room",
            format: "BAYER_RGGB8",
            images: vec![img(Layout::MOSAIC, u8s(quantise(bayer.clone(), 3, 255.0)))],
        },
        ImageSet {
            source: "sim room",
            format: "BAYER_RGGB16 (12-bit)",
            images: vec![img(
                Layout::MOSAIC,
                u16s(quantise(bayer, 4, TWELVE_BIT_MAX)),
            )],
        },
    ]
}

/// `../shared/bench/real/images` from the workspace root, or `dir` when given.
pub fn real_images_dir(dir: Option<&Path>) -> Option<PathBuf> {
    if let Some(d) = dir {
        return Some(d.to_path_buf());
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join("shared/bench/real/images"))
        .find(|p| p.is_dir())
}

/// The image files of `dir` with extension `ext`, sorted.
fn files(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().and_then(|e| e.to_str()) == Some(ext))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn load_real(paths: &[PathBuf]) -> anyhow::Result<Vec<TestImage>> {
    paths
        .iter()
        .map(|p| {
            let d = imageio::load(&ImageSource::File(p.clone()))?;
            anyhow::ensure!(d.channels == 1, "{}: want a grey image", p.display());
            Ok(TestImage {
                width: d.width,
                height: d.height,
                layout: Layout::MONO,
                pixels: if d.max <= 255 {
                    Pixels::U8(d.samples.iter().map(|&v| v as u8).collect())
                } else {
                    Pixels::U16(d.samples)
                },
            })
        })
        .collect()
}

/// The real image sets found under `root` (Bouguet TIFFs, OpenCV JPEGs, TUM VI 16-bit PNGs).
pub fn real_sets(root: &Path) -> anyhow::Result<Vec<ImageSet>> {
    let mut out = Vec::new();
    for (sub, ext, source, format) in [
        ("bouguet_calib_example", "tif", "real Bouguet TIFF", "GREY8"),
        (
            "opencv_stereo",
            "jpg",
            "real OpenCV JPEG (decoded)",
            "GREY8",
        ),
        ("tumvi_aprilgrid", "png", "real TUM VI", "GREY16"),
    ] {
        let paths = files(&root.join(sub), ext);
        if paths.is_empty() {
            continue;
        }
        let images = load_real(&paths)?;
        out.push(ImageSet {
            source,
            format,
            images,
        });
    }
    Ok(out)
}

/// `width × height` GREY8 frames tiled from the real 8-bit images (for the throttled-disk
/// phase on real content): each frame tiles one image, mirrored at the seams so no edge is
/// invented.
pub fn tile_real_grey8(root: &Path, width: u32, height: u32) -> anyhow::Result<Vec<Vec<u8>>> {
    let sets = real_sets(root)?;
    let set = sets
        .iter()
        .find(|s| s.format == "GREY8")
        .context("no real 8-bit images")?;
    Ok(set
        .images
        .iter()
        .filter_map(|img| {
            let Pixels::U8(src) = &img.pixels else {
                return None;
            };
            let (sw, sh) = (img.width as usize, img.height as usize);
            let mirror = |v: usize, n: usize| {
                let p = v % (2 * n);
                if p < n {
                    p
                } else {
                    2 * n - 1 - p
                }
            };
            Some(
                (0..(width * height) as usize)
                    .map(|i| {
                        let (x, y) = (i % width as usize, i / width as usize);
                        src[mirror(y, sh) * sw + mirror(x, sw)]
                    })
                    .collect(),
            )
        })
        .collect())
}

/// A lossless candidate of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Candidate {
    /// The recorder's PNG (`png` crate, `Compression::Fast`).
    PngFast,
    /// zlib level 1 of the raw bytes (flate2 / miniz_oxide): deflate without PNG's filters.
    Deflate1,
    /// `.pxc` LZ4.
    Lz4,
    /// `.pxc` Rice, neighbours in the image as the layout says (mosaic: same colour).
    Rice,
    /// `.pxc` Rice ignoring the mosaic (plain left/up neighbours): what the mosaic predictor
    /// buys on Bayer frames.
    RicePlain,
}

impl Candidate {
    pub const ALL: [Candidate; 5] = [
        Candidate::PngFast,
        Candidate::Deflate1,
        Candidate::Lz4,
        Candidate::Rice,
        Candidate::RicePlain,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Candidate::PngFast => "png-fast",
            Candidate::Deflate1 => "deflate-1",
            Candidate::Lz4 => "lz4",
            Candidate::Rice => "rice",
            Candidate::RicePlain => "rice-plain",
        }
    }
}

fn le_bytes(img: &TestImage) -> Vec<u8> {
    match &img.pixels {
        Pixels::U8(v) => v.clone(),
        Pixels::U16(v) => v.iter().flat_map(|s| s.to_le_bytes()).collect(),
    }
}

fn encode(c: Candidate, img: &TestImage) -> anyhow::Result<Vec<u8>> {
    let pxc = |codec, layout| -> anyhow::Result<Vec<u8>> {
        let mut out = Vec::new();
        codec::encode(
            codec,
            img.width,
            img.height,
            layout,
            img.samples(),
            &mut out,
        )?;
        Ok(out)
    };
    Ok(match c {
        Candidate::Rice => pxc(Codec::Rice, img.layout)?,
        Candidate::RicePlain => pxc(Codec::Rice, Layout::interleaved(img.layout.channels))?,
        Candidate::Lz4 => pxc(Codec::Lz4, img.layout)?,
        Candidate::Deflate1 => {
            let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::new(1));
            e.write_all(&le_bytes(img))?;
            e.finish()?
        }
        Candidate::PngFast => {
            let mut out = Vec::new();
            let mut enc = png::Encoder::new(&mut out, img.width, img.height);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_compression(png::Compression::Fast);
            let be: Vec<u8>;
            let data: &[u8] = match &img.pixels {
                Pixels::U8(v) => {
                    enc.set_depth(png::BitDepth::Eight);
                    v
                }
                Pixels::U16(v) => {
                    enc.set_depth(png::BitDepth::Sixteen);
                    be = v.iter().flat_map(|s| s.to_be_bytes()).collect();
                    &be
                }
            };
            let mut w = enc.write_header()?;
            w.write_image_data(data)?;
            w.finish()?;
            out
        }
    })
}

/// Decodes to little-endian sample bytes (for comparison with the original).
fn decode(c: Candidate, bytes: &[u8], img: &TestImage) -> anyhow::Result<Vec<u8>> {
    Ok(match c {
        Candidate::Rice | Candidate::RicePlain | Candidate::Lz4 => match codec::decode(bytes)? {
            codec::Decoded::U8(i) => i.data,
            codec::Decoded::U16(i) => i.data.iter().flat_map(|s| s.to_le_bytes()).collect(),
        },
        Candidate::Deflate1 => {
            let mut out = Vec::with_capacity(img.raw_bytes());
            flate2::read::ZlibDecoder::new(bytes).read_to_end(&mut out)?;
            out
        }
        Candidate::PngFast => {
            let mut r = png::Decoder::new(bytes).read_info()?;
            let mut buf = vec![0; r.output_buffer_size()];
            let info = r.next_frame(&mut buf)?;
            buf.truncate(info.buffer_size());
            if info.bit_depth == png::BitDepth::Sixteen {
                buf.chunks_exact(2).flat_map(|c| [c[1], c[0]]).collect()
            } else {
                buf
            }
        }
    })
}

/// CPU time of the calling thread, seconds.
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid out-pointer; CLOCK_THREAD_CPUTIME_ID exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// `/proc/loadavg`'s 1-minute figure.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// One measured cell of the table.
pub struct Cell {
    pub ratio: f64,
    /// Raw MB per CPU second of the encoding thread (median over repeats).
    pub enc_mb_cpu_s: f64,
    pub dec_mb_cpu_s: f64,
    /// Raw MB per wall second (median).
    pub enc_mb_wall_s: f64,
    pub dec_mb_wall_s: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Encodes and decodes every image of `set` with `c`, `repeats` times; fails when a decode
/// differs from the original.
pub fn measure(c: Candidate, set: &ImageSet, repeats: usize) -> anyhow::Result<Cell> {
    let raw: usize = set.images.iter().map(TestImage::raw_bytes).sum();
    let encoded: Vec<Vec<u8>> = set
        .images
        .iter()
        .map(|img| encode(c, img))
        .collect::<anyhow::Result<_>>()?;
    for (img, e) in set.images.iter().zip(&encoded) {
        let back = decode(c, e, img)?;
        anyhow::ensure!(
            back == le_bytes(img),
            "{} on {} {}: decoded image differs from the original",
            c.name(),
            set.source,
            set.format
        );
    }
    let packed: usize = encoded.iter().map(Vec::len).sum();
    let (mut ec, mut ew, mut dc, mut dw) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mb = raw as f64 / 1e6;
    for _ in 0..repeats.max(1) {
        let (c0, t0) = (thread_cpu_s(), Instant::now());
        for img in &set.images {
            std::hint::black_box(encode(c, img)?);
        }
        ec.push(mb / (thread_cpu_s() - c0).max(1e-9));
        ew.push(mb / t0.elapsed().as_secs_f64().max(1e-9));
        let (c0, t0) = (thread_cpu_s(), Instant::now());
        for (img, e) in set.images.iter().zip(&encoded) {
            std::hint::black_box(decode(c, e, img)?);
        }
        dc.push(mb / (thread_cpu_s() - c0).max(1e-9));
        dw.push(mb / t0.elapsed().as_secs_f64().max(1e-9));
    }
    Ok(Cell {
        ratio: raw as f64 / packed as f64,
        enc_mb_cpu_s: median(ec),
        dec_mb_cpu_s: median(dc),
        enc_mb_wall_s: median(ew),
        dec_mb_wall_s: median(dw),
    })
}

/// Prints the table over `sets`; returns its cells as (image set, format, codec, cell).
pub fn print_table(
    sets: &[ImageSet],
    repeats: usize,
) -> anyhow::Result<Vec<(String, String, &'static str, Cell)>> {
    let mut cells = Vec::new();
    println!(
        "  {:<28} {:<22} {:<10} {:>6} {:>15} {:>15}",
        "images", "format", "codec", "ratio", "enc MB/s/core", "dec MB/s/core"
    );
    for set in sets {
        let (w, h) = (set.images[0].width, set.images[0].height);
        for c in Candidate::ALL {
            if c == Candidate::RicePlain && !set.images[0].layout.mosaic {
                continue;
            }
            let cell = measure(c, set, repeats)?;
            println!(
                "  {:<28} {:<22} {:<10} {:>6.2} {:>7.0} ({:>5.0}) {:>7.0} ({:>5.0})",
                format!("{} {}x{} x{}", set.source, w, h, set.images.len()),
                set.format,
                c.name(),
                cell.ratio,
                cell.enc_mb_cpu_s,
                cell.enc_mb_wall_s,
                cell.dec_mb_cpu_s,
                cell.dec_mb_wall_s
            );
            cells.push((
                set.source.to_string(),
                set.format.to_string(),
                c.name(),
                cell,
            ));
        }
    }
    println!("  (MB/s of raw pixels per CPU second of the one coding thread; wall-clock MB/s in brackets)");
    Ok(cells)
}
