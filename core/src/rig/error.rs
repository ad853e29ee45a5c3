//! Rig-file errors. Every variant names the file, the 1-based line and the field, so a user can
//! jump straight to the mistake: `rigs/x.toml:14: [[camera]] #2 `translation_cm`: …`.

use std::fmt;

use thiserror::Error;

/// Where in a rig file something is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Loc {
    /// Path as given to [`super::Rig::load`] (or the name given to `parse`).
    pub path: String,
    /// 1-based line.
    pub line: usize,
    /// Enclosing table as written in the file (`[rig]`, `[[camera]] #2`), empty at top level.
    pub table: String,
}

impl fmt::Display for Loc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.table.is_empty() {
            write!(f, "{}:{}", self.path, self.line)
        } else {
            write!(f, "{}:{}: {}", self.path, self.line, self.table)
        }
    }
}

/// Why a rig file was rejected.
#[derive(Debug, Error)]
pub enum RigError {
    /// The file could not be read.
    #[error("{path}: cannot read rig file: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// TOML syntax error.
    #[error("{loc}: TOML syntax: {message}")]
    Syntax { loc: Loc, message: String },
    /// A key the schema does not know (typo, or a key from another section).
    #[error("{loc} `{field}`: unknown key; expected one of {expected}")]
    UnknownField {
        loc: Loc,
        field: String,
        expected: String,
    },
    /// A required key is absent.
    #[error("{loc} `{field}`: missing required key")]
    MissingField { loc: Loc, field: String },
    /// A unit the schema does not use: in the key (`translation_cm`) or in a string value
    /// (`"12 cm"`). Units live in key names, values are bare numbers.
    #[error("{loc} `{field}`: wrong unit: {hint}")]
    WrongUnit {
        loc: Loc,
        field: String,
        hint: String,
    },
    /// A value of the wrong type or shape.
    #[error("{loc} `{field}`: {message}")]
    BadValue {
        loc: Loc,
        field: String,
        message: String,
    },
    /// Two cameras with the same id.
    #[error("{loc} `id`: duplicate camera id `{id}` (first defined on line {first_line})")]
    DuplicateCameraId {
        loc: Loc,
        id: String,
        first_line: usize,
    },
    /// A pose tolerance without a nominal pose to be tolerant about.
    #[error("{loc} `tolerance`: camera `{camera}` gives a tolerance but no nominal `cam_from_rig`")]
    ToleranceWithoutPose { loc: Loc, camera: String },
    /// A device match by `/dev/videoN`, which changes with plug order.
    #[error(
        "{loc} `{field}`: camera `{camera}` is matched by `{value}`; /dev/videoN numbers change \
         with plug order and replugs. Match by `serial = \"…\"`, `by_id = \"/dev/v4l/by-id/…\"` \
         (see `ls -l /dev/v4l/by-id/`) or `ip = \"…\"`"
    )]
    DevVideo {
        loc: Loc,
        field: String,
        camera: String,
        value: String,
    },
    /// A semantic check failed (count of intrinsics, unknown camera in `[[sim.unplug]]`, …).
    #[error("{loc} `{field}`: {message}")]
    Invalid {
        loc: Loc,
        field: String,
        message: String,
    },
}

impl RigError {
    /// Location of the error, when it has one (all but `Io`).
    pub fn loc(&self) -> Option<&Loc> {
        match self {
            RigError::Io { .. } => None,
            RigError::Syntax { loc, .. }
            | RigError::UnknownField { loc, .. }
            | RigError::MissingField { loc, .. }
            | RigError::WrongUnit { loc, .. }
            | RigError::BadValue { loc, .. }
            | RigError::DuplicateCameraId { loc, .. }
            | RigError::ToleranceWithoutPose { loc, .. }
            | RigError::DevVideo { loc, .. }
            | RigError::Invalid { loc, .. } => Some(loc),
        }
    }
}
