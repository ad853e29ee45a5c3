//! The command each demo stage records is the command that reproduces it. The demo runs its
//! stages as library calls; each one's command line is built from the stage's typed options
//! (`parallax::cli::{calibrate,rectify,recon}::command_line`,
//! `lightfield::disparity_command_line`) and recorded in the stage's output. Here
//! (1) every such command parses back, through the CLI a user runs, into exactly the options
//! it was built from, and (2) the demo's chain on a small rig (daemon recordings through the
//! HTTP API → calibrate → rectify → recon with removal → light field) is run once by the
//! library calls and once by running each recorded command: the same files, commands included,
//! and `parallax report` over the run shows every command as recorded (none reconstructed).

mod daemon_support;

use std::path::{Path, PathBuf};
use std::process::Command as Process;

use clap::Parser;
use parallax::cli::{Cli, Command};
use serde_json::Value;

fn parse(argv: &[String]) -> Command {
    Cli::try_parse_from(argv)
        .unwrap_or_else(|e| panic!("{}: {e}", parallax::cli::shell_line(argv)))
        .command
}

/// Options compare by their Debug text (every field, floats to the last digit).
fn same<T: std::fmt::Debug>(built: &T, parsed: &T, argv: &[String]) {
    assert_eq!(
        format!("{built:#?}"),
        format!("{parsed:#?}"),
        "`{}` does not parse back into its options",
        parallax::cli::shell_line(argv)
    );
}

#[test]
fn calibrate_commands_parse_back_into_their_options() {
    use parallax_calib::calibration::{CalibrateOptions, WarpMode};
    use parallax_calib::detect::CornerRefinement;
    use parallax_calib::stage::{CalibrateStageOptions, CalibrationInput};
    use parallax_calib::LensModelKind;
    let demo = CalibrateStageOptions {
        rig: Some("rigs/sim-planar-4x2.toml".into()),
        ..CalibrateStageOptions::recording("out/demo/sessions/calibration", "t.toml", "c")
    };
    let every_flag = CalibrateStageOptions {
        input: CalibrationInput::Images {
            dir: "dir with space".into(),
            target: "t.toml".into(),
            corner_refinement: CornerRefinement::Symmetry,
            focal_px: Some(1234.5678901234),
        },
        out: "o'ut".into(),
        rig: None,
        solve: CalibrateOptions {
            lens_model: Some(
                LensModelKind::from_name(
                    "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120",
                )
                .unwrap(),
            ),
            share_intrinsics: true,
            lock_intrinsics_core: true,
            lock_distortion: true,
            lock_extrinsics: true,
            warp: WarpMode::Off,
            use_rig_prior: false,
            outlier_rejection: false,
            cv_folds: 7,
            ..Default::default()
        },
    };
    let observations = CalibrateStageOptions {
        input: CalibrationInput::Observations("obs.json".into()),
        out: "c".into(),
        rig: None,
        solve: CalibrateOptions {
            lens_model: Some(LensModelKind::OpenCv8),
            warp: WarpMode::On,
            ..Default::default()
        },
    };
    for o in [demo, every_flag, observations] {
        let argv = parallax::cli::calibrate::command_line(&o).unwrap();
        let Command::Calibrate(a) = parse(&argv) else {
            panic!("not calibrate")
        };
        same(
            &o,
            &parallax::cli::calibrate::stage_options(&a).unwrap(),
            &argv,
        );
    }
    // An option no flag sets is refused, not dropped.
    let mut o = CalibrateStageOptions::recording("r", "t", "c");
    o.solve.uncertainty = false;
    assert!(parallax::cli::calibrate::command_line(&o).is_err());
}

#[test]
fn rectify_commands_parse_back_into_their_options() {
    use parallax_calib::detect::CornerRefinement;
    use parallax_calib::rectify::recording::RectifyOptions;
    let plain = RectifyOptions::new("cal", "rec", "out");
    let every_flag = RectifyOptions {
        target: Some("t.toml".into()),
        corner_refinement: CornerRefinement::Symmetry,
        truth: Some("truth.json".into()),
        downsample: 8,
        ..RectifyOptions::new("cal", "rec", "out")
    };
    for o in [plain, every_flag] {
        let argv = parallax::cli::rectify::command_line(&o).unwrap();
        let Command::Rectify(a) = parse(&argv) else {
            panic!("not rectify")
        };
        same(&o, &parallax::cli::rectify::options(&a), &argv);
    }
}

