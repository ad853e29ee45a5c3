//! One test per rig-file error case: each asserts the message names the file, the line and the
//! field, so a user can jump straight to the mistake.

use parallax_core::rig::{Rig, RigError};

/// A valid two-camera rig; tests break one thing at a time.
const BASE: &str = r#"[rig]
id = "t"
sync_tolerance_us = 100.0

[trigger]
source = "software"
rate_hz = 10.0

[[camera]]
id = "a"
backend = "sim"
serial = "S-A"
resolution = [640, 480]
pixel_format = "GREY8"
fps = 30.0
exposure_us = 1000.0
lens = { model = "LENSMODEL_PINHOLE", intrinsics = [500.0, 500.0, 319.5, 239.5] }

[[camera]]
id = "b"
backend = "sim"
serial = "S-B"
resolution = [640, 480]
pixel_format = "GREY8"
fps = 30.0
exposure_us = 1000.0
cam_from_rig = { rotation_deg = [0.0, 0.0, 0.0], translation_mm = [-120.0, 0.0, 0.0] }
tolerance = { rot_deg = 1.0, trans_mm = 2.0 }

[sim]
seed = 1
"#;

const FILE: &str = "rigs/broken-test.toml";

/// 1-based line of the first line containing `needle` in `text`.
fn line_of(text: &str, needle: &str) -> usize {
    text.lines()
        .position(|l| l.contains(needle))
        .unwrap_or_else(|| panic!("`{needle}` not in test text"))
        + 1
}

/// Parses `text`, expects an error, checks file, line and field appear in its message.
fn expect_error(text: &str, line: usize, field: &str) -> RigError {
    let err = match Rig::parse(text, FILE) {
        Ok(_) => panic!("expected an error at line {line} field `{field}`, parsed fine"),
        Err(e) => e,
    };
    let msg = err.to_string();
    println!("{msg}");
    let want = format!("{FILE}:{line}");
    assert!(msg.contains(&want), "message lacks `{want}`: {msg}");
    assert!(
        msg.contains(&format!("`{field}`")),
        "message lacks field `{field}`: {msg}"
    );
    err
}

fn replace(old: &str, new: &str) -> String {
    assert!(BASE.contains(old), "`{old}` not in BASE");
    BASE.replacen(old, new, 1)
}

#[test]
fn base_is_valid() {
    let rig = Rig::parse(BASE, FILE).expect("BASE parses");
    assert_eq!(rig.cameras.len(), 2);
}

#[test]
fn unknown_key() {
    let text = replace(
        "fps = 30.0\nexposure_us = 1000.0\ncam_from",
        "fps = 30.0\nfocus_mm = 3.0\nexposure_us = 1000.0\ncam_from",
    );
    let err = expect_error(&text, line_of(&text, "focus_mm"), "focus_mm");
    assert!(matches!(err, RigError::UnknownField { .. }), "{err:?}");
    assert!(
        err.to_string().contains("[[camera]] #2"),
        "names the table: {err}"
    );
}

#[test]
fn wrong_unit_in_key() {
    let text = replace("translation_mm = [-120.0", "translation_cm = [-12.0");
    let err = expect_error(&text, line_of(&text, "translation_cm"), "translation_cm");
    assert!(matches!(err, RigError::WrongUnit { .. }), "{err:?}");
    assert!(
        err.to_string().contains("`translation_mm`"),
        "suggests the right key: {err}"
    );
}

#[test]
fn wrong_unit_in_value() {
    let text = replace("exposure_us = 1000.0\nlens", "exposure_us = \"1 ms\"\nlens");
    let err = expect_error(&text, line_of(&text, "\"1 ms\""), "exposure_us");
    assert!(matches!(err, RigError::WrongUnit { .. }), "{err:?}");
}

#[test]
fn wrong_unit_in_inline_table_value() {
    let text = replace("trans_mm = 2.0", "trans_mm = \"2 mm\"");
    let err = expect_error(&text, line_of(&text, "\"2 mm\""), "trans_mm");
    assert!(matches!(err, RigError::WrongUnit { .. }), "{err:?}");
}

#[test]
fn duplicate_camera_id() {
    let text = replace("id = \"b\"", "id = \"a\"");
    let second = text
        .lines()
        .enumerate()
        .filter(|(_, l)| *l == "id = \"a\"")
        .nth(1)
        .map(|(i, _)| i + 1);
    let err = expect_error(&text, second.expect("two ids"), "id");
    match err {
        RigError::DuplicateCameraId { first_line, .. } => {
            assert_eq!(first_line, line_of(&text, "id = \"a\""))
        }
        e => panic!("{e:?}"),
    }
}

