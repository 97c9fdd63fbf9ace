//! The map from channel-1 to channel-2 coordinates the simulator images through: an affine part plus a smooth
//! non-linear distortion, so that a global affine cannot register the simulated channels.

use serde::{Deserialize, Serialize};

use crate::util::geometry::Affine2;

/// Map from channel-1 coordinates to channel-2 coordinates (both nm in their own region, pixel (r, c) covering
/// `[c·p, (c+1)·p) × [r·p, (r+1)·p)`): `T(r) = A·r + D(r)` with `D` a smooth distortion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelTransform {
    /// Affine part (nm → nm).
    pub affine: Affine2,
    /// Distortion amplitude at the field corner (px): a radial (barrel) term plus a quadratic `(u² − v², 2uv)`
    /// term about the field centre.
    pub distortion_px: f64,
    /// Field centre (nm) about which the distortion is defined.
    pub centre_nm: (f64, f64),
    /// Field half-diagonal (nm) that normalises the distortion.
    pub radius_nm: f64,
    /// Pixel size (nm) to convert the distortion amplitude.
    pub pixel_nm: f64,
}

impl ChannelTransform {
    /// The identity transform for a field of `width_nm × height_nm`.
    pub fn identity(width_nm: f64, height_nm: f64, pixel_nm: f64) -> Self {
        Self {
            affine: Affine2::identity(),
            distortion_px: 0.0,
            centre_nm: (width_nm / 2.0, height_nm / 2.0),
            radius_nm: 0.5 * (width_nm * width_nm + height_nm * height_nm).sqrt(),
            pixel_nm,
        }
    }

    /// A transform from its parts: rotation (deg) and scale about the field centre, shear, shift (px) and
    /// distortion amplitude (px).
    #[allow(clippy::too_many_arguments)]
    pub fn from_parts(
        width_nm: f64,
        height_nm: f64,
        pixel_nm: f64,
        rotation_deg: f64,
        scale: f64,
        shear: f64,
        shift_px: (f64, f64),
        distortion_px: f64,
    ) -> Self {
        let mut t = Self::identity(width_nm, height_nm, pixel_nm);
        let (cx, cy) = t.centre_nm;
        // About the centre: r' = c + L·(r − c) + shift.
        let l = Affine2::from_parts(rotation_deg.to_radians(), scale, shear, 0.0, 0.0);
        let (lx, ly) = l.apply(cx, cy);
        let mut m = l.m;
        m[0][2] = cx - lx + shift_px.0 * pixel_nm;
        m[1][2] = cy - ly + shift_px.1 * pixel_nm;
        t.affine = Affine2 { m };
        t.distortion_px = distortion_px;
        t
    }

    /// Apply the transform (nm → nm).
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let (ax, ay) = self.affine.apply(x, y);
        if self.distortion_px == 0.0 {
            return (ax, ay);
        }
        let u = (x - self.centre_nm.0) / self.radius_nm;
        let v = (y - self.centre_nm.1) / self.radius_nm;
        let r2 = u * u + v * v;
        // At the corner (r = 1) the radial term has magnitude 1 and the quadratic term ≤ 1; scale by 1/2.
        let k = 0.5 * self.distortion_px * self.pixel_nm;
        (
            ax + k * (u * r2 + (u * u - v * v)),
            ay + k * (v * r2 + 2.0 * u * v),
        )
    }

    /// Control points of the transform on an `n × n` grid over a `width_px × height_px` channel of
    /// `pixel_nm` pixels (corners included, `n` ≥ 2): `[channel-1 points, their images in channel 2]`, both px,
    /// row by row.
    pub fn control_points_px(
        &self,
        width_px: usize,
        height_px: usize,
        pixel_nm: f64,
        n: usize,
    ) -> [Vec<(f64, f64)>; 2] {
        let pix = pixel_nm;
        let mut src = Vec::with_capacity(n * n);
        let mut dst = Vec::with_capacity(n * n);
        for i in 0..n {
            for j in 0..n {
                let x = width_px as f64 * j as f64 / (n - 1) as f64;
                let y = height_px as f64 * i as f64 / (n - 1) as f64;
                let (u, v) = self.apply(x * pix, y * pix);
                src.push((x, y));
                dst.push((u / pix, v / pix));
            }
        }
        [src, dst]
    }

    /// The default transform of the simulator: rotation 0.4°, scale 1.006, shear 0.001, shift (1.3, −0.8) px,
    /// distortion 0.3 px.
    pub fn simulator_default(width_nm: f64, height_nm: f64, pixel_nm: f64) -> Self {
        Self::from_parts(
            width_nm,
            height_nm,
            pixel_nm,
            0.4,
            1.006,
            0.001,
            (1.3, -0.8),
            0.3,
        )
    }
}

/// Inverse of the channel transform (nm → nm) by fixed-point iteration on the distortion.
pub(super) fn inverse_transform(t: &ChannelTransform, x: f64, y: f64) -> Option<(f64, f64)> {
    let inv = t.affine.inverse()?;
    let mut q = inv.apply(x, y);
    for _ in 0..8 {
        let (fx, fy) = t.apply(q.0, q.1);
        let (dx, dy) = inv.apply_linear(x - fx, y - fy);
        q = (q.0 + dx, q.1 + dy);
    }
    Some(q)
}