#[test]
fn recon_commands_parse_back_into_their_options() {
    use parallax_recon::budget::BudgetClock;
    use parallax_recon::dataset::Aabb;
    use parallax_recon::dynamic::{DynamicFill, DynamicOptions, MaskMethod};
    use parallax_recon::job::{
        InpainterChoice, ReconJobOptions, ReconMode, RemovalOptions, RenderPathOptions,
        RendererChoice,
    };
    use parallax_recon::recording::RecordingOptions;
    use parallax_recon::removal::{RemovalMode, RoundStart};
    let b = Aabb {
        min: [-0.123456789, -1.5, 2.0],
        max: [0.25, 0.0, 3.000000001],
    };
    let mut demo = ReconJobOptions::new(
        "out/recon",
        ReconMode::Removal(RemovalOptions {
            remove_box: Some(b),
            ..Default::default()
        }),
    );
    demo.train.steps = Some(900);
    demo.train.grid = Some(64);
    let demo_rec = RecordingOptions {
        depth_range_m: Some([0.5, 7.0]),
        width: Some(64),
        ..Default::default()
    };
    let mut every = ReconJobOptions::new(
        "o",
        ReconMode::Removal(RemovalOptions {
            remove_box: None,
            rounds: 3,
            multiview_check: true,
            round_start: RoundStart::Restart,
            mode: RemovalMode::AllViews,
        }),
    );
    every.train = parallax_recon::job::TrainOptions {
        grid: Some(40),
        steps: Some(12),
        time_budget_secs: Some(2.5),
        budget_clock: BudgetClock::Cpu,
        sh: Some(1),
        batch: 1000,
        pixel_jitter: true,
        render_subpixels: 3,
        lambda_dist: Some(0.0123),
        lambda_tv: Some(1e-4),
        step_ratio: Some(0.7),
        no_shrink: true,
    };
    every.inpainter = InpainterChoice::Onnx {
        model: "m.onnx".into(),
        runtime: Some("libort.so".into()),
    };
    every.renderer = RendererChoice::Gpu;
    every.render_path = Some(RenderPathOptions {
        frames: 5,
        through: Some(vec!["cam0/00000001".into(), "cam3/00000002".into()]),
    });
    let every_rec = RecordingOptions {
        framesets: Some((2, 5)),
        scene_box: Some(b),
        depth_range_m: None,
        width: None,
    };
    let mut dynamic = ReconJobOptions::new(
        "o",
        ReconMode::Dynamic {
            opts: DynamicOptions {
                fill: DynamicFill::Inpaint,
                method: MaskMethod::FieldResidual,
                ..Default::default()
            },
            naive: true,
        },
    );
    dynamic.inpainter = InpainterChoice::Telea;
    let one = RecordingOptions {
        framesets: Some((4, 4)),
        ..Default::default()
    };
    let field = ReconJobOptions::new("o", ReconMode::Field);
    for (rec, job) in [
        (demo_rec, demo),
        (every_rec, every),
        (one, dynamic),
        (RecordingOptions::default(), field),
    ] {
        let argv =
            parallax::cli::recon::command_line(Path::new("rec"), Path::new("cal"), &rec, &job)
                .unwrap();
        let Command::Recon(a) = parse(&argv) else {
            panic!("not recon")
        };
        assert_eq!(a.dataset, "rec");
        assert_eq!(a.calibration, Some(PathBuf::from("cal")));
        same(
            &rec,
            &parallax::cli::recon::recording_options(&a).unwrap(),
            &argv,
        );
        same(
            &job,
            &parallax::cli::recon::job_options(&a, None).unwrap(),
            &argv,
        );
    }
    let mut thresholds = DynamicOptions::default();
    thresholds.min_residual *= 2.0;
    let job = ReconJobOptions::new(
        "o",
        ReconMode::Dynamic {
            opts: thresholds,
            naive: false,
        },
    );
    assert!(parallax::cli::recon::command_line(
        Path::new("r"),
        Path::new("c"),
        &RecordingOptions::default(),
        &job
    )
    .is_err());
}

