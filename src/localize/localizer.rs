//! The planned localiser ([`Localizer`]): everything a frame needs that depends only on the calibration
//! profile and the options — camera, channel map, Wiener filters' noise kernels and side-lobe envelopes,
//! joint-detection geometry, the spline MLE — built once and shared by the worker threads, and the
//! per-thread buffers ([`LocalizeScratch`]).

use ndarray::Array2;

use super::joint::JointDetection;
use super::noise::{wiener_noise_correlation, GhostEnvelope, NoiseKernel};
use super::{FrameStats, LocalizeError, LocalizeMethod, LocalizeParams};
use crate::instrument::camera::Camera;
use crate::io::table::Localization;
use crate::localize::deconvolve::Wiener;
use crate::localize::detect::{Candidate, Detector};
use crate::localize::fit::gaussian::{EllipticalGaussian, FitOptions, Fitter, GaussianEstimate};
use crate::localize::fit::spline_mle::SplineMle;
use crate::localize::fit::{FitterScratch, FrameFitter, RowFit};
use crate::profile::map_model::ChannelMap;
use crate::profile::Profile;
use crate::util::geometry::{Affine2, Rect};

/// The result of one frame.
#[derive(Debug, Clone, Default)]
pub struct FrameResult {
    /// Localisations (frame numbers 0-based).
    pub locs: Vec<Localization>,
    /// Counts.
    pub stats: FrameStats,
}

/// A planned localiser for one calibration profile: immutable and shareable across threads.
pub struct Localizer {
    pub(super) profile: Profile,
    pub(super) params: LocalizeParams,
    pub(super) camera: Camera,
    pub(super) map: ChannelMap,
    pub(super) map_inv_affine: Affine2,
    pub(super) rects: [Rect; 2],
    pub(super) pixel_nm: f64,
    pub(super) fit_window: usize,
    pub(super) focus_z: f64,
    /// Disparity range (nm) of the table, for pairing.
    pub(super) d_range: (f64, f64),
    pub(super) u: (f64, f64),
    /// Per channel: normalised autocorrelation of the Wiener filter's impulse response on a
    /// `(2w−1) × (2w−1)` grid (w = fit window), the correlation of the noise in deconvolved frames.
    pub(super) noise_corr: [Vec<f64>; 2],
    /// Per channel: how raw-pixel variance reaches a deconvolved pixel (signal shot noise included).
    pub(super) noise_kernel: [NoiseKernel; 2],
    /// NSR of the detection filter (the fitting NSR unless `detect_nsr` is set).
    pub(super) det_nsr: f64,
    /// Per channel: the noise kernel of the detection filter.
    pub(super) det_kernel: [NoiseKernel; 2],
    /// Per channel: side-lobe envelope of calibration PSFs through the detection filter (ghost test).
    pub(super) ghost_envelope: [GhostEnvelope; 2],
    /// Variance of photoelectron counts per mean (EM excess-noise factor F², 1 without EM gain).
    pub(super) excess: f64,
    /// Read-noise variance (e⁻²).
    pub(super) read_var_e2: f64,
    /// The fitter of the method ([`LocalizeMethod`]), which turns the Gaussian estimates into rows.
    pub(super) fitter: Box<dyn FrameFitter>,
    /// Joint biplane detection (`joint_detection`).
    pub(super) joint: Option<JointDetection>,
    /// Per channel: the noise kernel of the residual detection filter (`residual_detection` with the
    /// spline MLE and joint detection).
    pub(super) res_kernel: Option<[NoiseKernel; 2]>,
    /// Per channel: side-lobe envelope of calibration PSFs through the residual filter (the matched
    /// filter's long cross-shaped lobes: one faint emitter would otherwise give several candidates).
    pub(super) res_envelope: Option<[GhostEnvelope; 2]>,
    /// Gaussian-method flux per photon versus depth (the profile's, or computed from its PSF stacks).
    pub(super) intensity_scale: crate::profile::IntensityScale,
}

/// Per-thread buffers of a [`Localizer`].
pub struct LocalizeScratch {
    pub(super) wiener: Vec<Wiener>,
    /// Detection filters (only when the detection NSR differs from the fitting one).
    pub(super) wiener_det: Vec<Wiener>,
    /// Detection images (empty unless `wiener_det` is planned).
    pub(super) det: [Array2<f32>; 2],
    pub(super) electrons: Array2<f32>,
    pub(super) chan: [Array2<f32>; 2],
    pub(super) decon: [Array2<f32>; 2],
    pub(super) detector: Detector,
    pub(super) cands: [Vec<Candidate>; 2],
    pub(super) fitters: Vec<Fitter<EllipticalGaussian, 6>>,
    pub(super) window: Vec<f32>,
    /// Model Jacobian of the current fit window (coloured-noise errors), reused across fits.
    pub(super) jac: Vec<[f64; 6]>,
    /// Width-test outcome of each estimate of the current frame.
    pub(super) shape: Vec<bool>,
    /// The fitter's buffers (taken out while it runs).
    pub(super) fit: Option<FitterScratch>,
    /// The fitter's rows of the current frame.
    pub(super) row_fits: Vec<RowFit>,
    /// Residual detection: the estimates of its candidates, and those the fitter accepted.
    pub(super) candidates: Vec<Localization>,
    pub(super) added: Vec<Localization>,
    /// Joint detection: the channels' noise-normalised detection images (empty without joint detection).
    pub(super) norm: [Array2<f32>; 2],
    /// Joint detection statistic on the channel-1 grid, its best depth per pixel and its peaks.
    pub(super) jstat: Array2<f32>,
    pub(super) jbest: Vec<u16>,
    /// Sliding maxima of the channel-2 detection image ([`crate::localize::detect::joint_statistic_into`]).
    pub(super) jbox: Vec<f32>,
    pub(super) jpeaks: Vec<(usize, usize, f32)>,
    /// Residual detection: its filters, the residual channels (e⁻) and their filtered images (empty
    /// without residual detection).
    pub(super) wiener_res: Vec<Wiener>,
    pub(super) res: [Array2<f32>; 2],
    pub(super) rdet: [Array2<f32>; 2],
}

