//! `parallax recon --render-path N --path-views A,B`: cameras interpolated between dataset views
//! render colour, depth and opacity; the path's ends are the named views' cameras exactly, so
//! their renders equal the held-out renders byte for byte (training is seeded and deterministic).

use std::path::PathBuf;

use clap::Parser;
use parallax::cli::{run, Cli};

#[test]
fn path_ends_render_as_the_views_they_start_and_end_at() {
    let out: PathBuf =
        std::env::temp_dir().join(format!("parallax_render_path_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = out.display().to_string();
    let argv = [
        "parallax",
        "recon",
        "--dataset",
        "procedural",
        "--size",
        "24",
        "--grid",
        "24",
        "--steps",
        "60",
        "--batch",
        "1024",
        "--render-path",
        "4",
        "--path-views",
        "test_000,test_003",
        "--out",
        &o,
    ];
    run(Cli::try_parse_from(argv).unwrap()).unwrap();
    let read = |p: PathBuf| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    for suffix in ["", "_depth", "_opacity"] {
        assert_eq!(
            read(out.join(format!("path/0000{suffix}.png"))),
            read(out.join(format!("renders/test_000{suffix}.png"))),
            "first path frame{suffix} differs from test_000's render"
        );
        assert_eq!(
            read(out.join(format!("path/0003{suffix}.png"))),
            read(out.join(format!("renders/test_003{suffix}.png"))),
            "last path frame{suffix} differs from test_003's render"
        );
    }
    // In-between frames are new viewpoints.
    let mid = read(out.join("path/0001.png"));
    assert_ne!(mid, read(out.join("path/0000.png")));
    assert_ne!(mid, read(out.join("path/0003.png")));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["path"]["frames"], 4, "{m}");
    // A name that is not in the dataset is refused by name.
    let argv = [
        "parallax",
        "recon",
        "--dataset",
        "procedural",
        "--size",
        "24",
        "--grid",
        "24",
        "--steps",
        "10",
        "--render-path",
        "3",
        "--path-views",
        "test_000,nope",
        "--out",
        &o,
        // The first run's folder: the refusal to write into it is not what is tested here.
        "--force",
    ];
    let err = run(Cli::try_parse_from(argv).unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope"), "{err}");
    let _ = std::fs::remove_dir_all(&out);
}