#[test]
fn lightfield_commands_parse_back_into_their_options() {
    use parallax_recon::lightfield::disparity::{Method, Partners};
    use parallax_recon::lightfield::stage::StageOptions;
    let demo = StageOptions {
        held_out: Some(1),
        depth_range_m: (0.5, 7.0),
        ..Default::default()
    };
    let every = StageOptions {
        method: Method::Bm,
        refine: false,
        partners: Partners::Line,
        depth_range_m: (0.8, 6.0),
        disparity_range: Some((-1.25, 3.5)),
        max_levels: Some(9),
        path_views: 0,
        held_out: None,
    };
    for (frame, o) in [(None, demo), (Some("00000003"), every)] {
        let argv = parallax::cli::lightfield::disparity_command_line(
            Path::new("rect"),
            frame,
            &o,
            Path::new("lf"),
        )
        .unwrap();
        let Command::Lightfield(parallax::cli::lightfield::LightfieldCommand::Disparity(a)) =
            parse(&argv)
        else {
            panic!("not lightfield disparity")
        };
        assert_eq!(a.frame.as_deref(), frame);
        assert_eq!(a.rectified, Some(PathBuf::from("rect")));
        same(
            &o,
            &parallax::cli::lightfield::disparity_stage_options(&a),
            &argv,
        );
    }
}

// ---------------------------------------------------------------------------------------
// The demo's chain, by library calls and by the commands they record.

