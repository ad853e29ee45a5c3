//! The studio file: one rig file holding every camera of the studio with its nominal pose in
//! one studio frame, and a `[[host]]` table saying which cameras each capture host runs.
//!
//! ```toml
//! [studio]
//! id = "dome"
//! rig = "sim-dome-12.toml"        # relative to this file
//!
//! [[host]]
//! id = "h0"
//! cameras = ["dome00", "dome01", "dome02", "dome03"]
//! ```
//!
//! `sync` (optional, in `[studio]`) says what ties the hosts' frames together: `"studio-triggers"`
//! (the default: the studio fires every host's trigger at one studio time, and each host logs
//! the studio trigger ↔ its own trigger sequence) or `"trigger-box"` (one hardware trigger box
//! pulses every camera, and each host's rows carry the box's pulse sequence). Either way a host
//! part with neither (free-running or externally triggered cameras) is merged by studio time.
//!
//! Every rig camera is on exactly one host. Each host's daemon runs the host rig
//! ([`StudioFile::host_rig_toml`]): the studio rig restricted to its cameras, poses unchanged.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use parallax_core::Rig;
use serde::Deserialize;

use crate::{valid_id, StudioError};

/// Largest studio file read (a studio of hundreds of hosts is a few tens of kB).
const MAX_STUDIO_FILE_BYTES: u64 = 1 << 20;

/// One capture host.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HostSpec {
    pub id: String,
    /// Rig camera ids, in the studio rig's order.
    pub cameras: Vec<String>,
}

/// What ties the hosts' frames into one studio frameset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StudioSync {
    /// Studio software triggers: each host logs studio trigger ↔ its pipeline's trigger
    /// sequence (`studio-triggers.jsonl`).
    #[default]
    StudioTriggers,
    /// One trigger box for the studio: a row's `trigger_seq` is the box's pulse sequence,
    /// the same number on every host.
    TriggerBox,
}

