//! Times the DIBR render of a held-out camera without building the CLI: the maps an earlier
//! `parallax lightfield render --rectified RDIR --view ID --out D` wrote
//! (`D/source-disparity-<id>.pfm`, estimated without camera ID) rendered REPEATS times on the
//! CPU, and with the `gpu` feature on the first Vulkan adapter too, printing per view the
//! median wall time, the process CPU time (user + system, all threads: on lavapipe the GPU's
//! worker threads are ours), the stage breakdown, the PSNR against the camera's own image and
//! the GPU render's difference from the CPU one.
//!
//! `cargo run --release -p parallax-recon [--features gpu] --example dibr_render_time -- RDIR D ID REPEATS`

use std::path::PathBuf;
use std::time::Instant;

use parallax_recon::lightfield::dibr::{render, RenderOptions, Rendered};
use parallax_recon::lightfield::hci::read_pfm;
use parallax_recon::lightfield::stage::{
    left_out_sources, read_rectified, render_from_maps, score_held_out,
};
use parallax_recon::lightfield::{DisparityMap, LfView};

/// User + system CPU seconds of this process (all threads), from /proc/self/stat.
fn cpu_secs() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are the 14th and 15th.
    let rest = s.rsplit_once(')').map_or("", |r| r.1);
    let f: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    // Linux reports clock ticks of USER_HZ = 100 on every mainstream architecture.
    f.iter().sum::<f64>() / 100.0
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Times `f` `repeats` times: median wall ms and process CPU ms per call, the last result.
fn timed(
    repeats: usize,
    mut f: impl FnMut() -> Result<Rendered, Box<dyn std::error::Error>>,
) -> Result<(f64, f64, Rendered), Box<dyn std::error::Error>> {
    let mut wall = Vec::new();
    let c0 = cpu_secs();
    let mut last = None;
    for _ in 0..repeats {
        let t = Instant::now();
        last = Some(f()?);
        wall.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let cpu = (cpu_secs() - c0) * 1e3 / repeats as f64;
    Ok((median(wall), cpu, last.ok_or("no render")?))
}

fn report(what: &str, wall: f64, cpu: f64, r: &Rendered, psnr: f64) {
    println!(
        "{what}: {wall:.1} ms wall, {cpu:.1} ms CPU per view; forward warp {:.1} ms, backward warp + blend {:.1} ms, hole fill {:.1} ms (wall, last render); PSNR {psnr:.3} dB",
        r.timing.forward_ms, r.timing.blend_ms, r.timing.fill_ms
    );
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: dibr_render_time RDIR MAPS_DIR CAMERA_ID REPEATS";
    let rdir = PathBuf::from(args.get(1).ok_or(usage)?);
    let mdir = PathBuf::from(args.get(2).ok_or(usage)?);
    let id: u32 = args.get(3).ok_or(usage)?.parse()?;
    let repeats: usize = args.get(4).map_or(Ok(15), |s| s.parse())?;
    let (lf, _) = read_rectified(&rdir, None)?;
    let t = lf.index_of(id).ok_or("no such camera")?;
    let target = lf.views[t].centre;
    let sources = left_out_sources(&lf, target, &[t], "held-out camera")?;
    let mut maps = Vec::new();
    for &k in &sources {
        let (w, h, d) = read_pfm(&mdir.join(format!("source-disparity-{}.pfm", lf.views[k].id)))?;
        let mut m = DisparityMap::new(w, h);
        m.disparity = d;
        m.confidence.fill(1.0);
        maps.push(m);
    }
    let mut left = render_from_maps(&lf, target, sources.clone(), maps.clone())?;
    let pairs: Vec<(&LfView, &DisparityMap)> = sources
        .iter()
        .zip(&maps)
        .map(|(&k, m)| (&lf.views[k], m))
        .collect();
    println!(
        "{}x{}, camera {id} from {} sources, {repeats} renders each (threads: {})",
        lf.width(),
        lf.height(),
        sources.len(),
        std::thread::available_parallelism().map_or(1, usize::from)
    );
    let ro = RenderOptions::default();
    let (wall, cpu, cpu_render) =
        timed(repeats, || Ok(render(&lf.geometry, &pairs, target, &ro)?))?;
    left.rendered = cpu_render.clone();
    let p = score_held_out(&lf, t, &left, 0.0)?.psnr_db;
    report("CPU", wall, cpu, &cpu_render, p);
    #[cfg(feature = "gpu")]
    {
        use parallax_recon::lightfield::gpu::GpuDibr;
        match GpuDibr::new() {
            Err(e) => println!("GPU: skipped ({e})"),
            Ok(gpu) => {
                let mut up = gpu.upload(&pairs)?;
                let (wall, cpu, g) = timed(repeats, || {
                    Ok(gpu.render(&mut up, &lf.geometry, target, &ro)?)
                })?;
                let (mut worst, mut differ) = (0f32, 0usize);
                for p in 0..g.holes.len() {
                    let d = (0..3)
                        .map(|c| (g.rgb.data[3 * p + c] - cpu_render.rgb.data[3 * p + c]).abs())
                        .fold(0f32, f32::max);
                    worst = worst.max(d);
                    differ += usize::from(d > 1e-4 || g.holes[p] != cpu_render.holes[p]);
                }
                left.rendered = g.clone();
                let p = score_held_out(&lf, t, &left, 0.0)?.psnr_db;
                report(
                    &format!("GPU {} (upload {:.1} ms)", gpu.adapter_name(), up.upload_ms),
                    wall,
                    cpu,
                    &g,
                    p,
                );
                println!(
                    "GPU vs CPU: {differ} of {} pixels differ by > 1e-4 (largest {worst:.2e})",
                    g.holes.len()
                );
            }
        }
    }
    Ok(())
}
