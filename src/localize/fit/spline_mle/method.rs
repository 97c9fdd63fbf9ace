//! The spline-MLE method of the pipeline ([`SplineMle`]): every Gaussian estimate refined by the joint MLE
//! on the raw channels, emitters added by residual detection, neighbour-aware refits, and the rows judged
//! by their significance and fit.
//!
//! The Gaussian width test alone rejects many faint true emitters whose Gaussian widths are noisy, so a pair
//! failing it is kept when the MLE explains its windows as a single emitter: before the neighbour-aware
//! refits it must be significant (`min_llr`; its goodness of fit is not judged yet, unmodelled neighbours
//! inflate it) and is refitted tentatively — never a neighbour of the others, which a spurious row would
//! corrupt — and after them it must fit well (`gof_z ≤ shape_gof_z`). An estimate whose MLE failed is kept
//! as it is when it passed the width test. After the refits every row must be significant (side lobes and
//! ghosts of bright neighbours, which the neighbour-aware refit explains, fall below `min_llr`); a row added
//! by residual detection must also fit well and not lie within 1 px of another row (two rows on one
//! emitter).

use super::{JointFitter, MleError, MleFit, MleOptions, MleScratch, ProfileGeometry, Start};
use crate::io::table::Localization;
use crate::localize::fit::{
    EmitterFit, FitCounts, FitStatus, FitterScratch, FrameData, FrameFitter, RowFit,
};
use crate::profile::Profile;

/// A row added by residual detection closer than this (px, lateral) to another row of the frame fits the
/// same emitter (the residual of a first fit not yet corrected for its neighbours) and is dropped.
const RESIDUAL_DUPLICATE_PX: f64 = 1.0;

/// The spline-MLE method: the joint fitter of a calibration profile and the method's rules.
pub struct SplineMle {
    fitter: JointFitter<ProfileGeometry>,
}

/// Per-thread buffers of [`SplineMle`].
#[derive(Debug, Default)]
struct Buffers {
    mle: MleScratch,
    /// The starts of the frame's estimates.
    starts: Vec<Start>,
    /// The width test of each row `begin_frame` kept.
    kept_shape: Vec<bool>,
    /// Reported positions (x, y nm) of the frame's rows.
    positions: Vec<(f64, f64)>,
    /// The first fit of each row added by residual detection.
    added: Vec<MleFit>,
    /// Which added rows duplicate another row after the refits.
    duplicate: Vec<bool>,
    /// Estimates of `begin`, and the rows it kept.
    estimates: usize,
    first_added: usize,
}

impl SplineMle {
    /// The method for a calibration profile ([`JointFitter::for_profile`]).
    ///
    /// # Errors
    /// No spline PSF in the profile; malformed map; invalid options.
    pub fn for_profile(
        profile: &Profile,
        opts: &MleOptions,
        excess_noise: Option<f64>,
    ) -> Result<Self, MleError> {
        Ok(Self {
            fitter: JointFitter::for_profile(profile, opts, excess_noise)?,
        })
    }

    /// The joint fitter.
    pub fn fitter(&self) -> &JointFitter<ProfileGeometry> {
        &self.fitter
    }

    /// The position (x, y nm) a row from `start` with fit `f` reports.
    fn position(&self, start: &Start, f: &MleFit) -> (f64, f64) {
        if succeeded(f) {
            let pix = self.fitter.geometry.pixel_nm;
            (f.params[0] * pix, f.params[1] * pix)
        } else {
            (start.x_nm, start.y_nm)
        }
    }

    /// The tests of a row added by residual detection (those of an estimate that failed the width test):
    /// its MLE did not fail, significant, fitting well.
    fn added_ok(&self, f: &MleFit) -> bool {
        let o = self.fitter.options();
        succeeded(f) && f.llr >= o.min_llr && f.gof_z <= o.shape_gof_z
    }
}

/// Whether the fit gave a result (the row takes it; otherwise the estimate is kept as failed).
fn succeeded(f: &MleFit) -> bool {
    matches!(f.status, FitStatus::Converged | FitStatus::MaxIterations)
}

/// Whether `p` lies within [`RESIDUAL_DUPLICATE_PX`] (`pixel_nm` per px) of one of `others` (x, y nm).
fn duplicate_of(p: (f64, f64), others: &[(f64, f64)], pixel_nm: f64) -> bool {
    let d = RESIDUAL_DUPLICATE_PX * pixel_nm;
    others
        .iter()
        .any(|o| (o.0 - p.0).powi(2) + (o.1 - p.1).powi(2) < d * d)
}

impl MleFit {
    /// The fit in the table's units (`pixel_nm` per px; z reported as the calibration's z minus
    /// `z_offset_nm`): position, photons, mean background, deviance, CRLBs, status and model flag.
    pub fn emitter(&self, pixel_nm: f64, z_offset_nm: f64) -> EmitterFit {
        let p = self.params;
        EmitterFit {
            x_nm: p[0] * pixel_nm,
            y_nm: p[1] * pixel_nm,
            z_nm: p[2] - z_offset_nm,
            intensity: p[3],
            offset: 0.5 * (p[4] + p[5]),
            chi2: self.deviance,
            uncertainty_x_nm: self.crlb[0] * pixel_nm,
            uncertainty_y_nm: self.crlb[1] * pixel_nm,
            uncertainty_z_nm: self.crlb[2],
            status: self.status,
            flagged: self.gof_flag,
        }
    }
}

impl FrameFitter for SplineMle {
    fn scratch(&self) -> FitterScratch {
        FitterScratch::new(Buffers {
            mle: self.fitter.scratch(),
            ..Buffers::default()
        })
    }

