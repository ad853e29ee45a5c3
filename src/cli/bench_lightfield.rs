//! `parallax bench lightfield`: light-field disparity and view synthesis.
//!
//! 1. HCI 4D light-field benchmark (`../shared/bench/lightfield`, CC BY-NC-SA, read in place,
//!    never copied): centre-view disparity of backgammon (3×3) and antinous (5×5) per rung
//!    (BM, SGM, SGM + refinement, and where the array has more than one view per side, SGM +
//!    refinement against every view on the row and column): BadPix0.07 / 0.03, MSE×100 over
//!    the 15-px-cropped frame against the low-res GT, and the wall and CPU time (the curve of
//!    BadPix against time); beside the trivial all-zero map. The goal is judged on the last rung.
//! 2. View synthesis on backgammon: the centre view rendered from the other 8 with our
//!    disparity, PSNR over the cropped frame, beside the plain mean of the 4 unwarped
//!    neighbours (the reference geometry must beat).
//! 3. The simulated studio array (sim-planar-4x2 geometry: 4 × 2 at 12 cm, f = 1500 px at
//!    2048 px scaled to 512 × 384, centres jittered within the rig's 2-mm tolerance so the
//!    common rectification leaves residual vertical disparity) in the simulator's room: a
//!    held-out camera rendered from the other 7 with estimated disparity and with the true
//!    one, PSNR and CPU render time per view.

use anyhow::{Context, Result};
use clap::Args;
use glam::{DMat3, DVec3};
use parallax_core::{ImageF32, Rt};
use parallax_recon::lightfield::dibr::{render, RenderOptions, Rendered};
use parallax_recon::lightfield::disparity::Partners;
use parallax_recon::lightfield::hci::{self, read_pfm};
use parallax_recon::lightfield::{
    badpix_mse, crop_mask, line_neighbours, line_views, view_disparity, ArrayGeometry,
    DisparityMap, LfView, LightField,
};
use parallax_recon::metrics::psnr;
use std::path::PathBuf;
use std::time::Instant;

use super::bench_out::{pt, BenchResults, Curve};
use super::lightfield::{
    hci_render, process_cpu_secs, refine_options, render_difference, rung_options, time_renders,
    MatchArgs, Renderer, Rung, GPU_CPU_DIFF_TOL,
};

#[derive(Args, Debug)]
pub struct BenchLightfieldArgs {
    /// HCI data folder (holds backgammon/, antinous/); default ../shared/bench/lightfield
    /// from the workspace root.
    #[arg(long, env = "PARALLAX_LIGHTFIELD_BENCH")]
    pub data: Option<PathBuf>,
    /// Skip antinous (5×5: the slowest part).
    #[arg(long)]
    pub skip_antinous: bool,
    /// Skip the simulated array.
    #[arg(long)]
    pub skip_sim: bool,
    /// Renders timed per view on the simulated array (the median is reported).
    #[arg(long, default_value_t = 9)]
    pub render_repeats: usize,
}

/// Goals of issue 14.
const GOAL_BACKGAMMON_BADPIX: f64 = 15.0;
const GOAL_BACKGAMMON_MSE100: f64 = 8.0;
const GOAL_ANTINOUS_BADPIX: f64 = 25.0;
const GOAL_HCI_PSNR_DB: f64 = 36.0;
const GOAL_SIM_PSNR_DB: f64 = 30.0;
const GOAL_SIM_RENDER_MS: f64 = 50.0;

pub fn run(a: BenchLightfieldArgs, out: &mut BenchResults) -> Result<()> {
    let data = a.data.clone().unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/bench/lightfield")
    });
    println!(
        "parallax bench lightfield (threads: {})",
        std::thread::available_parallelism().map_or(1, usize::from)
    );
    if data.join("backgammon").is_dir() {
        hci_disparity(
            &data,
            "backgammon",
            Some((GOAL_BACKGAMMON_BADPIX, GOAL_BACKGAMMON_MSE100)),
            out,
        )?;
        hci_synthesis(&data, out)?;
    } else {
        println!(
            "HCI: {} not found, skipped",
            data.join("backgammon").display()
        );
    }
    if !a.skip_antinous && data.join("antinous").is_dir() {
        hci_disparity(
            &data,
            "antinous",
            Some((GOAL_ANTINOUS_BADPIX, f64::INFINITY)),
            out,
        )?;
    }
    if !a.skip_sim {
        sim_array(a.render_repeats.max(1), out)?;
    }
    Ok(())
}

