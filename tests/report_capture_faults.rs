//! `parallax report` on a recording with faults: three simulated cameras record through the
//! live pipeline while `c1` is unplugged for 20 frames and found again. The Capture section
//! must list the unplug among the events (marked bad), count the framesets `c1` is missing
//! from, draw them red in the timeline (checked in the timeline's PNG beside the page), and
//! show the skew histogram and each camera's clock fit.

mod record_support;

use parallax::record::{ImageEncoding, SessionOptions};
use record_support::*;

/// Frames `c1` is down for (`[[sim.unplug]] down_frames`).
const DOWN_FRAMES: usize = 20;
/// The timeline's colours (`parallax_report::plot`): complete, and no frame.
const GREEN: [u8; 3] = [46, 160, 67];
const RED: [u8; 3] = [207, 34, 46];

fn count_colour(png: &[u8], rgb: [u8; 3]) -> usize {
    let dec = png::Decoder::new(std::io::Cursor::new(png));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0u8; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    let ch = info.color_type.samples();
    buf[..info.buffer_size()]
        .chunks_exact(ch)
        .filter(|p| p[..3] == rgb)
        .count()
}

#[test]
fn report_shows_an_unplug_in_the_events_and_the_timeline() {
    let tmp = TempDir::new("report-unplug");
    let sim = "seed = 1\ntrigger_latency_us = 100.0\ntrigger_jitter_us = 20.0\nhost_latency_us = 2000.0\nhost_jitter_us = 200.0";
    let unplug =
        format!("[[sim.unplug]]\ncamera = \"c1\"\nat_frame = 40\ndown_frames = {DOWN_FRAMES}\n");
    let (_, rig) = write_rig(tmp.path(), &rig_text(3, 96, 64, 30.0, sim, &unplug));
    let p = start(&rig, &tmp.path().join("sessions"), 5.0);
    p.start_recording(&SessionOptions {
        id: Some("u".into()),
        encoding: ImageEncoding::Raw,
        ..Default::default()
    })
    .unwrap();
    run_for(&p, 4.0);
    p.stop_recording().unwrap();
    drop(p);
    let dir = tmp.path().join("sessions/u");
    let out = tmp.path().join("r/report.html");
    let s = parallax_report::write_report(&dir, Some(&out)).unwrap();
    assert_eq!(
        s.stages,
        vec![(parallax_report::StageKind::Recording, ".".to_string())]
    );
    let html = std::fs::read_to_string(&out).unwrap();

    // The events table marks the unplug as bad, naming the camera.
    let events = &html[html.find("id=\"capture-events\"").expect("no events table")..];
    let events = &events[..events.find("</table>").unwrap()];
    assert!(
        events.contains("<td>✗ unplugged</td><td>camera=&quot;c1&quot;</td>"),
        "the unplug of c1 is not listed as a fault: {events}"
    );
    assert!(events.contains("replugged"), "the replug is not listed");

    // The timeline counts the framesets c1 is missing from, and draws them red.
    let tl = &html[html.find("id=\"capture-timeline\"").expect("no timeline")..];
    let tl = &tl[..tl.find("</figure>").unwrap()];
    let c1 = tl
        .split("<dt>c1</dt><dd>")
        .nth(1)
        .expect("no numbers for c1");
    let missing: usize = c1
        .split(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("c1: {}", &c1[..80.min(c1.len())]));
    assert!(
        missing + 1 >= DOWN_FRAMES,
        "c1 missing from {missing} framesets, down for {DOWN_FRAMES}"
    );
    for cam in ["c0", "c2"] {
        assert!(
            tl.contains(&format!("<dt>{cam}</dt><dd>0 missing from framesets")),
            "{cam} dropped nothing"
        );
    }
    let png = std::fs::read(s.plots_dir.join("capture-timeline.png")).unwrap();
    let (red, green) = (count_colour(&png, RED), count_colour(&png, GREEN));
    assert!(
        red > 0 && green > red,
        "timeline PNG: {red} red (dropped) and {green} green (complete) pixels"
    );
    for id in ["capture-skew", "capture-clock"] {
        assert!(html.contains(&format!("id=\"{id}\"")), "no `{id}` figure");
    }
    for cam in ["c0", "c1", "c2"] {
        assert!(
            html.contains(&format!("<dt>{cam}</dt><dd>host − device offset")),
            "no clock fit for {cam}"
        );
    }
}