impl Localizer {
    /// Plan a localiser.
    ///
    /// # Errors
    /// Invalid options; a profile without PSFs (loaded with `load_summary`) or with a malformed map.
    pub fn new(profile: &Profile, params: &LocalizeParams) -> Result<Self, LocalizeError> {
        params.validate()?;
        if profile.psf_focus.len() != 2 {
            return Err(LocalizeError::Profile(
                "the profile's in-focus PSFs are not loaded".into(),
            ));
        }
        let camera = Camera::from_spec(&profile.setup.camera, None, None)
            .map_err(|e| LocalizeError::Profile(format!("camera: {e}")))?;
        let map = profile
            .focus_map()
            .map_err(|e| LocalizeError::Profile(e.to_string()))?;
        let map_inv_affine = map
            .global()
            .inverse()
            .ok_or_else(|| LocalizeError::Profile("singular channel map".into()))?;
        let t = &profile.z_table;
        let d_range = (t.curve.eval(t.z_range_nm.0), t.curve.eval(t.z_range_nm.1));
        let noise_kernel = [
            NoiseKernel::new(
                &profile.psf_focus[0],
                profile.psf.origin_px[0],
                profile.psf.nsr,
            )?,
            NoiseKernel::new(
                &profile.psf_focus[1],
                profile.psf.origin_px[1],
                profile.psf.nsr,
            )?,
        ];
        let det_nsr = params.detect_nsr.unwrap_or(profile.psf.nsr);
        let det_kernel = if det_nsr == profile.psf.nsr {
            noise_kernel.clone()
        } else {
            [
                NoiseKernel::new(&profile.psf_focus[0], profile.psf.origin_px[0], det_nsr)?,
                NoiseKernel::new(&profile.psf_focus[1], profile.psf.origin_px[1], det_nsr)?,
            ]
        };
        let ghost_envelope = [
            GhostEnvelope::new(
                profile.psf_stacks.first().map_or(&[][..], |v| &v[..]),
                &profile.psf_focus[0],
                profile.psf.origin_px[0],
                det_nsr,
            )?,
            GhostEnvelope::new(
                profile.psf_stacks.get(1).map_or(&[][..], |v| &v[..]),
                &profile.psf_focus[1],
                profile.psf.origin_px[1],
                det_nsr,
            )?,
        ];
        // The method's fitter: one line per method.
        let fitter: Box<dyn FrameFitter> = match params.method {
            LocalizeMethod::Gaussian => Box::new(GaussianEstimate),
            LocalizeMethod::SplineMle => Box::new(
                SplineMle::for_profile(profile, &params.mle, camera.em_excess_noise())
                    .map_err(|e| LocalizeError::Profile(e.to_string()))?,
            ),
        };
        let joint = params
            .joint_detection
            .then(|| JointDetection::new(profile, &map));
        let (res_kernel, res_envelope) =
            if params.residual_detection && joint.is_some() && fitter.models_frame() {
                let nsr = params.residual_nsr;
                let (focus, origin) = (&profile.psf_focus, profile.psf.origin_px);
                let kernel = |c: usize| NoiseKernel::new(&focus[c], origin[c], nsr);
                let envelope = |c: usize| {
                    let stack = profile.psf_stacks.get(c).map_or(&[][..], |v| &v[..]);
                    GhostEnvelope::new(stack, &focus[c], origin[c], nsr)
                };
                (
                    Some([kernel(0)?, kernel(1)?]),
                    Some([envelope(0)?, envelope(1)?]),
                )
            } else {
                (None, None)
            };
        let mut loc = Self {
            intensity_scale: profile
                .summary
                .intensity_scale
                .clone()
                .unwrap_or_else(crate::profile::IntensityScale::identity),
            fitter,
            joint,
            res_kernel,
            res_envelope,
            ghost_envelope,
            profile: profile.clone(),
            params: params.clone(),
            map,
            map_inv_affine,
            rects: profile.rects,
            pixel_nm: profile.setup.pixel_size_nm,
            fit_window: profile.psf.fit_window_px,
            focus_z: profile.summary.nominal_focus_nm,
            d_range,
            u: profile.maps.disparity_dir,
            noise_corr: [
                wiener_noise_correlation(
                    &profile.psf_focus[0],
                    profile.psf.nsr,
                    profile.psf.fit_window_px,
                ),
                wiener_noise_correlation(
                    &profile.psf_focus[1],
                    profile.psf.nsr,
                    profile.psf.fit_window_px,
                ),
            ],
            noise_kernel,
            det_nsr,
            det_kernel,
            excess: camera.em_excess_noise().unwrap_or(1.0),
            read_var_e2: camera.read_noise_e().powi(2),
            camera,
        };
        if profile.summary.intensity_scale.is_none() {
            // A profile from before the table existed: measure it now (a failure keeps flux per photon 1).
            if let Ok(t) = loc.measure_intensity_scale() {
                loc.intensity_scale = t;
            }
        }
        Ok(loc)
    }