fn match_args(rung: Rung, refine: bool) -> MatchArgs {
    MatchArgs {
        method: rung,
        no_refine: !refine,
        // The CLI's default partners (`parallax lightfield render --hci` as a user runs it).
        partners: super::lightfield::PartnerSet::Line,
        disp_range: None,
        depth_range: (0.8, 6.0),
    }
}

fn hci_disparity(
    data: &std::path::Path,
    name: &str,
    goal: Option<(f64, f64)>,
    out: &mut BenchResults,
) -> Result<()> {
    let dir = data.join(name);
    let scene = hci::read_scene(&dir)?;
    let lf = &scene.light_field;
    let (gw, gh, gt) = read_pfm(&dir.join("gt_disp_lowres.pfm"))?;
    let (w, h) = (lf.width() as usize, lf.height() as usize);
    anyhow::ensure!(
        (gw as usize, gh as usize) == (w, h),
        "{name}: GT {gw}x{gh} vs views {w}x{h}"
    );
    let centre = lf.index_of(hci::CENTRE_VIEW).context("no centre view")?;
    let range = scene.disparity_range();
    let b = hci::EVAL_BORDER_PX;
    println!(
        "\nHCI {name}: {} views {w}x{h}, range [{:.2}, {:.2}] px/step, 15-px border, low-res GT",
        lf.views.len(),
        range.0,
        range.1
    );
    let zero = vec![0.0f32; w * h];
    let (zb, zm) = badpix_mse(&zero, &gt, w, h, b, 0.07).context("no pixels")?;
    println!(
        "  {:<14} BadPix0.07 {zb:>6.2} %   BadPix0.03     -      MSE×100 {zm:>7.3}",
        "all zero"
    );
    // The rungs, fastest first. Matching against every view on the row and column is a rung
    // of its own where it differs from the nearest neighbours (5×5 and larger).
    let mut rungs = vec![
        ("BM", Rung::Bm, false, Partners::Nearest),
        ("SGM", Rung::Sgm, false, Partners::Nearest),
        ("SGM+refine", Rung::Sgm, true, Partners::Nearest),
    ];
    if line_views(&lf.views, centre, &[]).len() > line_neighbours(&lf.views, centre, &[]).len() {
        rungs.push(("SGM+ref, line", Rung::Sgm, true, Partners::Line));
    }
    let mut curve = Curve::new(
        &format!("hci-{name}"),
        &format!("HCI {name}: centre-view disparity per rung"),
        "disparity time, s",
        "BadPix0.07 %",
        true,
    );
    curve.note = "Each rung of the matcher (missing pixels count as bad); the all-zero map is \
                  the reference every rung must beat, the goal of issue 14 a line."
        .into();
    let mut points = Vec::new();
    let last = rungs.len() - 1;
    for (i, (label, rung, refine, partners)) in rungs.into_iter().enumerate() {
        let mut opts = rung_options(rung, range);
        opts.partners = partners;
        let ropts = refine.then(|| refine_options(lf, &opts));
        let (t, c0) = (Instant::now(), process_cpu_secs());
        let map = view_disparity(lf, centre, &[], &opts, ropts.as_ref())?;
        let secs = t.elapsed().as_secs_f64();
        let cpu = process_cpu_secs() - c0;
        let (b7, mse) = badpix_mse(&map.disparity, &gt, w, h, b, 0.07).context("no pixels")?;
        let (b3, _) = badpix_mse(&map.disparity, &gt, w, h, b, 0.03).context("no pixels")?;
        // Missing pixels count as bad in the benchmark; report the coverage beside.
        let cov = map.coverage();
        let filled: Vec<f32> = map
            .disparity
            .iter()
            .map(|d| if d.is_finite() { *d } else { 0.0 })
            .collect();
        let (b7f, msef) = badpix_mse(&filled, &gt, w, h, b, 0.07).context("no pixels")?;
        points.push(pt(secs, b7f, label));
        let goal_txt = match goal {
            Some((gb, gm)) if i == last => format!(
                "  goal BadPix ≤ {gb} %{}: {}",
                if gm.is_finite() {
                    format!(", MSE×100 ≤ {gm}")
                } else {
                    String::new()
                },
                if b7f <= gb && msef <= gm {
                    "met"
                } else {
                    "NOT met"
                }
            ),
            _ => String::new(),
        };
        println!(
            "  {label:<14} BadPix0.07 {b7f:>6.2} %   BadPix0.03 {b3:>6.2} %   MSE×100 {msef:>7.3}   {secs:>6.1} s ({cpu:.1} s CPU)   coverage {:.1} % (on covered: {b7:.2} % / {mse:.3}){goal_txt}",
            100.0 * cov
        );
    }
    curve.series("ours", false, points);
    curve.series(
        "all-zero map (reference)",
        true,
        vec![pt(0.0, zb, "all zero")],
    );
    if let Some((gb, _)) = goal {
        curve.lines.push((gb, format!("goal ≤ {gb} %")));
    }
    out.curve(curve);
    Ok(())
}

