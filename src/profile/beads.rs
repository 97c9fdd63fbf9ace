//! The calibration's bead ledger: every bead pair the calibration found, what became of it and, for the
//! beads it used, how well the channel map and the disparity table reproduce it (stored in `profile.json`
//! as `summary.beads`; printed by `ckm calibration show --beads`, drawn in `map_error.png`).

use serde::{Deserialize, Serialize};

/// What became of a bead pair found in the middle plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BeadStatus {
    /// Used for the PSFs, the channel map and the tables.
    Used,
    /// Rejected: too close to the edge of a channel for a fit window.
    Edge,
    /// Rejected: a paired neighbour closer than the isolation distance.
    Crowded,
    /// Rejected: too bright for a single bead (an aggregate).
    Aggregate,
    /// Lost: fitted in both channels on fewer than half of the planes.
    Lost,
    /// Tracked, but without a position at the nominal focus in both channels (not a map fiducial).
    NoFocus,
}

impl BeadStatus {
    /// The name used in reports and in `profile.json`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Used => "used",
            Self::Edge => "edge",
            Self::Crowded => "crowded",
            Self::Aggregate => "aggregate",
            Self::Lost => "lost",
            Self::NoFocus => "no-focus",
        }
    }

    /// Every status, in the order of the pipeline's filters.
    pub const ALL: [BeadStatus; 6] = [
        Self::Used,
        Self::Edge,
        Self::Crowded,
        Self::Aggregate,
        Self::Lost,
        Self::NoFocus,
    ];
}

/// One bead pair of the calibration (positions in px of each channel's region, centre of the first pixel 0.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BeadEntry {
    /// What became of it.
    pub status: BeadStatus,
    /// Channel-1 position where it was found in the middle plane (px).
    pub p1_px: [f64; 2],
    /// Channel-2 position where it was found in the middle plane (px).
    pub p2_px: [f64; 2],
    /// Its `bead` index in `fiducials.csv` (tracked beads only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fiducial: Option<usize>,
    /// Planes on which both channels fitted it (0 for beads rejected before tracking).
    #[serde(default)]
    pub planes_tracked: usize,
    /// The focus map's leave-one-out error at this bead (nm): the distance between its channel-2 position and
    /// the prediction of the map fitted without it (map fiducials only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_loo_nm: Option<f64>,
    /// Whether the bead lies inside the hull of the other fiducials (its leave-one-out error interpolates;
    /// outside it extrapolates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_loo_interior: Option<bool>,
    /// The same leave-one-out error with a single global affine (nm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub affine_loo_nm: Option<f64>,
    /// RMS of table z − stage z over the usable range for this bead (nm; tracked beads only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_rms_nm: Option<f64>,
}

impl BeadEntry {
    /// A bead pair found at `p1`, `p2` (px) with `status` and nothing measured yet.
    pub fn found(status: BeadStatus, p1: (f64, f64), p2: (f64, f64)) -> Self {
        Self {
            status,
            p1_px: [p1.0, p1.1],
            p2_px: [p2.0, p2.1],
            fiducial: None,
            planes_tracked: 0,
            map_loo_nm: None,
            map_loo_interior: None,
            affine_loo_nm: None,
            z_rms_nm: None,
        }
    }
}

/// How many of `beads` have each status, in [`BeadStatus::ALL`] order.
pub fn status_counts(beads: &[BeadEntry]) -> [(BeadStatus, usize); 6] {
    BeadStatus::ALL.map(|s| (s, beads.iter().filter(|b| b.status == s).count()))
}
