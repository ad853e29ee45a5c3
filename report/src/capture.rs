//! The capture section of a recording: framesets over time per camera (complete, stored but
//! flagged, dropped), the skew histogram, the events log, and each camera's clock offset and
//! drift against the host clock.

use std::collections::BTreeMap;

use parallax_capture::record::reader::SKIP_FLAGS;
use parallax_capture::record::{EventRecord, FrameRow, SessionReader};

use crate::html::{Content, Figure, Page};
use crate::plot::{self, FrameStatus};
use crate::{fmt, rel, ReportError, Stage};

/// Events listed one by one at most; beyond, they are counted by kind.
const MAX_EVENTS_LISTED: usize = 60;
/// Bins of the skew histogram.
const SKEW_BINS: usize = 30;
/// A camera needs this many frames for a clock fit (offset and slope, and a residual).
const MIN_CLOCK_FIT_FRAMES: usize = 3;

/// Least-squares `y ≈ a + b·x` over pairs (centred, so nanosecond magnitudes keep precision).
/// Returns (a at x = x₀ of the first pair, b, residuals).
fn fit_line(pairs: &[(i64, i64)]) -> Option<(f64, f64, Vec<f64>)> {
    if pairs.len() < MIN_CLOCK_FIT_FRAMES {
        return None;
    }
    let (x0, y0) = pairs[0];
    let xs: Vec<f64> = pairs.iter().map(|p| (p.0 - x0) as f64).collect();
    let ys: Vec<f64> = pairs.iter().map(|p| (p.1 - y0) as f64).collect();
    let n = xs.len() as f64;
    let mx = xs.iter().sum::<f64>() / n;
    let my = ys.iter().sum::<f64>() / n;
    let sxx: f64 = xs.iter().map(|x| (x - mx) * (x - mx)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let b = sxy / sxx;
    let a = my - b * mx;
    let res = xs.iter().zip(&ys).map(|(x, y)| y - (a + b * x)).collect();
    Some(((y0 - x0) as f64 + a, b, res))
}

fn event_line(e: &EventRecord) -> (String, String) {
    let v = serde_json::to_value(&e.event).unwrap_or_default();
    let kind = v["event"].as_str().unwrap_or("?").to_string();
    let mut rest: Vec<String> = v
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(k, _)| k.as_str() != "event")
        .map(|(k, x)| format!("{k}={x}"))
        .collect();
    rest.sort();
    (kind, rest.join(" "))
}

