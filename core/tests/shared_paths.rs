//! Issue 13 case 12: shared data is found beside the checkout (`<workspace>/../shared`), never
//! at one machine's absolute path, so a clean clone elsewhere runs the same tests.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().to_string();
        if p.is_dir() {
            if name != "target" && !name.starts_with('.') {
                rust_files(&p, out);
            }
        } else if name.ends_with(".rs") {
            out.push(p);
        }
    }
}

#[test]
fn shared_dir_is_beside_the_workspace() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    if std::env::var_os(parallax_core::SHARED_DIR_ENV).is_none() {
        let want = root.join("../shared");
        assert_eq!(
            parallax_core::shared_dir().components().collect::<Vec<_>>(),
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../shared")
                .components()
                .collect::<Vec<_>>()
        );
        if let (Ok(a), Ok(b)) = (
            parallax_core::shared_dir().canonicalize(),
            want.canonicalize(),
        ) {
            assert_eq!(a, b);
        }
    }
}

#[test]
fn no_source_names_an_absolute_shared_path() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut files = Vec::new();
    rust_files(&root, &mut files);
    assert!(files.len() > 50, "walked {} files", files.len());
    // Built at run time so this file does not match itself.
    let needle = ["\"/", "work/shared"].concat();
    let hits: Vec<String> = files
        .iter()
        .filter(|f| std::fs::read_to_string(f).is_ok_and(|t| t.contains(&needle)))
        .map(|f| f.display().to_string())
        .collect();
    assert!(hits.is_empty(), "absolute shared-data paths in {hits:?}");
}