fn hci_synthesis(data: &std::path::Path, out: &mut BenchResults) -> Result<()> {
    let scene = hci::read_scene(&data.join("backgammon"))?;
    let lf = &scene.light_field;
    let centre = lf.index_of(hci::CENTRE_VIEW).context("no centre view")?;
    let mask = crop_mask(lf.width(), lf.height(), hci::EVAL_BORDER_PX);
    let mut mean = ImageF32::new(lf.width(), lf.height(), 3);
    let near: Vec<usize> = (0..lf.views.len())
        .filter(|&k| {
            let c = lf.views[k].centre;
            (c[0].abs() + c[1].abs() - 1.0).abs() < 1e-9
        })
        .collect();
    for &k in &near {
        for (m, s) in mean.data.iter_mut().zip(&lf.views[k].rgb.data) {
            *m += s / near.len() as f32;
        }
    }
    let p_mean = psnr(&mean, &lf.views[centre].rgb, Some(&mask)).context("psnr")?;
    println!("\nView synthesis, backgammon centre view from the other 8 (15-px crop):");
    println!(
        "  mean of the {} unwarped neighbours      PSNR {p_mean:.2} dB",
        near.len()
    );
    // BM sources cost as much time as SGM ones here (the cost volume dominates) and render
    // worse: only the accurate rung is rendered.
    {
        let (label, rung, refine) = ("SGM+refine", Rung::Sgm, true);
        let t = Instant::now();
        let (rendered, p) = hci_render(
            &scene,
            hci::CENTRE_VIEW,
            &[],
            &match_args(rung, refine),
            false,
        )?;
        let p = p.context("psnr")?;
        let holes =
            rendered.holes.iter().filter(|&&h| h).count() as f64 / rendered.holes.len() as f64;
        let mut curve = Curve::new(
            "hci-synthesis",
            "HCI backgammon: centre view rendered from the other 8",
            "time incl. disparity, s",
            "PSNR dB (15-px crop)",
            false,
        );
        curve.note = "DIBR with our disparity beside the plain mean of the 4 unwarped \
                      neighbours (the reference geometry must beat)."
            .into();
        curve.series(
            "ours (DIBR)",
            false,
            vec![pt(t.elapsed().as_secs_f64(), p, label)],
        );
        curve.series(
            "mean of neighbours (reference)",
            true,
            vec![pt(0.0, p_mean, "mean")],
        );
        out.curve(curve);
        println!(
            "  DIBR, {label:<11} disparity of the 8 sources PSNR {p:.2} dB   ({:.1} s incl. disparity, holes {:.2} %)   goal ≥ {GOAL_HCI_PSNR_DB} dB: {}",
            t.elapsed().as_secs_f64(),
            100.0 * holes,
            if p >= GOAL_HCI_PSNR_DB { "met" } else { "NOT met" }
        );
    }
    Ok(())
}