/// Adds the capture section of the recording `st`.
pub fn section(page: &mut Page, st: &Stage, _all: &[Stage]) -> Result<(), ReportError> {
    let reader = SessionReader::open(&st.dir).map_err(|e| ReportError::Format {
        path: st.dir.clone(),
        what: e.to_string(),
    })?;
    let m = reader.manifest().clone();
    let cams: Vec<String> = m.cameras.iter().map(|c| c.id.clone()).collect();
    let sets = reader.framesets();
    let cmd = crate::command_or(&serde_json::json!({ "command": m.command }), || {
        format!(
            "parallax session record --rig RIG.toml --out {}   (or `parallax ctl record start`, or `parallax sim … --via-capture`)",
            st.dir.display()
        )
    });
    let t_first = sets
        .values()
        .filter_map(|rows| rows.iter().map(|r| r.host_mono_ns).min())
        .min()
        .unwrap_or(0);
    let mut times = Vec::new();
    let mut status = Vec::new();
    let mut skews_ms = Vec::new();
    let (mut complete, mut incomplete) = (0usize, 0usize);
    let mut missing_per_cam = vec![0usize; cams.len()];
    let mut flagged_per_cam = vec![0usize; cams.len()];
    for rows in sets.values() {
        let t = rows.iter().map(|r| r.host_mono_ns).min().unwrap_or(t_first);
        times.push((t - t_first) as f64 * 1e-9);
        let s: Vec<FrameStatus> = cams
            .iter()
            .map(|c| match rows.iter().find(|r| &r.camera == c) {
                None => FrameStatus::Missing,
                Some(r) if r.flags & SKIP_FLAGS != 0 => FrameStatus::Flagged,
                Some(_) => FrameStatus::Ok,
            })
            .collect();
        for (k, x) in s.iter().enumerate() {
            match x {
                FrameStatus::Missing => missing_per_cam[k] += 1,
                FrameStatus::Flagged => flagged_per_cam[k] += 1,
                FrameStatus::Ok => {}
            }
        }
        if s.iter().all(|x| *x == FrameStatus::Ok) {
            complete += 1;
        } else {
            incomplete += 1;
        }
        status.push(s);
        if rows.len() >= 2 {
            let lo = rows.iter().map(|r| r.host_mono_ns).min().unwrap_or(0);
            let hi = rows.iter().map(|r| r.host_mono_ns).max().unwrap_or(0);
            skews_ms.push((hi - lo) as f64 * 1e-6);
        }
    }
    // Framesets whose index never appears were dropped whole.
    let whole_gaps = match (sets.keys().next(), sets.keys().last()) {
        (Some(a), Some(b)) => (b - a + 1) as usize - sets.len(),
        _ => 0,
    };
    let duration_s = times.last().copied().unwrap_or(0.0);
    page.section(
        "Capture",
        &st.rel,
        &format!(
            "recording `{}` ({:?}, rig {}): {} cameras, {} framesets over {:.1} s, {} complete, {} incomplete, {} frames stored",
            m.session_id,
            m.kind,
            m.rig_id,
            cams.len(),
            sets.len(),
            duration_s,
            complete,
            incomplete,
            reader.rows().len()
        ),
    );
    if let Some(r) = &m.stop_reason {
        page.note(&format!("stopped: {r}"), true);
    }
    if !times.is_empty() {
        let svg = plot::timeline("framesets over time", &cams, &times, &status, 900)?;
        let mut numbers = vec![
            (
                "framesets".into(),
                format!(
                    "{} ({complete} complete, {incomplete} incomplete)",
                    sets.len()
                ),
            ),
            (
                "whole framesets absent from frames.csv".into(),
                whole_gaps.to_string(),
            ),
        ];
        for (k, c) in cams.iter().enumerate() {
            let dropped = m.counts.frames_dropped.get(c).copied().unwrap_or(0);
            numbers.push((
                c.clone(),
                format!(
                    "{} missing from framesets, {} flagged, {} dropped by the recorder (manifest)",
                    missing_per_cam[k], flagged_per_cam[k], dropped
                ),
            ));
        }
        page.figure(Figure {
            id: "capture-timeline".into(),
            title: "Framesets per camera".into(),
            content: Content::Plot(svg),
            caption: "One cell per frameset (or time bin) and camera: green a good frame, orange \
                      a frame stored with an error/corrupt/incomplete flag, red no frame."
                .into(),
            sources: vec![rel(st, "frames.csv"), rel(st, "manifest.json")],
            command: cmd.clone(),
            numbers,
        });
    }
    if !skews_ms.is_empty() {
        let mut sorted = skews_ms.clone();
        sorted.sort_by(f64::total_cmp);
        let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
        let svg = plot::histogram(
            "frameset skew",
            "spread of host_mono_ns within a frameset, ms",
            &skews_ms,
            SKEW_BINS,
            plot::BLUE_C,
            (560, 320),
        )?;
        page.figure(Figure {
            id: "capture-skew".into(),
            title: "Skew between the cameras of a frameset".into(),
            content: Content::Plot(svg),
            caption: "Spread (latest − earliest) of the frames' host timestamps in each \
                      frameset with at least two frames."
                .into(),
            sources: vec![rel(st, "frames.csv")],
            command: cmd.clone(),
            numbers: vec![
                ("framesets".into(), skews_ms.len().to_string()),
                (
                    "median / p95 / max".into(),
                    format!(
                        "{} / {} / {} ms",
                        fmt(q(0.5), 3),
                        fmt(q(0.95), 3),
                        fmt(q(1.0), 3)
                    ),
                ),
            ],
        });
    }
    clock(page, st, &cams, reader.rows(), t_first, &cmd)?;
    events(page, st, &cmd)?;
    Ok(())
}

