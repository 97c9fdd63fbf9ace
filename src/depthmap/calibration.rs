//! What the depth sweep needs from a calibration (thesis §2.7.1 items 1–2): the PSF of each channel and the
//! channel map at every usable plane, channel 1's cubic-mask translation, and their interpolation between
//! planes.

use ndarray::Array2;

use crate::depthmap::{param, DepthError};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::{model_psf_stacks, ChannelTransform};
use crate::profile::channel_map::PiecewiseAffine;
use crate::profile::Profile;

/// What the depth sweep needs from a calibration: per-plane PSFs and channel maps (thesis §2.7.1 items 1–2).
#[derive(Debug, Clone)]
pub struct DepthCalibration {
    /// Depth of each usable plane (nm, calibration z, strictly increasing).
    pub z_nm: Vec<f64>,
    /// PSF of each channel at each plane (rows = y, cols = x, unit sum).
    pub psf: [Vec<Array2<f32>>; 2],
    /// Zero-shift origin (row, col; px, centre of first pixel 0.5) inside each channel's PSF window.
    pub origin_px: [(f64, f64); 2],
    /// Per plane: channel-1 px at that plane → channel-2 px at that plane.
    pub maps: Vec<PiecewiseAffine>,
    /// Per plane: channel 1's cubic-mask translation relative to its reference frame (x, y px).
    pub shift1_px: Vec<(f64, f64)>,
    /// Focal plane (turning point) of each channel (nm, calibration z).
    pub focus_nm: [f64; 2],
    /// Channel region size (rows, cols) px.
    pub channel_shape: (usize, usize),
}

impl DepthCalibration {
    /// The usable planes of a calibration profile: PSFs finite in both channels and a plane map present.
    ///
    /// # Errors
    /// Fewer than 2 usable planes, inconsistent PSF sizes or a malformed plane map.
    pub fn from_profile(p: &Profile) -> Result<DepthCalibration, DepthError> {
        let np = p.z_nm.len();
        if p.psf_stacks.len() != 2 || p.psf_stacks.iter().any(|s| s.len() != np) {
            return Err(DepthError::Calibration(
                "profile has no PSF stacks for every plane (load it with Profile::load)".into(),
            ));
        }
        if p.plane_maps.len() != np {
            return Err(DepthError::Calibration(format!(
                "plane_maps.json has {} planes, profile has {np}",
                p.plane_maps.len()
            )));
        }
        let mut order: Vec<usize> = (0..np).collect();
        order.sort_by(|&a, &b| p.z_nm[a].total_cmp(&p.z_nm[b]));
        let mut cal = DepthCalibration {
            z_nm: Vec::new(),
            psf: [Vec::new(), Vec::new()],
            origin_px: p.psf.origin_px,
            maps: Vec::new(),
            shift1_px: Vec::new(),
            focus_nm: p.summary.channel_focus_nm,
            channel_shape: (p.rects[0].height, p.rects[0].width),
        };
        for k in order {
            let finite = |c: usize| {
                p.psf_stacks[c][k].iter().all(|v| v.is_finite()) && p.psf_stacks[c][k].sum() > 0.0
            };
            let Some(parts) = &p.plane_maps[k] else {
                continue;
            };
            if !(finite(0) && finite(1)) {
                continue;
            }
            if cal.z_nm.last().is_some_and(|&z| z >= p.z_nm[k]) {
                continue;
            }
            let map = PiecewiseAffine::from_parts(parts.clone())
                .map_err(|e| DepthError::Calibration(format!("plane {k} map: {e}")))?;
            cal.z_nm.push(p.z_nm[k]);
            cal.psf[0].push(p.psf_stacks[0][k].clone());
            cal.psf[1].push(p.psf_stacks[1][k].clone());
            cal.maps.push(map);
            cal.shift1_px.push(p.lateral[0].shift_px(p.z_nm[k]));
        }
        cal.validate()?;
        Ok(cal)
    }
    /// A calibration computed from the simulator's PSF model and a known channel transform (for benchmarks
    /// and tests that must not depend on `calibrate`): PSFs rendered at `z_nm` with the emitter at the window
    /// centre (so no lateral shift table is needed), maps fitted to the transform on a 9×9 grid of points.
    ///
    /// # Errors
    /// PSF model errors, fewer than 2 depths, an even or too small window.
    pub fn from_model(
        setup: &Setup,
        transform: &ChannelTransform,
        channel_px: (usize, usize),
        z_nm: &[f64],
        window_px: usize,
    ) -> Result<DepthCalibration, DepthError> {
        if window_px < 9 || window_px.is_multiple_of(2) {
            return param("window_px", format!("must be odd and ≥ 9, got {window_px}"));
        }
        let (w, h) = channel_px;
        let psf = model_psf_stacks(setup, transform, z_nm, window_px)
            .map_err(|e| DepthError::Calibration(e.to_string()))?;
        let [src, dst] = transform.control_points_px(w, h, setup.pixel_size_nm, 9);
        let map = PiecewiseAffine::fit(&src, &dst)
            .map_err(|e| DepthError::Calibration(format!("channel map: {e}")))?;
        let half = window_px as f64 / 2.0;
        let cal = DepthCalibration {
            z_nm: z_nm.to_vec(),
            psf,
            origin_px: [(half, half), (half, half)],
            maps: vec![map; z_nm.len()],
            shift1_px: vec![(0.0, 0.0); z_nm.len()],
            focus_nm: [
                setup.channels[0].focus_offset_nm,
                setup.channels[1].focus_offset_nm,
            ],
            channel_shape: (h, w),
        };
        cal.validate()?;
        Ok(cal)
    }