#[test]
fn tolerance_without_pose() {
    let text = replace(
        "cam_from_rig = { rotation_deg = [0.0, 0.0, 0.0], translation_mm = [-120.0, 0.0, 0.0] }\n",
        "",
    );
    let err = expect_error(&text, line_of(&text, "tolerance = "), "tolerance");
    assert!(
        matches!(err, RigError::ToleranceWithoutPose { .. }),
        "{err:?}"
    );
}

#[test]
fn dev_video_match() {
    let text = replace("serial = \"S-B\"", "by_id = \"/dev/video2\"");
    let err = expect_error(&text, line_of(&text, "/dev/video2"), "by_id");
    assert!(matches!(err, RigError::DevVideo { .. }), "{err:?}");
    assert!(
        err.to_string().contains("/dev/v4l/by-id/"),
        "says what to use: {err}"
    );
}

#[test]
fn dev_video_in_serial_match() {
    let text = replace("serial = \"S-A\"", "serial = \"/dev/video0\"");
    let err = expect_error(&text, line_of(&text, "/dev/video0"), "serial");
    assert!(matches!(err, RigError::DevVideo { .. }), "{err:?}");
}

#[test]
fn missing_required_field() {
    // Camera b without `fps`: reported at its [[camera]] header.
    let text = replace(
        "fps = 30.0\nexposure_us = 1000.0\ncam_from",
        "exposure_us = 1000.0\ncam_from",
    );
    let header = text
        .lines()
        .enumerate()
        .filter(|(_, l)| *l == "[[camera]]")
        .nth(1)
        .map(|(i, _)| i + 1);
    let err = expect_error(&text, header.expect("two cameras"), "fps");
    assert!(matches!(err, RigError::MissingField { .. }), "{err:?}");
}

#[test]
fn missing_device_match() {
    let text = replace("serial = \"S-A\"\n", "");
    let err = expect_error(&text, line_of(&text, "[[camera]]"), "serial | by_id | ip");
    assert!(matches!(err, RigError::MissingField { .. }), "{err:?}");
}

#[test]
fn unknown_lens_model() {
    let text = replace("LENSMODEL_PINHOLE", "LENSMODEL_FANCY");
    let err = expect_error(&text, line_of(&text, "FANCY"), "lens");
    assert!(
        err.to_string().contains("LENSMODEL_OPENCV8"),
        "lists known models: {err}"
    );
}

#[test]
fn wrong_intrinsics_count() {
    let text = replace("[500.0, 500.0, 319.5, 239.5]", "[500.0, 500.0, 319.5]");
    expect_error(&text, line_of(&text, "intrinsics"), "lens");
}

#[test]
fn unknown_enum_value() {
    let text = replace("pixel_format = \"GREY8\"", "pixel_format = \"GRAY8\"");
    let err = expect_error(&text, line_of(&text, "GRAY8"), "pixel_format");
    assert!(matches!(err, RigError::BadValue { .. }), "{err:?}");
}

#[test]
fn unplug_unknown_camera() {
    let text = format!("{BASE}\n[[sim.unplug]]\ncamera = \"zz\"\nat_frame = 3\ndown_frames = 2\n");
    expect_error(&text, line_of(&text, "camera = \"zz\""), "camera");
}

#[test]
fn rig_frame_camera_not_identity() {
    let text = replace("id = \"t\"\n", "id = \"t\"\nrig_frame = \"b\"\n");
    expect_error(&text, line_of(&text, "id = \"b\"") - 1, "cam_from_rig");
}

#[test]
fn exposure_longer_than_frame() {
    let text = replace("exposure_us = 1000.0\nlens", "exposure_us = 40000.0\nlens");
    expect_error(&text, line_of(&text, "40000.0"), "exposure_us");
}

#[test]
fn syntax_error() {
    let text = replace(
        "fps = 30.0\nexposure_us = 1000.0\nlens",
        "fps = = 30.0\nexposure_us = 1000.0\nlens",
    );
    let err = Rig::parse(&text, FILE).expect_err("syntax");
    assert!(matches!(err, RigError::Syntax { .. }), "{err:?}");
    let want = format!("{FILE}:{}", line_of(&text, "fps = ="));
    assert!(err.to_string().contains(&want), "{err}");
}

