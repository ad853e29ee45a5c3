//! `parallax bench calib`: our calibrator against mrcal's recipe on the same datasets in the
//! same run (CPU-time ratios), scaling on synthetic rigs, and per-dataset trade curves.
//!
//! Reproduce: `cargo run --release -- bench calib` (mrcal rows need Debian's
//! `/usr/bin/python3` with `python3-mrcal`; they are skipped otherwise).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use parallax_calib::calibration::truth::{score, Truth};
use parallax_calib::calibration::{calibrate, CalibrateOptions, Calibration, WarpMode};
use parallax_calib::dataset::synth::{generate, SynthOptions};
use parallax_calib::dataset::Dataset;
use parallax_calib::lens::{Lens, LensModelKind};
use parallax_calib::solve::LmOptions;

use super::bench_out::{pt, BenchResults, Curve};

/// Default location of the reference benchmark (relative to the repository root).
const DEFAULT_BENCH_DIR: &str = "../shared/bench/calib";

/// Arguments of `parallax bench calib`.
#[derive(Args, Debug)]
pub struct BenchCalibArgs {
    /// The reference benchmark folder (holds data/, gen_and_solve.py, results.json).
    #[arg(long, env = "PARALLAX_CALIB_BENCH", default_value = DEFAULT_BENCH_DIR)]
    pub bench_dir: PathBuf,
    /// Comma-separated dataset names (default: array8_4x2,mono_opencv8).
    #[arg(long, default_value = "array8_4x2,mono_opencv8")]
    pub datasets: String,
    /// Lens model for the timed comparison (mrcal is given the same).
    #[arg(long, default_value = "LENSMODEL_OPENCV8")]
    pub lens_model: String,
    /// Timing repeats (minimum reported).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Skip mrcal.
    #[arg(long)]
    pub no_mrcal: bool,
    /// Run the synthetic scaling sweep (8/16/32/64 cameras × 40/200 frames).
    #[arg(long)]
    pub scaling: bool,
    /// Largest camera count of the scaling sweep.
    #[arg(long, default_value_t = 64)]
    pub max_cameras: usize,
    /// Run the trade curves (per ladder model; reduced iteration / outlier budgets).
    #[arg(long)]
    pub trade: bool,
}

/// CPU time of the calling thread (ns precision; the solver is single-threaded).
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| {
            s.split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

/// CPU time of the whole process, every thread (user + system).
fn process_cpu_s() -> f64 {
    let mut ru = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage fills the struct it is given; RUSAGE_SELF is always valid.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, ru.as_mut_ptr()) };
    if rc != 0 {
        return f64::NAN;
    }
    // SAFETY: rc == 0, so the struct was written.
    let ru = unsafe { ru.assume_init() };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// Peak resident set (MiB) of this process so far.
fn vm_hwm_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn timed(
    ds: &Dataset,
    opts: &CalibrateOptions,
    repeats: usize,
) -> anyhow::Result<(Calibration, f64, f64)> {
    let mut best: Option<(Calibration, f64, f64)> = None;
    for _ in 0..repeats.max(1) {
        let (c0, t0) = (thread_cpu_s(), Instant::now());
        let cal = calibrate(ds, opts)?;
        let (cpu, wall) = (thread_cpu_s() - c0, t0.elapsed().as_secs_f64());
        if best.as_ref().is_none_or(|b| cpu < b.1) {
            best = Some((cal, cpu, wall));
        }
    }
    best.context("no run")
}

/// mrcal's recipe (gen_and_solve.mrcal_solve) on `dataset`, single-threaded; CPU seconds
/// (min over repeats), or `None` when mrcal is not importable.
fn mrcal_cpu_s(
    bench_dir: &Path,
    dataset: &Path,
    lensmodel: &str,
    warp: bool,
    repeats: usize,
) -> Option<f64> {
    let script = format!(
        r#"
import sys, json
sys.path.insert(0, {dir:?})
import gen_and_solve as G
ds = json.load(open({ds:?}))
best = None
for _ in range({rep}):
    oi, stats, t, frames = G.mrcal_solve(ds, dict(lensmodel={lm:?}, warp={warp}, outlier_rejection=True, regularization=True, label='bench'))
    best = t['cpu_s'] if best is None else min(best, t['cpu_s'])
print(json.dumps(dict(cpu_s=best)))
"#,
        dir = bench_dir.display().to_string(),
        ds = dataset.display().to_string(),
        rep = repeats.max(1),
        lm = lensmodel,
        warp = if warp { "True" } else { "False" },
    );
    let out = Command::new("/usr/bin/python3")
        .arg("-c")
        .arg(script)
        .env("OMP_NUM_THREADS", "1")
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!(
            "mrcal run failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
        return None;
    }
    let v: serde_json::Value =
        serde_json::from_slice(out.stdout.rsplit(|&b| b == b'\n').find(|l| !l.is_empty())?).ok()?;
    v["cpu_s"].as_f64()
}

