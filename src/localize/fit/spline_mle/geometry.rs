//! Where an emitter's image sits in each channel ([`ChannelGeometry`]) and the geometry of a calibration
//! profile ([`ProfileGeometry`]: lateral tables, piecewise-affine focus map, centring offset).

use super::MleError;
use crate::profile::map_model::ChannelMap;
use crate::profile::ztable::LateralTable;
use crate::profile::Profile;

/// One channel's image centre (px) and its Jacobian `[[∂px/∂x, ∂px/∂y, ∂px/∂z], [∂py/∂x, ∂py/∂y, ∂py/∂z]]`.
pub type Centre = ((f64, f64), [[f64; 3]; 2]);

/// Where an emitter's image sits in each channel.
pub trait ChannelGeometry: Send + Sync {
    /// Image centres `p_c` (px, in channel c's region, first pixel centre 0.5) of an emitter at reference
    /// position `(x, y)` px and depth `z` nm, with their Jacobians `[[∂px/∂x, ∂px/∂y, ∂px/∂z],
    /// [∂py/∂x, ∂py/∂y, ∂py/∂z]]` (z derivatives per nm).
    fn centres(&self, x: f64, y: f64, z: f64) -> [Centre; 2];
}

/// The geometry of a calibration profile: lateral tables and the piecewise-affine focus map.
#[derive(Debug, Clone)]
pub struct ProfileGeometry {
    pub(super) pixel_nm: f64,
    pub(super) lateral: [LateralTable; 2],
    pub(super) map: ChannelMap,
    pub(super) s1f: (f64, f64),
    pub(super) s2f: (f64, f64),
    /// Centring offset (px): the spline's reference point (the calibration beads' Gaussian-fit position)
    /// minus the true emitter position, i.e. the profile's `model_lateral_offset_nm` in pixels.
    pub(super) centring_px: (f64, f64),
}

impl ProfileGeometry {
    /// From a profile (its focus map, lateral tables, focus plane, predicted centring offset).
    ///
    /// # Errors
    /// Malformed map.
    pub fn new(profile: &Profile) -> Result<Self, MleError> {
        let map = profile
            .focus_map()
            .map_err(|e| MleError::Profile(e.to_string()))?;
        let zf = profile
            .z_nm
            .get(profile.maps.focus_plane)
            .copied()
            .ok_or_else(|| MleError::Profile("focus plane outside the z axis".into()))?;
        let lateral = profile.lateral.clone();
        let s1f = lateral[0].shift_px(zf);
        let s2f = lateral[1].shift_px(zf);
        let pixel_nm = profile.setup.pixel_size_nm;
        // The PSF stacks are registered on the beads' Gaussian-fit positions, which sit
        // `model_lateral_offset_nm` from the true positions; fitting the true position keeps spline-MLE tables
        // in the same coordinates as the Gaussian method's (which subtracts the same offset).
        let off = profile.summary.model_lateral_offset_nm.unwrap_or([0.0; 2]);
        Ok(Self {
            pixel_nm,
            lateral,
            map,
            s1f,
            s2f,
            centring_px: (off[0] / pixel_nm, off[1] / pixel_nm),
        })
    }
}

impl ChannelGeometry for ProfileGeometry {
    fn centres(&self, x: f64, y: f64, z: f64) -> [Centre; 2] {
        let (x, y) = (x + self.centring_px.0, y + self.centring_px.1);
        let (l1, l2) = (&self.lateral[0], &self.lateral[1]);
        let s1 = l1.shift_px(z);
        let d1 = (l1.x.deriv(z), l1.y.deriv(z));
        let s2 = l2.shift_px(z);
        let d2 = (l2.x.deriv(z), l2.y.deriv(z));
        let q = (x + self.s1f.0, y + self.s1f.1);
        let m = self.map.apply(q.0, q.1);
        let j = self.map.jacobian(q.0, q.1);
        [
            ((x + s1.0, y + s1.1), [[1.0, 0.0, d1.0], [0.0, 1.0, d1.1]]),
            (
                (m.x + s2.0 - self.s2f.0, m.y + s2.1 - self.s2f.1),
                [[j[0][0], j[0][1], d2.0], [j[1][0], j[1][1], d2.1]],
            ),
        ]
    }
}