fn clock(
    page: &mut Page,
    st: &Stage,
    cams: &[String],
    rows: &[FrameRow],
    t_first: i64,
    cmd: &str,
) -> Result<(), ReportError> {
    let mut by_cam: BTreeMap<&str, Vec<(i64, i64)>> = BTreeMap::new();
    for r in rows.iter().filter(|r| r.device_ns != 0) {
        by_cam
            .entry(r.camera.as_str())
            .or_default()
            .push((r.device_ns, r.host_mono_ns));
    }
    let mut series = Vec::new();
    let mut numbers = Vec::new();
    for (k, c) in cams.iter().enumerate() {
        let Some(mut pairs) = by_cam.remove(c.as_str()) else {
            numbers.push((c.clone(), "no device timestamps".into()));
            continue;
        };
        pairs.sort();
        let Some((offset_ns, slope, res)) = fit_line(&pairs) else {
            numbers.push((
                c.clone(),
                format!("{} frames: too few for a fit", pairs.len()),
            ));
            continue;
        };
        let rms = (res.iter().map(|r| r * r).sum::<f64>() / res.len() as f64).sqrt();
        numbers.push((
            c.clone(),
            format!(
                "host − device offset {} ms at its first frame, drift {} ppm, residual RMS {} µs over {} frames",
                fmt(offset_ns * 1e-6, 3),
                fmt((slope - 1.0) * 1e6, 2),
                fmt(rms * 1e-3, 1),
                pairs.len()
            ),
        ));
        series.push(plot::Series {
            label: c.clone(),
            points: pairs
                .iter()
                .zip(&res)
                .map(|(p, r)| ((p.1 - t_first) as f64 * 1e-9, r * 1e-3))
                .collect(),
            color: plot::PALETTE[k % plot::PALETTE.len()],
            markers: false,
        });
    }
    if series.is_empty() {
        page.note("no device timestamps in frames.csv: no clock figure", false);
        return Ok(());
    }
    let svg = plot::line_chart(&plot::LineChart {
        title: "host clock − fitted device clock".into(),
        x_label: "time since the first frameset, s".into(),
        y_label: "residual µs".into(),
        series,
        log_y: false,
        hlines: vec![],
        size: (700, 340),
    })?;
    page.figure(Figure {
        id: "capture-clock".into(),
        title: "Clock offset and drift per camera".into(),
        content: Content::Plot(svg),
        caption: "Each camera's host_mono_ns fitted as offset + (1 + drift)·device_ns; the \
                  curves are what the line leaves (arrival jitter, clock steps)."
            .into(),
        sources: vec![rel(st, "frames.csv")],
        command: cmd.to_string(),
        numbers,
    });
    Ok(())
}

fn events(page: &mut Page, st: &Stage, cmd: &str) -> Result<(), ReportError> {
    let p = st.dir.join("events.jsonl");
    if !p.is_file() {
        page.note(&format!("{} is absent", rel(st, "events.jsonl")), false);
        return Ok(());
    }
    let text = parallax_core::limits::read_text(&p)?;
    let mut rows = Vec::new();
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    let mut t0 = None;
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let e: EventRecord = match serde_json::from_str(line) {
            Ok(e) => e,
            // A torn last line is what a crash leaves; `session check` cuts it.
            Err(_) if i + 1 == text.lines().count() => break,
            Err(e) => {
                return Err(ReportError::Format {
                    path: p.clone(),
                    what: format!("line {}: {e}", i + 1),
                })
            }
        };
        let t0v = *t0.get_or_insert(e.host_mono_ns);
        let (kind, rest) = event_line(&e);
        *counts.entry(kind.clone()).or_default() += 1;
        if rows.len() < MAX_EVENTS_LISTED {
            let bad = matches!(
                kind.as_str(),
                "unplugged" | "disk_full" | "error" | "dropped" | "sequence_gap" | "corrupt_frame"
            );
            rows.push(vec![
                format!("{:.3}", (e.host_mono_ns - t0v) as f64 * 1e-9),
                if bad { format!("✗ {kind}") } else { kind },
                rest,
            ]);
        }
    }
    let summary: Vec<String> = counts.iter().map(|(k, n)| format!("{k} ×{n}")).collect();
    page.table(
        "capture-events",
        &format!(
            "events ({}; {} from `{}`, first {MAX_EVENTS_LISTED} listed; command: {cmd})",
            summary.join(", "),
            counts.values().sum::<usize>(),
            rel(st, "events.jsonl")
        ),
        &["t s", "event", "details"],
        &rows,
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_fit_recovers_offset_and_drift() {
        // host = 5 ms + (1 + 20 ppm)·device, devices from 1 s on.
        let pairs: Vec<(i64, i64)> = (0..50)
            .map(|k| {
                let d = 1_000_000_000i64 + k * 33_000_000;
                (d, 5_000_000 + d + (d as f64 * 20e-6) as i64)
            })
            .collect();
        let (off, b, res) = fit_line(&pairs).unwrap();
        let want_off = 5_000_000.0 + 1e9 * 20e-6;
        assert!((off - want_off).abs() < 2.0, "offset {off} want {want_off}");
        assert!(
            ((b - 1.0) * 1e6 - 20.0).abs() < 1e-3,
            "drift {} ppm",
            (b - 1.0) * 1e6
        );
        assert!(res.iter().all(|r| r.abs() < 2.0));
        assert!(fit_line(&pairs[..2]).is_none());
    }
}