    /// Whether joint detection searches the frame's detection images (on, and residual detection off).
    pub(super) fn joint_on_frame(&self) -> bool {
        self.joint.is_some() && self.res_kernel.is_none()
    }

    /// Whether detection runs on its own filter (a detection NSR different from the fitting NSR).
    pub(super) fn separate_detection(&self) -> bool {
        self.det_nsr != self.profile.psf.nsr
    }

    /// The profile.
    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// Frame size (width, height) px the localiser expects.
    pub fn frame_size(&self) -> (usize, usize) {
        self.profile.frame_size_px
    }

    /// Allocate per-thread buffers (plans the Wiener filters).
    ///
    /// # Errors
    /// Wiener planning errors.
    pub fn scratch(&self) -> Result<LocalizeScratch, LocalizeError> {
        let (fw, fh) = self.frame_size();
        let mut wiener = Vec::new();
        let mut wiener_det = Vec::new();
        let mut wiener_res = Vec::new();
        let mut fitters = Vec::new();
        let opts = FitOptions {
            max_iterations: self.params.max_iterations,
            ..FitOptions::default()
        };
        for c in 0..2 {
            let r = self.rects[c];
            wiener.push(
                Wiener::new(
                    r.height,
                    r.width,
                    self.profile.psf_focus[c].view(),
                    self.profile.psf.origin_px[c],
                    self.profile.psf.nsr,
                )
                .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?,
            );
            if self.res_kernel.is_some() {
                wiener_res.push(
                    Wiener::new(
                        r.height,
                        r.width,
                        self.profile.psf_focus[c].view(),
                        self.profile.psf.origin_px[c],
                        self.params.residual_nsr,
                    )
                    .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?,
                );
            }
            if self.separate_detection() {
                wiener_det.push(
                    Wiener::new(
                        r.height,
                        r.width,
                        self.profile.psf_focus[c].view(),
                        self.profile.psf.origin_px[c],
                        self.det_nsr,
                    )
                    .map_err(|e| LocalizeError::Profile(format!("Wiener filter: {e}")))?,
                );
            }
            let m = EllipticalGaussian::new(self.profile.fit_theta_rad[c])
                .map_err(|e| LocalizeError::Profile(format!("fit model: {e}")))?;
            fitters.push(
                Fitter::new(m, opts).map_err(|e| LocalizeError::Profile(format!("fitter: {e}")))?,
            );
        }
        let z = |r: &Rect| Array2::<f32>::zeros((r.height, r.width));
        // Residual detection's planes per channel (empty without it).
        let res_planes = || {
            if self.res_kernel.is_some() {
                [z(&self.rects[0]), z(&self.rects[1])]
            } else {
                [Array2::zeros((0, 0)), Array2::zeros((0, 0))]
            }
        };
        let zd = |r: &Rect| {
            if self.separate_detection() {
                z(r)
            } else {
                Array2::<f32>::zeros((0, 0))
            }
        };
        Ok(LocalizeScratch {
            wiener,
            wiener_det,
            det: [zd(&self.rects[0]), zd(&self.rects[1])],
            electrons: Array2::zeros((fh, fw)),
            chan: [z(&self.rects[0]), z(&self.rects[1])],
            decon: [z(&self.rects[0]), z(&self.rects[1])],
            detector: Detector::new(),
            cands: [Vec::new(), Vec::new()],
            fitters,
            window: Vec::with_capacity(self.fit_window * self.fit_window),
            jac: vec![[0.0; 6]; self.fit_window * self.fit_window],
            shape: Vec::new(),
            fit: Some(self.fitter.scratch()),
            row_fits: Vec::new(),
            candidates: Vec::new(),
            added: Vec::new(),
            norm: if self.joint.is_some() {
                [z(&self.rects[0]), z(&self.rects[1])]
            } else {
                [Array2::zeros((0, 0)), Array2::zeros((0, 0))]
            },
            jstat: if self.joint.is_some() {
                z(&self.rects[0])
            } else {
                Array2::zeros((0, 0))
            },
            jbest: Vec::new(),
            jbox: Vec::new(),
            jpeaks: Vec::new(),
            res: res_planes(),
            rdet: res_planes(),
            wiener_res,
        })
    }
}
