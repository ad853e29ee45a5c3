//! `/metrics` in Prometheus text exposition format.

use std::fmt::Write;

use crate::capture::pipeline::PipelineStatus;
use crate::capture::SkewHistogram;

/// Renders the metrics of one status snapshot plus the skew histogram.
pub fn render(st: &PipelineStatus, skew: &SkewHistogram) -> String {
    let mut o = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, lines: Vec<(String, f64)>| {
        let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for (labels, v) in lines {
            let _ = writeln!(o, "{name}{labels} {v}");
        }
    };
    metric(
        "parallax_frames_total",
        "counter",
        "Frames received from cameras.",
        vec![(String::new(), st.frames_total as f64)],
    );
    let mut dropped: Vec<(String, f64)> = st
        .frames_dropped
        .iter()
        .map(|(k, v)| (format!("{{reason=\"{}\"}}", escape(k)), *v as f64))
        .collect();
    if dropped.is_empty() {
        dropped.push(("{reason=\"device\"}".into(), 0.0));
    }
    metric(
        "parallax_frames_dropped_total",
        "counter",
        "Frames lost, by reason.",
        dropped,
    );
    metric(
        "parallax_framesets_total",
        "counter",
        "Framesets closed, by completeness.",
        vec![
            ("{status=\"complete\"}".into(), st.framesets_complete as f64),
            (
                "{status=\"incomplete\"}".into(),
                st.framesets_incomplete as f64,
            ),
        ],
    );
    metric(
        "parallax_queue_depth",
        "gauge",
        "Items waiting in a pipeline queue.",
        vec![
            ("{queue=\"frames\"}".into(), st.frame_queue_depth as f64),
            ("{queue=\"writer\"}".into(), st.writer_queue_depth as f64),
        ],
    );
    metric(
        "parallax_queue_capacity",
        "gauge",
        "Capacity of a pipeline queue.",
        vec![
            ("{queue=\"frames\"}".into(), st.frame_queue_capacity as f64),
            ("{queue=\"writer\"}".into(), st.writer_queue_capacity as f64),
        ],
    );
    metric(
        "parallax_free_disk_bytes",
        "gauge",
        "Free bytes on the storage file system.",
        vec![(
            String::new(),
            st.free_disk_bytes.map_or(f64::NAN, |b| b as f64),
        )],
    );
    metric(
        "parallax_cameras_connected",
        "gauge",
        "Rig cameras currently connected.",
        vec![(String::new(), st.cameras_connected as f64)],
    );
    metric(
        "parallax_cameras",
        "gauge",
        "Cameras in the rig file.",
        vec![(String::new(), st.cameras.len() as f64)],
    );
    metric(
        "parallax_recording",
        "gauge",
        "1 while a session records.",
        vec![(
            String::new(),
            if st.recording.is_some() { 1.0 } else { 0.0 },
        )],
    );
    metric(
        "parallax_camera_clock_offset_seconds",
        "gauge",
        "Estimated host-minus-device clock offset.",
        st.cameras
            .iter()
            .filter_map(|c| {
                c.clock.map(|k| {
                    (
                        format!("{{camera=\"{}\"}}", escape(&c.id)),
                        k.offset_ns as f64 * 1e-9,
                    )
                })
            })
            .collect(),
    );
    metric(
        "parallax_camera_clock_drift_ppm",
        "gauge",
        "Estimated device clock rate error (positive = fast).",
        st.cameras
            .iter()
            .filter_map(|c| {
                c.clock.map(|k| {
                    (
                        format!("{{camera=\"{}\"}}", escape(&c.id)),
                        k.device_fast_ppm,
                    )
                })
            })
            .collect(),
    );
    let mut lat = Vec::new();
    if let (Some(p50), Some(p99)) = (st.latency_p50_ns, st.latency_p99_ns) {
        lat.push(("{quantile=\"0.5\"}".into(), p50 as f64 * 1e-9));
        lat.push(("{quantile=\"0.99\"}".into(), p99 as f64 * 1e-9));
    }
    metric(
        "parallax_trigger_to_frameset_seconds",
        "summary",
        "Host time from trigger to complete frameset (recent window).",
        lat,
    );
    o += &skew.to_prometheus(
        "parallax_frameset_skew_seconds",
        "Spread of exposure times within a frameset.",
    );
    o
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// Metrics of the live work: guidance (poses, worst σ, done) and drift (per-camera estimated
/// rotation, alerts).
pub fn render_live(st: &super::live::LiveStatus, rig: &parallax_core::Rig) -> String {
    let mut o = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, lines: Vec<(String, f64)>| {
        if lines.is_empty() {
            return;
        }
        let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for (labels, v) in lines {
            let _ = writeln!(o, "{name}{labels} {v}");
        }
    };
    let cam = |i: u32| -> String {
        let id = rig
            .cameras
            .get(i as usize)
            .map_or(i.to_string(), |c| c.id.clone());
        format!("{{camera=\"{}\"}}", escape(&id))
    };
    if let Some(g) = &st.calibration_guide {
        metric(
            "parallax_calibration_guide_poses",
            "gauge",
            "Board poses accepted by the live calibration guidance.",
            vec![(String::new(), g.poses as f64)],
        );
        metric(
            "parallax_calibration_guide_done",
            "gauge",
            "1 when every camera's worst projection sigma is below the target.",
            vec![(String::new(), if g.done { 1.0 } else { 0.0 })],
        );
        metric(
            "parallax_calibration_sigma_worst_px",
            "gauge",
            "Worst projection sigma over a camera's useful region, px.",
            g.cameras
                .iter()
                .filter_map(|c| Some((cam(c.camera as u32), c.sigma_worst_px?)))
                .collect(),
        );
    }
    if let Some(d) = &st.drift {
        metric(
            "parallax_drift_rotation_deg",
            "gauge",
            "Estimated rotation of a camera since its calibration (last checked frameset), deg.",
            d.last
                .iter()
                .flat_map(|s| &s.cameras)
                .filter_map(|c| Some((cam(c.camera), c.angle_deg?)))
                .collect(),
        );
        metric(
            "parallax_drift_alerts_total",
            "counter",
            "Cameras flagged as moved beyond their tolerance.",
            vec![(String::new(), d.alerts.len() as f64)],
        );
    }
    o
}