    fn takes_unfitted(&self) -> bool {
        true
    }

    fn models_frame(&self) -> bool {
        true
    }

    fn begin(
        &self,
        data: &FrameData,
        estimates: &[Localization],
        width_ok: &[bool],
        residual: bool,
        s: &mut FitterScratch,
        counts: &mut FitCounts,
    ) {
        let b = s.get::<Buffers>();
        let o = self.fitter.options();
        b.starts.clear();
        b.starts.extend(estimates.iter().map(Start::of_row));
        let kept_shape = &mut b.kept_shape;
        kept_shape.clear();
        let mut bad_shape = 0;
        self.fitter.begin_frame(
            &b.starts,
            data.chan,
            data.read_var_e2,
            data.z_offset_nm,
            residual,
            |i, f| {
                if width_ok[i] {
                    kept_shape.push(true);
                    Some(true)
                } else if succeeded(f) && f.llr >= o.min_llr {
                    kept_shape.push(false);
                    Some(false)
                } else {
                    bad_shape += 1;
                    None
                }
            },
            &mut b.mle,
        );
        counts.rejected_shape += bad_shape;
        b.estimates = estimates.len();
        b.first_added = b.mle.last_fits().len();
        b.added.clear();
        b.positions.clear();
        for (st, f) in b.mle.starts().iter().zip(b.mle.last_fits()) {
            b.positions.push(self.position(st, f));
        }
    }

    fn frame_model<'s>(&self, s: &'s FitterScratch) -> Option<&'s [Vec<f32>; 2]> {
        s.get_ref::<Buffers>().mle.frame_model()
    }

    fn add(&self, data: &FrameData, estimate: &Localization, s: &mut FitterScratch) -> bool {
        let b = s.get::<Buffers>();
        let pix = self.fitter.geometry.pixel_nm;
        let positions = &b.positions;
        let accept = |f: &MleFit| {
            self.added_ok(f)
                && !duplicate_of(self.position(&Start::of_row(estimate), f), positions, pix)
        };
        match self.fitter.add_frame_row(
            &Start::of_row(estimate),
            data.chan,
            data.read_var_e2,
            data.z_offset_nm,
            accept,
            &mut b.mle,
        ) {
            Some(f) => {
                b.added.push(f);
                b.positions
                    .push(self.position(&Start::of_row(estimate), &f));
                true
            }
            None => false,
        }
    }

    fn finish(
        &self,
        data: &FrameData,
        out: &mut Vec<RowFit>,
        s: &mut FitterScratch,
        counts: &mut FitCounts,
    ) {
        let b = s.get::<Buffers>();
        let o = self.fitter.options();
        let refits =
            self.fitter
                .neighbour_refits(data.chan, data.read_var_e2, data.z_offset_nm, &mut b.mle);
        let pix = self.fitter.geometry.pixel_nm;
        let (fits, starts) = (b.mle.last_fits(), b.mle.starts());
        let first_added = b.first_added;
        b.positions.clear();
        for (st, f) in starts.iter().zip(fits) {
            b.positions.push(self.position(st, f));
        }
        // An added row that the refits moved onto another row's emitter.
        b.duplicate.clear();
        for i in first_added..fits.len() {
            let d = duplicate_of(b.positions[i], &b.positions[..i], pix);
            b.duplicate.push(d);
        }
        let emitter = |f: &MleFit| f.emitter(pix, data.z_offset_nm);
        out.clear();
        let (mut bad_shape, mut bad_llr, mut added_kept) = (0, 0, 0);
        for (k, f) in fits.iter().enumerate() {
            let added = k >= first_added;
            let shape = b.kept_shape.get(k).copied().unwrap_or(false);
            let failed = !succeeded(f);
            let keep = if added {
                let ok = self.added_ok(f) && !b.duplicate[k - first_added];
                added_kept += usize::from(ok);
                ok
            } else if failed {
                true
            } else if f.llr < o.min_llr {
                bad_llr += 1;
                false
            } else if !shape && (f.gof_z.is_nan() || f.gof_z > o.shape_gof_z) {
                bad_shape += 1;
                false
            } else {
                true
            };
            if !keep {
                continue;
            }
            // Rows failing the width test are kept only with a small gof_z: they would bias the dataset's
            // mean downwards, so only the others enter the model check.
            if !failed && f.gof_z.is_finite() && shape {
                counts.gof.0 += 1;
                counts.gof.1 += f.gof_z;
                counts.gof.2 += f.gof_z * f.gof_z;
                if f.shape_z.is_finite() {
                    counts.shape.0 += 1;
                    counts.shape.1 += f.shape_z;
                    counts.shape.2 += f.shape_z * f.shape_z;
                }
            }
            out.push(if added {
                let j = k - first_added;
                RowFit {
                    estimate: b.estimates + j,
                    fits: [
                        Some(emitter(&b.added[j])),
                        b.mle.changed()[k].then(|| emitter(f)),
                    ],
                }
            } else {
                RowFit {
                    estimate: b.mle.kept()[k],
                    fits: [Some(emitter(f)), None],
                }
            });
        }
        counts.residual_kept += added_kept;
        counts.rejected_shape += bad_shape;
        counts.rejected_significance += bad_llr;
        counts.neighbour_refits[0] += refits[0];
        counts.neighbour_refits[1] += refits[1];
    }

    fn abandon(&self, data: &FrameData, s: &mut FitterScratch) {
        self.fitter
            .clear_model(data.chan, &mut s.get::<Buffers>().mle);
    }
}