#[test]
fn load_names_the_file() {
    let dir = std::env::temp_dir().join(format!("parallax-rig-errors-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("bad.toml");
    let text = replace(
        "fps = 30.0\nexposure_us = 1000.0\ncam_from",
        "fpz = 30.0\nexposure_us = 1000.0\ncam_from",
    );
    std::fs::write(&path, &text).expect("write");
    let err = Rig::load(&path).expect_err("bad file");
    let msg = err.to_string();
    let want = format!("{}:{}", path.display(), line_of(&text, "fpz"));
    assert!(
        msg.contains(&want) && msg.contains("`fpz`"),
        "want `{want}` and `fpz`: {msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
    let missing = Rig::load(dir.join("nope.toml")).expect_err("missing file");
    assert!(matches!(missing, RigError::Io { .. }), "{missing:?}");
}

// Issue 13 case 5: values that used to validate and then hang or panic `session record`.

#[test]
fn trigger_rate_out_of_physical_range() {
    for bad in ["1e9", "1e-300", "nan", "inf"] {
        let text = replace("rate_hz = 10.0", &format!("rate_hz = {bad}"));
        expect_error(&text, line_of(&text, "rate_hz"), "rate_hz");
    }
}

#[test]
fn camera_fps_out_of_physical_range() {
    let text = BASE.replacen("fps = 30.0", "fps = 1e9", 1);
    expect_error(&text, line_of(&text, "fps = 1e9"), "fps");
}

#[test]
fn huge_resolution_refused() {
    for bad in ["[4000000000, 2]", "[20000, 20000]", "[16385, 1]"] {
        let text = BASE.replacen("resolution = [640, 480]", &format!("resolution = {bad}"), 1);
        expect_error(&text, line_of(&text, bad), "resolution");
    }
}

#[test]
fn non_finite_or_huge_pose_refused() {
    for (old, new) in [
        ("[-120.0, 0.0, 0.0]", "[nan, 0.0, 0.0]"),
        ("[-120.0, 0.0, 0.0]", "[1e300, 0.0, 0.0]"),
        (
            "rotation_deg = [0.0, 0.0, 0.0]",
            "rotation_deg = [0.0, inf, 0.0]",
        ),
    ] {
        let text = replace(old, new);
        expect_error(&text, line_of(&text, "cam_from_rig"), "cam_from_rig");
    }
}

#[test]
fn non_finite_gain_refused() {
    for bad in ["nan", "inf", "1e6"] {
        let text = BASE.replacen(
            "exposure_us = 1000.0\ncam_from_rig",
            &format!("exposure_us = 1000.0\ngain_db = {bad}\ncam_from_rig"),
            1,
        );
        expect_error(&text, line_of(&text, "gain_db"), "gain_db");
    }
}

#[test]
fn duplicate_serial_refused() {
    let text = replace("serial = \"S-B\"", "serial = \"S-A\"");
    let second = text
        .lines()
        .collect::<Vec<_>>()
        .iter()
        .rposition(|l| l.contains("serial = \"S-A\""))
        .unwrap()
        + 1;
    let e = expect_error(&text, second, "serial");
    assert!(e.to_string().contains("`a`"), "{e}");
}

#[test]
fn moving_object_needs_two_framesets() {
    let text = format!("{BASE}\n[sim.moving_object]\ncrossing_framesets = 1\n");
    expect_error(
        &text,
        line_of(&text, "crossing_framesets = 1"),
        "moving_object.crossing_framesets",
    );
}

#[test]
fn moving_object_unknown_key() {
    let text = format!("{BASE}moving_object = {{ crossing_frames = 4 }}\n");
    let err = expect_error(&text, line_of(&text, "crossing_frames"), "crossing_frames");
    assert!(matches!(err, RigError::UnknownField { .. }), "{err:?}");
    assert!(
        err.to_string().contains("crossing_framesets"),
        "names the key it takes: {err}"
    );
}

#[test]
fn moving_object_parses() {
    let rig = Rig::parse(
        &format!("{BASE}moving_object = {{ crossing_framesets = 6 }}\n"),
        FILE,
    )
    .unwrap();
    let m = rig.sim.as_ref().and_then(|s| s.moving_object);
    assert_eq!(m.map(|m| m.crossing_framesets), Some(6));
    let still = Rig::parse(BASE, FILE).unwrap();
    assert_eq!(still.sim.as_ref().and_then(|s| s.moving_object), None);
}