/// Nominal sim-planar-4x2 geometry: 4 columns × 2 rows, 120 mm pitch, 1500 px focal at 2048 px.
const SIM_COLS: usize = 4;
const SIM_ROWS: usize = 2;
const SIM_PITCH_M: f64 = 0.12;
const SIM_F_AT_2048: f64 = 1500.0;
const SIM_W: u32 = 512;
const SIM_H: u32 = 384;
/// The rig file's position tolerance (trans_mm = 2): what a common rectification leaves.
const SIM_JITTER_M: f64 = 0.002;
/// The 0.8–6 m studio range spans 49 px per step: 96 levels (0.5 px) halve the time of the
/// 192-level default; the sub-pixel fit interpolates between them.
const SIM_MAX_LEVELS: usize = 96;
/// Held-out camera: row 0, column 1 (inside the outline of the others, on its edge).
const SIM_HELD_OUT: usize = 1;

/// The render-time goal is for the CPU of the 2-core build machine: on a loaded machine the
/// wall time says little, the process CPU time divided by 2 is what two idle cores would take.
const THREADS_OF_THE_GOAL: f64 = 2.0;

/// A timed render of the held-out camera: PSNR dB, median wall ms per view, holes %, and where
/// the GPU kernels ran, their median wall ms and PSNR.
type Timed = (f64, f64, f64, Option<(f64, f64)>);

