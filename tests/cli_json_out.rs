//! Commands a script chains: with `--json` their stdout is one JSON document (logs and
//! warnings on stderr), and every command that writes a folder refuses a non-empty `--out`
//! without `--force`, leaving what was there untouched.

mod daemon_support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-cli-json-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(args)
        .output()
        .expect("run parallax")
}

fn ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(
        o.status.success(),
        "parallax {}: {}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// `parallax ARGS --json`: stdout must parse as one JSON value.
fn json(args: &[&str]) -> Value {
    let mut a = args.to_vec();
    a.push("--json");
    let o = ok(&a);
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "parallax {}: stdout is not JSON ({e}):\n{}",
            a.join(" "),
            String::from_utf8_lossy(&o.stdout)
        )
    })
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn chained_commands_print_json_and_refuse_a_non_empty_out() {
    let d = tmp("all");
    let rig = d.join("rig.toml");
    std::fs::write(&rig, daemon_support::small_array_toml("clijson", "CJ", "")).unwrap();
    let target = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/calib/targets/checkerboard-11x8-40mm.toml"
    );

    // The stages, each chained on the last one's output.
    let session = d.join("session");
    ok(&[
        "sim",
        "session",
        "--rig",
        s(&rig),
        "--out",
        s(&session),
        "--poses",
        "8",
        "--target",
        target,
    ]);
    let cal = d.join("cal");
    let c = json(&[
        "calibrate",
        "--observations",
        s(&session.join("observations.json")),
        "--lens-model",
        "LENSMODEL_OPENCV8",
        "--out",
        s(&cal),
    ]);
    assert_eq!(c["calibration"]["lensmodel"], "LENSMODEL_OPENCV8", "{c}");
    let rect = d.join("rect");
    let r = json(&[
        "rectify",
        "--calibration",
        s(&cal),
        "--images",
        s(&session),
        "--out",
        s(&rect),
    ]);
    assert_eq!(r["report"]["framesets"], 8, "{r}");
    // The light field of the rectified frames (the fast rung, a coarse search: the flags and
    // the report, not the maps, are what this test is about).
    let lfd = d.join("lf");
    let l = json(&[
        "lightfield",
        "disparity",
        "--rectified",
        s(&rect),
        "--method",
        "bm",
        "--no-refine",
        "--max-levels",
        "8",
        "--path-views",
        "1",
        "--out",
        s(&lfd),
    ]);
    assert_eq!(
        l["disparity"].as_array().map(Vec::len),
        Some(daemon_support::CAMERAS),
        "{l}"
    );
    assert_eq!(l["path"].as_array().map(Vec::len), Some(1), "{l}");
    let lfr = d.join("lf-render");
    let lr = json(&[
        "lightfield",
        "render",
        "--rectified",
        s(&rect),
        "--disparity",
        s(&lfd),
        // The array's centre: inside the cameras' outline (the ends of the middle row lie on
        // the outline of calibrated centres, where rounding may put them outside).
        "--pose",
        "0,0,0",
        "--out",
        s(&lfr),
    ]);
    assert_eq!(lr["views"].as_array().map(Vec::len), Some(1), "{lr}");
    assert!(
        lr["command"]
            .as_str()
            .is_some_and(|c| c.starts_with("parallax lightfield render --rectified")),
        "render.json records its command: {lr}"
    );
    // A scene dataset of the rig (one frameset at a quarter of its width).
    let sc = json(&[
        "sim",
        "scene",
        "--rig",
        s(&rig),
        "--framesets",
        "1",
        "--width",
        "80",
        "--out",
        s(&d.join("scene")),
    ]);
    assert!(sc["views"].as_u64().is_some_and(|n| n >= 1), "{sc}");
    assert!(
        Path::new(sc["transforms"].as_str().unwrap()).is_file(),
        "{sc}"
    );
    // One host's rig of a studio.
    let studio = concat!(env!("CARGO_MANIFEST_DIR"), "/rigs/studios/dome-3x4.toml");
    let host_rig = d.join("h0.toml");
    let h = json(&[
        "studio",
        "rig",
        "--studio",
        studio,
        "--host",
        "h0",
        "--out",
        s(&host_rig),
    ]);
    assert_eq!(h["cameras"].as_array().map(Vec::len), Some(4), "{h}");
    let recon = d.join("recon");
    let m = json(&[
        "recon",
        "--dataset",
        "procedural",
        "--size",
        "12",
        "--steps",
        "5",
        "--grid",
        "8",
        "--out",
        s(&recon),
    ]);
    assert_eq!(m["steps"], 5, "{m}");
    let phone = d.join("phone");
    let p = json(&[
        "sim",
        "phone",
        "--out",
        s(&phone),
        "--frames",
        "2",
        "--width",
        "256",
    ]);
    let ingested = d.join("ingested");
    let i = json(&[
        "ingest",
        "--format",
        "r3d",
        "--input",
        p["input"].as_str().unwrap(),
        "--out",
        s(&ingested),
    ]);
    assert_eq!(i["frames_ingested"], 2, "{i}");
    let storage = d.join("storage");
    let rec = json(&[
        "session",
        "record",
        "--rig",
        s(&rig),
        "--storage",
        s(&storage),
        "--id",
        "j",
        "--seconds",
        "0.5",
        "--speed",
        "5",
    ]);
    assert_eq!(rec["session_id"], "j", "{rec}");
    let chk = json(&["session", "check", "--dry-run", s(&storage.join("j"))]);
    assert!(chk.get("framesets_complete").is_some(), "{chk}");

    // Every command that writes a folder, pointed at one that holds a file.
    let full = d.join("full");
    std::fs::create_dir_all(&full).unwrap();
    let keep = full.join("keep.txt");
    std::fs::write(&keep, "mine").unwrap();
    let f = s(&full);
    let obs = session.join("observations.json");
    let recording = storage.join("j");
    let missing_manifest = d.join("no-such-studio.json");
    let cases: Vec<(&str, Vec<&str>)> = vec![
        (
            "calibrate",
            vec!["calibrate", "--observations", s(&obs), "--out", f],
        ),
        (
            "rectify",
            vec![
                "rectify",
                "--calibration",
                s(&cal),
                "--images",
                s(&session),
                "--out",
                f,
            ],
        ),
        (
            "recon",
            vec![
                "recon",
                "--dataset",
                "procedural",
                "--size",
                "12",
                "--steps",
                "5",
                "--out",
                f,
            ],
        ),
        (
            "sim session",
            vec![
                "sim",
                "session",
                "--rig",
                s(&rig),
                "--poses",
                "1",
                "--out",
                f,
            ],
        ),
        (
            "sim scene",
            vec![
                "sim",
                "scene",
                "--rig",
                s(&rig),
                "--framesets",
                "1",
                "--out",
                f,
            ],
        ),
        (
            "sim phone",
            vec!["sim", "phone", "--frames", "1", "--out", f],
        ),
        (
            "export",
            vec![
                "export",
                "--recording",
                s(&recording),
                "--calibration",
                s(&cal),
                "--format",
                "mrcal",
                "--out",
                f,
            ],
        ),
        (
            "ingest",
            vec![
                "ingest",
                "--format",
                "r3d",
                "--input",
                p["input"].as_str().unwrap(),
                "--out",
                f,
            ],
        ),
        (
            "lightfield disparity",
            vec![
                "lightfield",
                "disparity",
                "--rectified",
                s(&rect),
                "--method",
                "bm",
                "--out",
                f,
            ],
        ),
        (
            "lightfield render",
            vec![
                "lightfield",
                "render",
                "--rectified",
                s(&rect),
                "--disparity",
                s(&lfd),
                "--path",
                "1",
                "--out",
                f,
            ],
        ),
        (
            "studio gather",
            vec![
                "studio",
                "gather",
                "--studio",
                studio,
                "--manifest",
                s(&missing_manifest),
                "--out",
                f,
            ],
        ),
    ];
    for (name, args) in &cases {
        let o = run(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("not empty"),
            "{name}: a non-empty --out was not refused (status {:?}): {err}",
            o.status
        );
        let names: Vec<_> = std::fs::read_dir(&full).unwrap().collect();
        assert_eq!(names.len(), 1, "{name}: wrote into the refused folder");
        assert_eq!(std::fs::read_to_string(&keep).unwrap(), "mine", "{name}");
    }
    // A command whose `--out` is one file keeps an existing one.
    let o = run(&[
        "studio",
        "rig",
        "--studio",
        studio,
        "--host",
        "h1",
        "--out",
        s(&keep),
    ]);
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--force"),
        "studio rig overwrote an existing --out: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(std::fs::read_to_string(&keep).unwrap(), "mine");
    ok(&[
        "studio",
        "rig",
        "--studio",
        studio,
        "--host",
        "h1",
        "--out",
        s(&host_rig),
        "--force",
    ]);
    assert!(std::fs::read_to_string(&host_rig)
        .unwrap()
        .contains("dome04"));
    // `--force` writes into it.
    ok(&[
        "calibrate",
        "--observations",
        s(&obs),
        "--lens-model",
        "LENSMODEL_OPENCV8",
        "--out",
        f,
        "--force",
    ]);
    assert!(full.join("calibration.json").is_file() && keep.is_file());
    let _ = std::fs::remove_dir_all(&d);
}