/// A parsed, validated studio file.
#[derive(Clone, Debug)]
pub struct StudioFile {
    pub path: PathBuf,
    pub id: String,
    pub sync: StudioSync,
    /// The studio rig (every camera, poses in the studio frame).
    pub rig: Rig,
    pub hosts: Vec<HostSpec>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStudio {
    studio: RawHeader,
    host: Vec<RawHost>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHeader {
    id: String,
    rig: PathBuf,
    #[serde(default)]
    sync: StudioSync,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHost {
    id: String,
    cameras: Vec<String>,
}

impl StudioFile {
    /// Reads and validates a studio file and the rig file it names.
    pub fn load(path: &Path) -> Result<StudioFile, StudioError> {
        let (file, _) = parallax_core::limits::open_regular(path)
            .map_err(|e| StudioError::format(path.display(), e.to_string()))?;
        let bytes = parallax_core::limits::read_bounded(file, path, MAX_STUDIO_FILE_BYTES)
            .map_err(|e| StudioError::format(path.display(), e.to_string()))?;
        let text = String::from_utf8(bytes)
            .map_err(|_| StudioError::format(path.display(), "not UTF-8 text"))?;
        let raw: RawStudio = toml::from_str(&text)
            .map_err(|e| StudioError::format(path.display(), e.to_string()))?;
        let rig_path = match path.parent() {
            Some(p) => p.join(&raw.studio.rig),
            None => raw.studio.rig.clone(),
        };
        let rig = Rig::load(&rig_path)?;
        Self::from_parts(path, raw, rig)
    }

    /// Parses studio-file text against an already loaded rig (tests, generated studios).
    pub fn parse(text: &str, path: &Path, rig: Rig) -> Result<StudioFile, StudioError> {
        let raw: RawStudio =
            toml::from_str(text).map_err(|e| StudioError::format(path.display(), e.to_string()))?;
        Self::from_parts(path, raw, rig)
    }

    fn from_parts(path: &Path, raw: RawStudio, rig: Rig) -> Result<StudioFile, StudioError> {
        let bad = |what: String| StudioError::format(path.display(), what);
        if !valid_id(&raw.studio.id) {
            return Err(bad(format!(
                "[studio] id `{}`: want 1-64 of [A-Za-z0-9_-]",
                raw.studio.id
            )));
        }
        if raw.host.is_empty() {
            return Err(bad("no [[host]]".into()));
        }
        let mut owner: BTreeMap<&str, &str> = BTreeMap::new();
        let mut hosts = Vec::new();
        for (i, h) in raw.host.iter().enumerate() {
            if !valid_id(&h.id) {
                return Err(bad(format!(
                    "host[{i}] id `{}`: want 1-64 of [A-Za-z0-9_-]",
                    h.id
                )));
            }
            if raw.host[..i].iter().any(|o| o.id == h.id) {
                return Err(bad(format!("host[{i}]: id `{}` appears twice", h.id)));
            }
            if h.cameras.is_empty() {
                return Err(bad(format!("host `{}`: no cameras", h.id)));
            }
            for c in &h.cameras {
                if rig.camera(c).is_none() {
                    return Err(bad(format!(
                        "host `{}`: camera `{c}` is not in rig `{}` ({})",
                        h.id,
                        rig.id,
                        rig.path.display()
                    )));
                }
                if let Some(o) = owner.insert(c, &h.id) {
                    return Err(bad(format!(
                        "camera `{c}` is on host `{o}` and on host `{}`",
                        h.id
                    )));
                }
            }
            // Studio rig order, so every view of the studio lists cameras alike.
            let cameras = rig
                .cameras
                .iter()
                .filter(|c| h.cameras.contains(&c.id))
                .map(|c| c.id.clone())
                .collect();
            hosts.push(HostSpec {
                id: h.id.clone(),
                cameras,
            });
        }
        if let Some(c) = rig
            .cameras
            .iter()
            .find(|c| !owner.contains_key(c.id.as_str()))
        {
            return Err(bad(format!(
                "camera `{}` of rig `{}` is on no host",
                c.id, rig.id
            )));
        }
        Ok(StudioFile {
            path: path.to_path_buf(),
            id: raw.studio.id,
            sync: raw.studio.sync,
            rig,
            hosts,
        })
    }

    pub fn host(&self, id: &str) -> Option<&HostSpec> {
        self.hosts.iter().find(|h| h.id == id)
    }

    /// Host owning camera `camera`.
    pub fn host_of(&self, camera: &str) -> Option<&HostSpec> {
        self.hosts
            .iter()
            .find(|h| h.cameras.iter().any(|c| c == camera))
    }

    /// The rig file a host's daemon runs: the studio rig with only `host`'s cameras, rig id
    /// `<rig>@<host>`. Poses stay in the studio frame: when the camera defining the rig frame is
    /// on another host, the host rig's frame becomes `"free"` (defined by the poses).
    pub fn host_rig_toml(&self, host: &str) -> Result<String, StudioError> {
        let spec = self.host(host).ok_or_else(|| {
            StudioError::Invalid(format!("studio `{}`: no host `{host}`", self.id))
        })?;
        let where_ = self.rig.path.display().to_string();
        let mut doc: toml::Table = toml::from_str(&self.rig.source_toml)
            .map_err(|e| StudioError::format(&where_, e.to_string()))?;
        let frame_camera = match self.rig.rig_frame {
            parallax_core::rig::RigFrame::Camera(i) => {
                self.rig.cameras.get(i).map(|c| c.id.clone())
            }
            parallax_core::rig::RigFrame::Free => None,
        };
        let cams = doc
            .get_mut("camera")
            .and_then(|c| c.as_array_mut())
            .ok_or_else(|| StudioError::format(&where_, "no [[camera]] array"))?;
        cams.retain(|c| {
            c.get("id")
                .and_then(|v| v.as_str())
                .is_some_and(|id| spec.cameras.iter().any(|s| s == id))
        });
        let header = doc
            .get_mut("rig")
            .and_then(|r| r.as_table_mut())
            .ok_or_else(|| StudioError::format(&where_, "no [rig] table"))?;
        header.insert(
            "id".into(),
            toml::Value::String(format!("{}@{host}", self.rig.id)),
        );
        if let Some(fc) = frame_camera {
            if !spec.cameras.contains(&fc) {
                header.insert("rig_frame".into(), toml::Value::String("free".into()));
            }
        }
        let text =
            toml::to_string(&doc).map_err(|e| StudioError::format(&where_, e.to_string()))?;
        // The host rig must load like any rig file.
        Rig::parse(&text, format!("{where_}@{host}"))?;
        Ok(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dome() -> Rig {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../rigs/sim-dome-12.toml");
        Rig::load(p).unwrap()
    }

    const STUDIO: &str = r#"
[studio]
id = "dome"
rig = "sim-dome-12.toml"
[[host]]
id = "h0"
cameras = ["dome00", "dome01", "dome02", "dome03"]
[[host]]
id = "h1"
cameras = ["dome04", "dome05", "dome06", "dome07"]
[[host]]
id = "h2"
cameras = ["dome11", "dome10", "dome09", "dome08"]
"#;

    #[test]
    fn parses_and_splits_rig() {
        let s = StudioFile::parse(STUDIO, Path::new("s.toml"), dome()).unwrap();
        assert_eq!(s.hosts.len(), 3);
        // Studio rig order, whatever order the file lists.
        assert_eq!(s.hosts[2].cameras, ["dome08", "dome09", "dome10", "dome11"]);
        assert_eq!(s.host_of("dome05").unwrap().id, "h1");
        let text = s.host_rig_toml("h2").unwrap();
        let r = Rig::parse(&text, "h2.toml").unwrap();
        assert_eq!(r.id, "sim-dome-12@h2");
        assert_eq!(r.cameras.len(), 4);
        for c in &r.cameras {
            let full = s.rig.camera(&c.id).unwrap();
            assert_eq!(c.cam_from_rig, full.cam_from_rig, "{}", c.id);
        }
        assert!(s.host_rig_toml("nope").is_err());
    }

    #[test]
    fn loads_the_shipped_studio() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../rigs/studios/dome-3x4.toml");
        let s = StudioFile::load(&p).unwrap();
        assert_eq!(
            (s.id.as_str(), s.hosts.len(), s.rig.cameras.len()),
            ("dome", 3, 12)
        );
        let bad = std::env::temp_dir().join(format!("pxstudio-bad-{}.toml", std::process::id()));
        std::fs::write(
            &bad,
            "[studio]\nid = \"x\"\nrig = \"nope.toml\"\n[[host]]\nid = \"a\"\ncameras = [\"c\"]\n",
        )
        .unwrap();
        let e = StudioFile::load(&bad).unwrap_err().to_string();
        assert!(e.contains("nope.toml"), "{e}");
        std::fs::remove_file(&bad).unwrap();
    }

    #[test]
    fn refuses_bad_studios() {
        let cases = [
            (STUDIO.replace("\"dome11\", ", ""), "on no host"),
            (
                STUDIO.replace("dome11", "dome00"),
                "on host `h0` and on host `h2`",
            ),
            (STUDIO.replace("dome11", "nocam"), "not in rig"),
            (
                STUDIO.replace("id = \"h2\"", "id = \"h1\""),
                "appears twice",
            ),
            (STUDIO.replace("id = \"h2\"", "id = \"h.2\""), "want 1-64"),
            (
                STUDIO.replace("[[host]]\nid = \"h0\"", "[[host]]\nport = 1\nid = \"h0\""),
                "unknown field",
            ),
        ];
        for (text, want) in cases {
            let e = StudioFile::parse(&text, Path::new("s.toml"), dome())
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(want) && e.starts_with("s.toml"),
                "{e} (want {want})"
            );
        }
    }
}