fn sim_array(repeats: usize, out: &mut BenchResults) -> Result<()> {
    use parallax_sim::render::{RayMap, Scene};
    let f = SIM_F_AT_2048 * SIM_W as f64 / 2048.0;
    let (cx, cy) = ((SIM_W as f64 - 1.0) * 0.5, (SIM_H as f64 - 1.0) * 0.5);
    let lens =
        parallax_calib::Lens::new(parallax_calib::LensModelKind::Pinhole, vec![f, f, cx, cy])?;
    let rays = RayMap::new(&lens, SIM_W, SIM_H, true);
    let room = Scene::room(7, false);
    // Array 2.3 m in front of the room centre at 1.5 m height, looking along +y, level:
    // camera x = world x, camera y = −world z (down), camera z = world y.
    let rot = DMat3::from_cols(DVec3::X, -DVec3::Z, DVec3::Y);
    let origin = DVec3::new(0.0, -2.3, 1.5);
    let mut rng = parallax_core::rng::Rng::new(14);
    let mut views = Vec::new();
    let mut truth = Vec::new();
    let t = Instant::now();
    for r in 0..SIM_ROWS {
        for c in 0..SIM_COLS {
            let mut off = [
                (c as f64 - 0.5 * (SIM_COLS as f64 - 1.0)) * SIM_PITCH_M,
                (r as f64 - 0.5 * (SIM_ROWS as f64 - 1.0)) * SIM_PITCH_M,
                0.0,
            ];
            for v in off.iter_mut() {
                *v += SIM_JITTER_M * (2.0 * rng.uniform() - 1.0);
            }
            let pose = Rt::from_rotation_translation(rot, origin + rot * DVec3::from(off));
            let frame = room.render(&rays, &pose, 2);
            let mut rgb = frame.rgb;
            rgb.data.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
            let mut map = DisparityMap::new(SIM_W, SIM_H);
            for (d, z) in map.disparity.iter_mut().zip(&frame.depth_m.data) {
                *d = if *z > 0.0 {
                    (f * SIM_PITCH_M / *z as f64) as f32
                } else {
                    0.0
                };
            }
            map.confidence.fill(1.0);
            views.push(LfView {
                id: (r * SIM_COLS + c) as u32,
                centre: off.map(|v| v / SIM_PITCH_M),
                rgb,
            });
            truth.push(map);
        }
    }
    let geometry = ArrayGeometry {
        inv_f_px: 1.0 / f,
        cx,
        cy,
        pitch_m: Some(SIM_PITCH_M),
    };
    let lf = LightField::new(geometry, views)?;
    println!(
        "\nSimulated sim-planar-4x2 array in the room, {SIM_W}x{SIM_H}, centres jittered ±{:.0} mm (rendered in {:.1} s); camera {SIM_HELD_OUT} held out:",
        SIM_JITTER_M * 1e3,
        t.elapsed().as_secs_f64()
    );
    // Residual vertical disparity the jitter leaves for the row pairs at 1 m and 6 m.
    let vy: Vec<f64> = (0..lf.views.len() - 1)
        .filter(|&k| (k + 1) % SIM_COLS != 0)
        .map(|k| (lf.views[k + 1].centre[1] - lf.views[k].centre[1]).abs() * SIM_PITCH_M)
        .collect();
    let worst = vy.iter().copied().fold(0.0, f64::max);
    println!(
        "  residual vertical disparity of the common rectification (worst row pair): {:.2} px at 1 m, {:.2} px at 6 m — followed by the matcher's 2-D epipolar sampling",
        f * worst / 1.0,
        f * worst / 6.0
    );
    let sources: Vec<usize> = (0..lf.views.len()).filter(|&k| k != SIM_HELD_OUT).collect();
    let target = lf.views[SIM_HELD_OUT].centre;
    let mask = crop_mask(SIM_W, SIM_H, 0);
    let ropt = RenderOptions::default();
    let timed = |maps: &[&DisparityMap]| -> Result<Timed> {
        let pairs: Vec<(&LfView, &DisparityMap)> = sources
            .iter()
            .zip(maps)
            .map(|(&k, m)| (&lf.views[k], *m))
            .collect();
        let mut ms = Vec::new();
        let mut last = None;
        let mut cpu = Vec::new();
        for _ in 0..repeats {
            let (t, c0) = (Instant::now(), process_cpu_secs());
            let out = render(&lf.geometry, &pairs, target, &ropt)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            cpu.push((process_cpu_secs() - c0) * 1e3);
            last = Some(out);
        }
        cpu.sort_by(f64::total_cmp);
        let tm = last.as_ref().map(|o| o.timing).unwrap_or_default();
        println!(
            "    render CPU time {:.1} ms/view (median): {:.1} ms on {} idle cores; last render: forward warp {:.1} ms, backward warp + blend {:.1} ms, hole fill {:.1} ms (wall)",
            cpu[cpu.len() / 2],
            cpu[cpu.len() / 2] / THREADS_OF_THE_GOAL,
            THREADS_OF_THE_GOAL,
            tm.forward_ms,
            tm.blend_ms,
            tm.fill_ms
        );
        ms.sort_by(f64::total_cmp);
        let rendered = last.context("no render")?;
        let p = psnr(&rendered.rgb, &lf.views[SIM_HELD_OUT].rgb, Some(&mask)).context("psnr")?;
        let holes =
            rendered.holes.iter().filter(|&&h| h).count() as f64 / rendered.holes.len() as f64;
        let gpu = gpu_figure(&lf.geometry, &pairs, target, repeats, &rendered)?.map(|(ms, out)| {
            let p = psnr(&out.rgb, &lf.views[SIM_HELD_OUT].rgb, Some(&mask));
            (ms, p.unwrap_or(f64::NAN))
        });
        Ok((p, ms[ms.len() / 2], 100.0 * holes, gpu))
    };
    let true_maps: Vec<&DisparityMap> = sources.iter().map(|&k| &truth[k]).collect();
    let (p_true, ms_true, h_true, _) = timed(&true_maps)?;
    println!("  DIBR with the true disparity:       PSNR {p_true:.2} dB, render {ms_true:.1} ms/view (median of {repeats}), holes {h_true:.2} %");
    let range = (f * SIM_PITCH_M / 6.0, f * SIM_PITCH_M / 0.8);
    let exclude = [SIM_HELD_OUT];
    // One rung: 16 pairs of 512×384 views each way take minutes on two cores.
    {
        let (label, rung, refine) = ("SGM+refine", Rung::Sgm, true);
        let mut opts = rung_options(rung, range);
        opts.max_levels = SIM_MAX_LEVELS;
        let ropts = refine.then(|| refine_options(&lf, &opts));
        let t = Instant::now();
        let mut est = Vec::new();
        for &k in &sources {
            est.push(view_disparity(&lf, k, &exclude, &opts, ropts.as_ref())?);
        }
        let dsecs = t.elapsed().as_secs_f64();
        // Disparity error on the sources (px per 12-cm step), pixels the truth covers.
        let mut errs: Vec<f64> = Vec::new();
        for (e, &k) in est.iter().zip(&sources) {
            for (a, b) in e.disparity.iter().zip(&truth[k].disparity) {
                if a.is_finite() && *b > 0.0 {
                    errs.push((a - b).abs() as f64);
                }
            }
        }
        errs.sort_by(f64::total_cmp);
        let med = errs.get(errs.len() / 2).copied().unwrap_or(f64::NAN);
        let bad1 =
            100.0 * errs.iter().filter(|&&e| e > 1.0).count() as f64 / errs.len().max(1) as f64;
        let refs: Vec<&DisparityMap> = est.iter().collect();
        let (p, ms, holes, gpu) = timed(&refs)?;
        let mut curve = Curve::new(
            "sim-array",
            "simulated 4×2 array: held-out camera rendered from the other 7",
            "render ms/view (median)",
            "PSNR dB",
            false,
        );
        curve.note = "DIBR with the estimated disparity beside DIBR with the true disparity (the \
                      reference: what the renderer gives with perfect geometry)."
            .into();
        curve.series("estimated disparity", false, vec![pt(ms, p, label)]);
        if let Some((gms, gp)) = gpu {
            curve.series(
                "estimated disparity, GPU kernels",
                false,
                vec![pt(gms, gp, "GPU")],
            );
        }
        curve.series(
            "true disparity (reference)",
            true,
            vec![pt(ms_true, p_true, "truth")],
        );
        out.curve(curve);
        println!(
            "  DIBR, {label:<10} disparity:        PSNR {p:.2} dB, render {ms:.1} ms/view, holes {holes:.2} %   (disparity of 7 views {dsecs:.1} s, |err| median {med:.3} px, > 1 px {bad1:.1} %)   goals ≥ {GOAL_SIM_PSNR_DB} dB, ≤ {GOAL_SIM_RENDER_MS} ms: {}",
            if p >= GOAL_SIM_PSNR_DB && ms <= GOAL_SIM_RENDER_MS { "met" } else { "NOT met" }
        );
    }
    println!("\nreproduce: cargo run --release -- bench lightfield");
    Ok(())
}