    fn validate(&self) -> Result<(), DepthError> {
        let n = self.z_nm.len();
        if n < 2 {
            return Err(DepthError::Calibration(format!(
                "{n} usable planes (finite PSFs in both channels and a channel map); need ≥ 2"
            )));
        }
        if self.z_nm.windows(2).any(|w| w[1] <= w[0]) {
            return Err(DepthError::Calibration(
                "plane depths must be strictly increasing".into(),
            ));
        }
        if self.psf.iter().any(|s| s.len() != n)
            || self.maps.len() != n
            || self.shift1_px.len() != n
        {
            return Err(DepthError::Calibration(
                "PSFs, maps and shifts must have one entry per plane".into(),
            ));
        }
        let d = self.psf[0][0].dim();
        if d.0 == 0 || d.1 == 0 || self.psf.iter().flatten().any(|p| p.dim() != d) {
            return Err(DepthError::Calibration(
                "all PSF windows must have the same non-zero size".into(),
            ));
        }
        let (h, w) = self.channel_shape;
        if h < 8 || w < 8 {
            return Err(DepthError::Calibration(format!(
                "channel {h}×{w} px is too small"
            )));
        }
        Ok(())
    }

    /// First and last usable plane depth (nm).
    pub fn range_nm(&self) -> (f64, f64) {
        (self.z_nm[0], self.z_nm[self.z_nm.len() - 1])
    }

    /// Bracketing planes and weight for depth `z` (must be inside the range).
    pub(super) fn bracket(&self, z: f64) -> (usize, f64) {
        let n = self.z_nm.len();
        let hi = self.z_nm.partition_point(|&v| v <= z).clamp(1, n - 1);
        let lo = hi - 1;
        let t = ((z - self.z_nm[lo]) / (self.z_nm[hi] - self.z_nm[lo])).clamp(0.0, 1.0);
        (lo, t)
    }

    /// Index of the plane nearest to `z`.
    pub(super) fn nearest(&self, z: f64) -> usize {
        let mut best = 0;
        for (k, &v) in self.z_nm.iter().enumerate() {
            if (v - z).abs() < (self.z_nm[best] - z).abs() {
                best = k;
            }
        }
        best
    }

    /// Interpolated unit-sum PSF of channel `c` at depth `z` into `out`.
    pub(super) fn psf_at(&self, c: usize, z: f64, out: &mut Array2<f32>) {
        let (lo, t) = self.bracket(z);
        let (a, b) = (&self.psf[c][lo], &self.psf[c][lo + 1]);
        let t = t as f32;
        let mut s = 0.0f64;
        for ((o, &x), &y) in out.iter_mut().zip(a.iter()).zip(b.iter()) {
            *o = (1.0 - t) * x + t * y;
            s += f64::from(*o);
        }
        if s > 0.0 {
            let inv = (1.0 / s) as f32;
            out.mapv_inplace(|v| v * inv);
        }
    }

    /// Channel 1's cubic-mask translation (x, y px) at depth `z`, interpolated between planes.
    pub(super) fn shift1_at(&self, z: f64) -> (f64, f64) {
        let (lo, t) = self.bracket(z);
        let (a, b) = (self.shift1_px[lo], self.shift1_px[lo + 1]);
        (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
    }

    /// Point `Q(p; z)` where the channel-2 recovery is sampled for reference px `p = (x, y)` at a depth
    /// between planes `lo` and `lo + 1` with weight `t` (as the sweep does).
    pub(super) fn map_at(&self, lo: usize, t: f64, x: f64, y: f64) -> (f64, f64) {
        let (sa, sb) = (self.shift1_px[lo], self.shift1_px[lo + 1]);
        let a = self.maps[lo].apply(x + sa.0, y + sa.1);
        let b = self.maps[lo + 1].apply(x + sb.0, y + sb.1);
        (a.x + t * (b.x - a.x), a.y + t * (b.y - a.y))
    }
}