/// Board poses of the calibration session: enough for a fixed-model solve of 4 cameras.
const POSES: usize = 8;
/// Framesets of the scene session: with every 8th view held out, each of the 4 cameras keeps
/// at least the 3 frames a temporal stack needs (`DynamicOptions::min_stack`).
const SCENE_FRAMESETS: usize = 6;
/// Two solves of the same detections agree to rounding (rayon may sum in another order).
const SAME_SOLVE_REL: f64 = 1e-9;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-stage-cmd-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `v` without the keys that hold times (they differ from run to run).
fn without_times(mut v: Value) -> Value {
    fn strip(v: &mut Value) {
        match v {
            Value::Object(m) => {
                m.retain(|k, _| {
                    !(k.ends_with("seconds")
                        || k.ends_with("_secs")
                        || k.ends_with("_ms")
                        || k == "t_s")
                });
                m.values_mut().for_each(strip);
            }
            Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    strip(&mut v);
    v
}

/// `a` and `b` hold the same keys and values, numbers within `rel` (relative) of each other.
fn assert_same(a: &Value, b: &Value, rel: f64, at: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let kx: Vec<&String> = x.keys().collect();
            let ky: Vec<&String> = y.keys().collect();
            assert_eq!(kx, ky, "{at}: keys differ");
            for (k, v) in x {
                assert_same(v, &y[k], rel, &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: lengths differ");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_same(p, q, rel, &format!("{at}[{i}]"));
            }
        }
        (Value::Number(p), Value::Number(q)) => {
            let (p, q) = (p.as_f64().unwrap(), q.as_f64().unwrap());
            let d = (p - q).abs();
            let tol = rel * p.abs().max(q.abs()).max(1e-300);
            assert!(d <= tol, "{at}: {p} vs {q} |d|={d:e} tol={tol:e}");
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

/// Same keys at every level (values may differ).
fn assert_same_shape(a: &Value, b: &Value, at: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let kx: Vec<&String> = x.keys().collect();
            let ky: Vec<&String> = y.keys().collect();
            assert_eq!(kx, ky, "{at}: keys differ");
            for (k, v) in x {
                assert_same_shape(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_same_shape(p, q, &format!("{at}[{i}]"));
            }
        }
        _ => {}
    }
}

/// Runs the stage `lib` (writing `out`) with `argv` declared as its command, moves its output
/// to `out`-lib, then runs `argv` itself with the `parallax` binary into `out`: the recorded
/// command must be `argv`, and `out` is written again by it. Returns the library's folder.
fn lib_then_cli(argv: &[String], out: &Path, lib: impl FnOnce()) -> PathBuf {
    {
        let _cmd = parallax_core::command::enter(argv.to_vec());
        lib();
    }
    let lib_out = out.with_file_name(format!(
        "{}-lib",
        out.file_name().unwrap().to_str().unwrap()
    ));
    std::fs::rename(out, &lib_out).unwrap();
    let o = Process::new(env!("CARGO_BIN_EXE_parallax"))
        .args(&argv[1..])
        .output()
        .expect("run parallax");
    assert!(
        o.status.success(),
        "the recorded command `{}` failed: {}",
        parallax::cli::shell_line(argv),
        String::from_utf8_lossy(&o.stderr)
    );
    lib_out
}

fn assert_command(file: &Path, argv: &[String]) {
    let v = read(file);
    assert_eq!(
        v["command"].as_str(),
        Some(parallax::cli::shell_line(argv).as_str()),
        "{}: the recorded command",
        file.display()
    );
}

#[test]
fn demo_stages_record_the_commands_that_reproduce_them() {
    use parallax::cli::daemon::{daemon_state, studio_options, SimFrames};
    use parallax::cli::demo::{record_session, LocalDaemon};
    use parallax_calib::rectify::recording::{rectify_recording, RectifyOptions};
    use parallax_calib::stage::{calibrate_stage, CalibrateStageOptions};
    use parallax_calib::LensModelKind;
    use parallax_recon::job::{reconstruct_recording, ReconJobOptions, ReconMode, RemovalOptions};
    use parallax_recon::lightfield::disparity::Method;
    use parallax_recon::lightfield::stage::{run_rectified_stage, StageOptions};
    use parallax_recon::recording::RecordingOptions;

    let dir = tmp("chain");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let target = root.join("calib/targets/checkerboard-11x8-40mm.toml");
    let rig_file = dir.join("rig.toml");
    let toml = daemon_support::small_array_toml("stagecmd", "SC", "");
    std::fs::write(&rig_file, &toml).unwrap();
    let rig = parallax_core::Rig::load(&rig_file).unwrap();

    // 1. The recordings, through the daemon's HTTP API as the demo makes them.
    let studio = studio_options(SimFrames::Studio, POSES, Some(&target)).unwrap();
    let state = daemon_state(
        rig.clone(),
        dir.join("sessions"),
        1.0,
        false,
        &studio,
        |_| Ok(None),
    )
    .unwrap();
    let daemon = LocalDaemon::start(state).unwrap();
    let addr = daemon.client.addr.clone();
    let cal_rec = record_session(&daemon.client, "cal", "calibration", POSES).unwrap();
    let scene = record_session(&daemon.client, "scene", "scene", SCENE_FRAMESETS).unwrap();
    daemon.shutdown().unwrap();
    for (rec, extra) in [(&cal_rec, " --calibration"), (&scene, "")] {
        let m = read(&rec.join("manifest.json"));
        let id = rec.file_name().unwrap().to_str().unwrap();
        assert_eq!(
            m["command"].as_str(),
            Some(format!("parallax ctl --addr {addr} record start --id {id}{extra}").as_str()),
            "{}: a recording made through the API records the `parallax ctl` request",
            rec.display()
        );
    }

    // 2. calibrate --session REC --target T --rig R (a fixed model: the solve, not the
    // ladder, is what this test is about).
    let cal = dir.join("calibration");
    let mut cal_opts = CalibrateStageOptions::recording(&cal_rec, &target, &cal);
    cal_opts.rig = Some(rig_file.clone());
    cal_opts.solve.lens_model = Some(LensModelKind::OpenCv8);
    let argv = parallax::cli::calibrate::command_line(&cal_opts).unwrap();
    let cal_lib = lib_then_cli(&argv, &cal, || {
        calibrate_stage(&cal_opts, &|_| {}).unwrap();
    });
    for f in ["calibration.json", "exports.json", "report/report.json"] {
        assert_same(
            &without_times(read(&cal.join(f))),
            &without_times(read(&cal_lib.join(f))),
            SAME_SOLVE_REL,
            f,
        );
    }
    assert_command(&cal.join("calibration.json"), &argv);
    assert_command(&cal_lib.join("calibration.json"), &argv);
    assert_eq!(
        read(&cal.join("calibration.json"))["cameras"]
            .as_array()
            .map(Vec::len),
        Some(daemon_support::CAMERAS)
    );

    // 3. rectify the scene recording, with the calibration session's truth for held-out
    // figures and at 1/4 size (the demo's light-field input).
    let rect = dir.join("rectified");
    let rect_opts = RectifyOptions {
        truth: Some(
            cal_rec
                .join(parallax_sim::session::studio::TRUTH_DIR)
                .join("truth.json"),
        ),
        downsample: 4,
        ..RectifyOptions::new(&cal, &scene, &rect)
    };
    let argv = parallax::cli::rectify::command_line(&rect_opts).unwrap();
    let rect_lib = lib_then_cli(&argv, &rect, || {
        rectify_recording(&rect_opts).unwrap();
    });
    let f = "rectification.json";
    assert_same(&read(&rect.join(f)), &read(&rect_lib.join(f)), 0.0, f);
    assert_command(&rect.join(f), &argv);

    // 4. recon --dataset REC --calibration CAL --remove-box … (few steps: the settings, not
    // the score, are compared; training's parallel sums may round differently).
    let recon = dir.join("recon");
    let (lo, hi) = parallax_sim::session::studio::removable_box_in_rig(&rig)
        .unwrap()
        .expect("the studio room has a removable object");
    let mut job = ReconJobOptions::new(
        &recon,
        ReconMode::Removal(RemovalOptions {
            remove_box: Some(parallax_recon::dataset::Aabb {
                min: lo.map(|v| v - 0.05),
                max: hi.map(|v| v + 0.05),
            }),
            ..Default::default()
        }),
    );
    job.train.steps = Some(8);
    job.train.grid = Some(12);
    let rec_opts = RecordingOptions {
        depth_range_m: Some([0.5, 7.0]),
        width: Some(64),
        ..Default::default()
    };
    let argv = parallax::cli::recon::command_line(&scene, &cal, &rec_opts, &job).unwrap();
    let recon_lib = lib_then_cli(&argv, &recon, || {
        reconstruct_recording(&scene, &cal, &rec_opts, &job, &|_| {}).unwrap();
    });
    let (m_cli, m_lib) = (
        read(&recon.join("metrics.json")),
        read(&recon_lib.join("metrics.json")),
    );
    assert_same_shape(&m_cli, &m_lib, "metrics.json");
    for k in [
        "mode",
        "inpainter",
        "removal_box",
        "steps",
        "rounds",
        "round_start",
        "renderer",
        "cameras",
        "command",
    ] {
        assert_eq!(m_cli.get(k), m_lib.get(k), "metrics.json `{k}`");
    }
    assert_command(&recon.join("metrics.json"), &argv);
    // The dynamic-object path sees the static array's framesets as per-camera temporal
    // stacks: every training frame of a camera in one stack, each masked by its median.
    {
        use parallax_recon::dynamic::{detect_dynamic, static_stacks, DynamicOptions, MaskMethod};
        let cams = parallax_calib::calibration::folder::CalibrationFolder::read(&cal)
            .unwrap()
            .cameras;
        let (ds, _) = parallax_recon::recording::load_recording(&scene, &cams, &rec_opts).unwrap();
        let stacks = static_stacks(&ds.train);
        assert_eq!(
            stacks.len(),
            daemon_support::CAMERAS,
            "one stack per camera"
        );
        for st in &stacks {
            let id = &ds.train[st[0]].camera_id;
            assert!(
                st.iter().all(|&i| ds.train[i].camera_id == *id),
                "a stack mixes cameras"
            );
            let of_camera = ds.train.iter().filter(|v| v.camera_id == *id).count();
            assert_eq!(
                st.len(),
                of_camera,
                "camera {id:?}: not all its frames in one stack"
            );
        }
        let dm = detect_dynamic(
            &ds,
            &DynamicOptions {
                method: MaskMethod::Temporal,
                ..Default::default()
            },
        );
        assert!(
            dm.method.iter().all(|m| *m == MaskMethod::Temporal),
            "every frame masked from its camera's temporal stack: {:?}",
            dm.method
        );
    }

    // 5. lightfield disparity --rectified RDIR … (the fast rung; two novel views).
    let lf = dir.join("lightfield");
    let lf_opts = StageOptions {
        method: Method::Bm,
        refine: false,
        depth_range_m: (0.5, 7.0),
        path_views: 2,
        ..Default::default()
    };
    let argv =
        parallax::cli::lightfield::disparity_command_line(&rect, None, &lf_opts, &lf).unwrap();
    let lf_lib = lib_then_cli(&argv, &lf, || {
        run_rectified_stage(&rect, None, &lf_opts, &lf).unwrap();
    });
    let f = "lightfield.json";
    assert_same(
        &without_times(read(&lf.join(f))),
        &without_times(read(&lf_lib.join(f))),
        0.0,
        f,
    );
    assert_command(&lf.join(f), &argv);

    // 6. The report over the run shows each stage's recorded command, none reconstructed.
    for d in [&cal_lib, &rect_lib, &recon_lib, &lf_lib] {
        std::fs::remove_dir_all(d).unwrap();
    }
    let html_path = dir.join("report.html");
    parallax_report::write_report(&dir, Some(&html_path)).unwrap();
    let html = std::fs::read_to_string(&html_path).unwrap();
    assert!(
        !html.contains("# reconstructed"),
        "a figure shows a reconstructed command: every stage here recorded its own"
    );
    for c in [
        "$ parallax ctl --addr",
        "$ parallax calibrate --session",
        "$ parallax rectify --calibration",
        "$ parallax recon --dataset",
        "$ parallax lightfield disparity --rectified",
    ] {
        assert!(html.contains(c), "the report shows no `{c} …`");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