/// The GPU render's time per view beside the CPU figure: the wgpu kernels on the first Vulkan
/// adapter (lavapipe on the build machine, whose "GPU" time is CPU time of this process: its
/// worker threads are ours). `None` when the binary lacks the `gpu` feature or no adapter is
/// found (printed). Returns the median wall ms and the last GPU render.
fn gpu_figure(
    g: &ArrayGeometry,
    pairs: &[(&LfView, &DisparityMap)],
    target: [f64; 3],
    repeats: usize,
    cpu: &Rendered,
) -> Result<Option<(f64, Rendered)>> {
    if !cfg!(feature = "gpu") {
        println!(
            "    GPU render: not built (cargo run --release --features gpu -- bench lightfield)"
        );
        return Ok(None);
    }
    let mut r = match Renderer::new(true, pairs) {
        Ok(r) => r,
        Err(e) => {
            println!("    GPU render: skipped ({e})");
            return Ok(None);
        }
    };
    let (wall, cpu_ms, tm) = time_renders(&mut r, g, target, repeats)?;
    let out = r.render(g, target)?;
    let (worst, n) = render_difference(&out, cpu, GPU_CPU_DIFF_TOL);
    println!(
        "    render on the {}: {wall:.1} ms/view wall, {cpu_ms:.1} ms CPU (median of {repeats}; forward warp {:.1} ms, backward warp + blend + read-back {:.1} ms, hole fill {:.1} ms); {n} pixels differ from the CPU render by > {GPU_CPU_DIFF_TOL} (largest {worst:.1e})",
        r.describe(),
        tm.forward_ms,
        tm.blend_ms,
        tm.fill_ms
    );
    Ok(Some((wall, out)))
}