fn mrcal_available() -> bool {
    Command::new("/usr/bin/python3")
        .args(["-c", "import mrcal"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

/// mrcal's committed row for (dataset, lensmodel) from results.json.
fn mrcal_reference(bench_dir: &Path, dataset: &str, lensmodel: &str) -> Option<serde_json::Value> {
    // Python's json writes inf/nan as bare `Infinity` / `NaN`, which RFC 8259 lacks.
    let text = std::fs::read_to_string(bench_dir.join("results.json"))
        .ok()?
        .replace("-Infinity", "null")
        .replace("Infinity", "null")
        .replace("NaN", "null");
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["datasets"]
        .as_array()?
        .iter()
        .find(|d| d["name"].as_str() == Some(dataset))?["rows"]
        .as_array()?
        .iter()
        .find(|r| {
            r["solver"] == "mrcal"
                && r["lensmodel"].as_str() == Some(lensmodel)
                && !r["fit"].as_str().unwrap_or("").contains("no-")
        })
        .cloned()
}

pub fn run(a: BenchCalibArgs, out: &mut BenchResults) -> anyhow::Result<()> {
    let kind = LensModelKind::from_name(&a.lens_model)?;
    let with_mrcal = !a.no_mrcal && mrcal_available();
    if !a.no_mrcal && !with_mrcal {
        println!("mrcal not importable by /usr/bin/python3: mrcal columns skipped");
    }
    println!(
        "# parallax bench calib — {} single-threaded, min of {} runs (thread CPU s)",
        kind.mrcal_name(),
        a.repeats
    );
    println!(
        "(auto = the default `--lens-model auto`: the whole ladder with its cross-validation, \
         process CPU s over all threads, min of the same runs; mrcal = one solve of the model above)"
    );
    println!("| dataset | model | ours cpu s | mrcal cpu s | ours/mrcal | auto chose | auto cpu s | auto/mrcal | ours diff obs px | mrcal diff obs px | ours rot deg | mrcal rot deg | ours trans mm | mrcal trans mm | outliers |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut solve = Curve::new(
        "solve",
        &format!("{} per dataset: ours beside mrcal", kind.mrcal_name()),
        "solve CPU s (single thread)",
        "worst observed-region projection difference to truth, px",
        true,
    );
    solve.log_x = true;
    solve.log_y = true;
    solve.note =
        "One point per dataset; mrcal's CPU time measured in this run, its error from the \
                  committed results.json (the same recipe)."
            .into();
    let (mut ours_pts, mut mrcal_pts) = (Vec::new(), Vec::new());
    let mut mrcal_by_ds = Vec::new();
    let mut rows = Vec::new();
    for name in a
        .datasets
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
    {
        let path = a.bench_dir.join("data").join(format!("{name}.json"));
        let ds = Dataset::load(&path)?;
        let warp = name == "mono_warp";
        let opts = CalibrateOptions {
            lens_model: Some(kind),
            warp: if warp { WarpMode::On } else { WarpMode::Off },
            uncertainty: false,
            ..Default::default()
        };
        let (cal, cpu, _) = timed(&ds, &opts, a.repeats)?;
        // The default a user runs: the whole ladder (uncertainty maps off, like the timed
        // single solve; mrcal's solve computes none either).
        let auto_opts = CalibrateOptions {
            uncertainty: false,
            ..Default::default()
        };
        let mut auto: Option<(String, f64)> = None;
        for _ in 0..a.repeats.max(1) {
            let c0 = process_cpu_s();
            let cal_auto = calibrate(&ds, &auto_opts)?;
            let cpu_auto = process_cpu_s() - c0;
            if auto.as_ref().is_none_or(|(_, best)| cpu_auto < *best) {
                auto = Some((cal_auto.report.lensmodel.to_string(), cpu_auto));
            }
        }
        let (auto_model, auto_cpu) = auto.context("no auto run")?;
        let truth = Truth::load(&a.bench_dir.join("data").join(format!("{name}.truth.json"))).ok();
        let sc = truth.as_ref().map(|t| score(&ds, t, &cal.models));
        let m_cpu = if with_mrcal {
            mrcal_cpu_s(&a.bench_dir, &path, kind.mrcal_name(), warp, a.repeats)
        } else {
            None
        };
        let r = mrcal_reference(&a.bench_dir, name, kind.mrcal_name());
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let ours_d = sc
            .as_ref()
            .map_or(f64::NAN, |s| s.diff_fit_worst_observed_px);
        let mrcal_d = r
            .as_ref()
            .and_then(|r| r["diff_fit_worst_observed_px"].as_f64())
            .unwrap_or(f64::NAN);
        ours_pts.push(pt(cpu, ours_d, name));
        mrcal_pts.push(pt(m_cpu.unwrap_or(f64::NAN), mrcal_d, name));
        mrcal_by_ds.push((name.to_string(), m_cpu.unwrap_or(f64::NAN), mrcal_d));
        rows.push(serde_json::json!({"dataset": name, "model": kind.mrcal_name(), "ours_cpu_s": cpu,
            "mrcal_cpu_s": m_cpu, "auto_model": auto_model, "auto_cpu_s": auto_cpu,
            "ours_diff_obs_px": sc.as_ref().map(|s| s.diff_fit_worst_observed_px), "mrcal_diff_obs_px": r.as_ref().and_then(|r| r["diff_fit_worst_observed_px"].as_f64()),
            "outliers": cal.report.n_outliers}));
        println!(
            "| {name} | {} | {cpu:.3} | {} | {} | {auto_model} | {auto_cpu:.3} | {} | {} | {} | {} | {} | {} | {} | {} |",
            kind.mrcal_name(),
            f(m_cpu),
            f(m_cpu.map(|m| cpu / m)),
            f(m_cpu.map(|m| auto_cpu / m)),
            f(sc.as_ref().map(|s| s.diff_fit_worst_observed_px)),
            f(r.as_ref()
                .and_then(|r| r["diff_fit_worst_observed_px"].as_f64())),
            f(sc.as_ref().and_then(|s| s.rot_err_deg)),
            f(r.as_ref().and_then(|r| r["rot_err_deg"].as_f64())),
            f(sc.as_ref().and_then(|s| s.trans_err_mm)),
            f(r.as_ref().and_then(|r| r["trans_err_mm"].as_f64())),
            cal.report.n_outliers,
        );
    }
    solve.series(&format!("ours ({})", kind.mrcal_name()), false, ours_pts);
    solve.series("mrcal (reference)", true, mrcal_pts);
    out.curve(solve);
    out.data = serde_json::json!({"datasets": rows});
    if a.trade {
        trade(&a, &mrcal_by_ds, out)?;
    }
    if a.scaling {
        scaling(a.max_cameras, out)?;
    }
    Ok(())
}

fn trade(
    a: &BenchCalibArgs,
    mrcal_by_ds: &[(String, f64, f64)],
    out: &mut BenchResults,
) -> anyhow::Result<()> {
    println!(
        "\n# trade curves: held-out error per ladder model, and reduced budgets (fixed model)"
    );
    for name in a
        .datasets
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
    {
        let path = a.bench_dir.join("data").join(format!("{name}.json"));
        let ds = Dataset::load(&path)?;
        let truth = Truth::load(&a.bench_dir.join("data").join(format!("{name}.truth.json"))).ok();
        let (cal, cpu, _) = timed(
            &ds,
            &CalibrateOptions {
                uncertainty: false,
                ..Default::default()
            },
            1,
        )?;
        println!(
            "\n## {name} (auto: {} chosen, {cpu:.2} s total)",
            cal.report.lensmodel
        );
        println!("| model | params | held-out px | train px | fit s | cv s | within noise |");
        println!("|---|---|---|---|---|---|---|");
        let mut ladder = Curve::new(
            &format!("ladder-{name}"),
            &format!(
                "{name}: lens-model ladder (auto chose {})",
                cal.report.lensmodel
            ),
            "fit + cross-validation s",
            "held-out RMS px",
            true,
        );
        ladder.note = "Each model of the ladder: its cross-validated held-out error against what \
                       fitting and validating it cost; the train RMS beside (a gap = overfit)."
            .into();
        let cands = &cal.report.selection.candidates;
        ladder.series(
            "held-out",
            false,
            cands
                .iter()
                .map(|c| pt(c.fit_seconds + c.cv_seconds, c.heldout_rms_px, c.lensmodel))
                .collect(),
        );
        ladder.series(
            "train",
            false,
            cands
                .iter()
                .map(|c| pt(c.fit_seconds + c.cv_seconds, c.train_rms_px, c.lensmodel))
                .collect(),
        );
        out.curve(ladder);
        for c in &cal.report.selection.candidates {
            println!(
                "| {} | {} | {:.4} | {:.4} | {:.3} | {:.3} | {} |",
                c.lensmodel,
                c.n_params,
                c.heldout_rms_px,
                c.train_rms_px,
                c.fit_seconds,
                c.cv_seconds,
                c.within_noise
            );
        }
        println!("| budget | cpu s | diff obs px | RMS px | outliers |");
        println!("|---|---|---|---|---|");
        let mut budget = Curve::new(
            &format!("budget-{name}"),
            &format!("{name}: solver budgets ({})", cal.report.lensmodel),
            "solve CPU s (single thread)",
            "worst observed-region projection difference to truth, px",
            true,
        );
        budget.log_y = true;
        budget.note = "Reduced iteration and outlier-pass budgets of one fixed model; mrcal's \
                       solve of the timed comparison's model as the reference point."
            .into();
        let mut budget_pts = Vec::new();
        for (label, iters, passes) in [
            ("iters 5", 5, 6),
            ("iters 10", 10, 6),
            ("iters 100", 100, 6),
            ("outlier passes 1", 100, 1),
            ("outlier passes 0 (no rejection)", 100, 0),
        ] {
            let opts = CalibrateOptions {
                lens_model: Some(parallax_calib::LensModelKind::from_name(
                    cal.report.lensmodel,
                )?),
                lm: LmOptions {
                    max_iterations: iters,
                    ..Default::default()
                },
                max_outlier_passes: passes,
                outlier_rejection: passes > 0,
                uncertainty: false,
                ..Default::default()
            };
            let (c2, cpu2, _) = timed(&ds, &opts, 1)?;
            let d = truth
                .as_ref()
                .map(|t| score(&ds, t, &c2.models).diff_fit_worst_observed_px);
            budget_pts.push(pt(cpu2, d.unwrap_or(f64::NAN), label));
            println!(
                "| {label} | {cpu2:.3} | {} | {:.4} | {} |",
                d.map_or("-".into(), |d| format!("{d:.4}")),
                c2.report.rms_px,
                c2.report.n_outliers
            );
        }
        budget.series("ours", false, budget_pts);
        if let Some((_, m_cpu, m_d)) = mrcal_by_ds.iter().find(|m| m.0 == name) {
            budget.series("mrcal (reference)", true, vec![pt(*m_cpu, *m_d, "mrcal")]);
        }
        out.curve(budget);
    }
    Ok(())
}

fn scaling(max_cameras: usize, out: &mut BenchResults) -> anyhow::Result<()> {
    println!("\n# scaling: synthetic planar rigs, OPENCV4 truth and fit, 0.3 px noise, no uncertainty maps");
    println!("| cameras | frames | observations | corners | cpu s | wall s | peak RSS MiB | RMS px | focal err % |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut sc = Curve::new(
        "scaling",
        "solve time against problem size (synthetic planar rigs, OPENCV4)",
        "observed corners",
        "solve CPU s (single thread)",
        true,
    );
    sc.log_x = true;
    sc.log_y = true;
    sc.note = "Time, not accuracy: how the solve grows with cameras × frames.".into();
    let mut by_frames: Vec<(usize, Vec<super::bench_out::Pt>)> = vec![(40, vec![]), (200, vec![])];
    for cams in [8usize, 16, 32, 64]
        .into_iter()
        .filter(|&c| c <= max_cameras)
    {
        for frames in [40usize, 200] {
            let opt = SynthOptions {
                cameras: cams,
                grid_cols: 8.min(cams),
                frames,
                lens: Lens::new(
                    LensModelKind::OpenCv4,
                    vec![1400.0, 1400.0, 639.5, 479.5, -0.05, 0.01, 0.0, 0.0],
                )?,
                seed: cams as u64 * 1000 + frames as u64,
                ..Default::default()
            };
            let (ds, truth) = generate(&opt);
            let opts = CalibrateOptions {
                lens_model: Some(LensModelKind::OpenCv4),
                warp: WarpMode::Off,
                uncertainty: false,
                ..Default::default()
            };
            let (c0, t0) = (thread_cpu_s(), Instant::now());
            let cal = calibrate(&ds, &opts)?;
            let (cpu, wall) = (thread_cpu_s() - c0, t0.elapsed().as_secs_f64());
            let ferr = cal
                .models
                .iter()
                .zip(&truth.lenses)
                .map(|(m, t)| (m.lens.params[0] / t.params[0] - 1.0).abs() * 100.0)
                .fold(0.0, f64::max);
            if let Some(s) = by_frames.iter_mut().find(|s| s.0 == frames) {
                s.1.push(pt(ds.num_corners() as f64, cpu, format!("{cams} cameras")));
            }
            println!(
                "| {cams} | {} | {} | {} | {cpu:.2} | {wall:.2} | {:.0} | {:.4} | {ferr:.4} |",
                ds.frame_ids.len(),
                ds.observations.len(),
                ds.num_corners(),
                vm_hwm_mib(),
                cal.report.rms_px
            );
        }
    }
    for (frames, pts) in by_frames {
        sc.series(&format!("{frames} frames"), false, pts);
    }
    out.curve(sc);
    Ok(())
}
