//! Which network a dataset feeds.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::DatasetError;

/// Which network a dataset feeds: the mapper (4 cross-views to a free-space map), the segmenter
/// (an image to per-pixel classes) or the planner (3-scale semantic maps and a target to an action).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// The cognitive mapper (thesis §3.2).
    Mapper,
    /// The semantic segmenter (thesis §3.3).
    Segmenter,
    /// The VIN cascade planner (thesis §4.3).
    Planner,
}

impl Kind {
    /// Every kind.
    pub const ALL: [Kind; 3] = [Kind::Mapper, Kind::Segmenter, Kind::Planner];

    /// The lower-case name ("mapper", "segmenter", "planner").
    pub fn name(self) -> &'static str {
        match self {
            Kind::Mapper => "mapper",
            Kind::Segmenter => "segmenter",
            Kind::Planner => "planner",
        }
    }

    /// A small number that keeps the kinds' random streams apart.
    pub(crate) fn id(self) -> u64 {
        match self {
            Kind::Mapper => 1,
            Kind::Segmenter => 2,
            Kind::Planner => 3,
        }
    }
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Kind {
    type Err = DatasetError;

    fn from_str(s: &str) -> Result<Kind, DatasetError> {
        Kind::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| DatasetError::UnknownKind(s.to_string()))
    }
}
