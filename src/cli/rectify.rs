//! `parallax rectify --calibration OUT --images DIR --out RDIR`: reads
//! `OUT/camera-<id>.cameramodel` (mrcal format), rectifies the whole array with one common
//! rectification, warps `DIR/camera-<id>.png` (8-bit grey or RGB) and writes
//! `RDIR/camera-<id>.png` and `RDIR/rectification.json`.
//!
//! The `.cameramodel` reader here is a minimal one (the keys `lensmodel`, `intrinsics`,
//! `extrinsics`, `imagersize` of mrcal's Python-literal dict); the solver branch has the full
//! reader (`parallax_calib::cameramodel`) — switch to it when both are merged.

use anyhow::{bail, Context, Result};
use clap::Args;
use parallax_calib::rectify::{apply_remap_u8, rectify_array};
use parallax_calib::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::Rt;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct RectifyArgs {
    /// Calibration folder with `camera-<id>.cameramodel` files.
    #[arg(long)]
    pub calibration: PathBuf,
    /// Folder with `camera-<id>.png` images (one frameset).
    #[arg(long)]
    pub images: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
}

fn list_after<'a>(text: &'a str, key: &str) -> Option<&'a str> {
    let k = text.find(&format!("'{key}'"))?;
    let rest = &text[k..];
    let open = rest.find('[')?;
    let close = rest[open..].find(']')?;
    Some(&rest[open + 1..open + close])
}

fn numbers(s: &str) -> Result<Vec<f64>> {
    s.split(',')
        .map(str::trim)
        .filter(|x| !x.is_empty())
        .map(|x| {
            x.parse::<f64>()
                .with_context(|| format!("bad number `{x}`"))
        })
        .collect()
}

/// Reads the keys Parallax needs from a mrcal `.cameramodel`.
pub fn read_cameramodel(path: &Path, id: u32) -> Result<CalibratedCamera> {
    let raw =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let text: String = raw
        .lines()
        .map(|l| l.split('#').next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let model = text
        .find("'lensmodel'")
        .and_then(|k| {
            let rest = &text[k + 11..];
            let a = rest.find('\'')? + 1;
            let b = rest[a..].find('\'')?;
            Some(rest[a..a + b].to_string())
        })
        .with_context(|| format!("{}: no lensmodel", path.display()))?;
    let kind = LensModelKind::from_name(&model)?;
    let intr = numbers(list_after(&text, "intrinsics").context("no intrinsics")?)?;
    let ext = numbers(list_after(&text, "extrinsics").context("no extrinsics")?)?;
    let size = numbers(list_after(&text, "imagersize").context("no imagersize")?)?;
    if ext.len() != 6 || size.len() != 2 {
        bail!("{}: extrinsics need 6 values, imagersize 2", path.display());
    }
    Ok(CalibratedCamera {
        id,
        lens: Lens::new(kind, intr)?,
        cam_from_rig: Rt {
            r: [ext[0], ext[1], ext[2]],
            t: [ext[3], ext[4], ext[5]],
        },
        width: size[0] as u32,
        height: size[1] as u32,
    })
}

fn read_png_u8(path: &Path) -> Result<(u32, u32, u32, Vec<u8>)> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info()?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf)?;
    let ch = info.color_type.samples() as u32;
    buf.truncate(info.buffer_size());
    // Drop alpha.
    let keep = if ch >= 3 { 3 } else { 1 };
    let data = buf
        .chunks(ch as usize)
        .flat_map(|px| px[..keep as usize].to_vec())
        .collect();
    Ok((info.width, info.height, keep, data))
}

pub fn run(args: RectifyArgs) -> Result<()> {
    let mut cams = Vec::new();
    for entry in std::fs::read_dir(&args.calibration)
        .with_context(|| format!("reading {}", args.calibration.display()))?
    {
        let path = entry?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if let Some(id) = name
            .strip_prefix("camera-")
            .and_then(|r| r.strip_suffix(".cameramodel"))
            .and_then(|r| r.parse::<u32>().ok())
        {
            cams.push(read_cameramodel(&path, id)?);
        }
    }
    cams.sort_by_key(|c| c.id);
    if cams.len() < 2 {
        bail!(
            "{}: need at least 2 camera-<id>.cameramodel files",
            args.calibration.display()
        );
    }
    let rect = rectify_array(&cams).context("rectification failed")?;
    std::fs::create_dir_all(&args.out)?;
    for (k, cam) in cams.iter().enumerate() {
        let src = args.images.join(format!("camera-{}.png", cam.id));
        if !src.exists() {
            tracing::warn!("{}: missing, skipped", src.display());
            continue;
        }
        let (w, h, ch, data) = read_png_u8(&src)?;
        if (w, h) != (cam.width, cam.height) {
            bail!(
                "{}: {w}x{h}, calibration says {}x{}",
                src.display(),
                cam.width,
                cam.height
            );
        }
        let map = rect.remap(k, cam);
        let out = apply_remap_u8(&data, w, h, ch, &map);
        let dst = args.out.join(format!("camera-{}.png", cam.id));
        parallax_calib::detect::imageio::save_png_u8(&dst, rect.width, rect.height, ch, &out)?;
    }
    std::fs::write(
        args.out.join("rectification.json"),
        serde_json::to_string_pretty(&rect)?,
    )?;
    println!(
        "rectified {} cameras to {}x{} f={:.2} px → {}",
        cams.len(),
        rect.width,
        rect.height,
        rect.f_px,
        args.out.display()
    );
    Ok(())
}
