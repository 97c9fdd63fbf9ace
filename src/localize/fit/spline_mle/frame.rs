//! Frame-level fitting: every localisation of a frame refined from the Gaussian pipeline's estimate, then
//! refitted with its neighbours' fitted images as known counts; emitters added by residual detection in
//! between. Returns fits; the pipeline writes the rows.

use super::canvas::{CanvasReads, FitImage, RowReads};
use super::{
    FitStatus, JointFitter, JointWindows, MleError, MleFit, MleOptions, MleScratch, ProfileGeometry,
};
use crate::profile::Profile;

/// A neighbour-aware refit is skipped when the neighbours' known counts `k` in the fit's windows have
/// `Σ k²/μ` below this ([`JointFitter::refine_frame`]): they could move no parameter by more than
/// `√0.001` ≈ 0.03 of its CRLB.
pub(super) const NEGLIGIBLE_KNOWN: f64 = 1e-3;

/// Whether a fit produced usable parameters.
pub(super) fn fit_ok(f: &MleFit) -> bool {
    matches!(f.status, FitStatus::Converged | FitStatus::MaxIterations)
        && f.params.iter().all(|v| v.is_finite())
}

/// Where a fit of the frame starts: a position as the localisation table reports it (x, y nm in the
/// reference channel; z nm, to which `z_offset_nm` is added to get the calibration's z). Refits start from
/// the last fit read back in these units, as the table would report it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    /// x (nm).
    pub x_nm: f64,
    /// y (nm).
    pub y_nm: f64,
    /// z (nm, as reported).
    pub z_nm: f64,
}

impl Start {
    /// The start at a table row's position.
    pub fn of_row(l: &crate::io::table::Localization) -> Self {
        Self {
            x_nm: l.x_nm,
            y_nm: l.y_nm,
            z_nm: l.z_nm,
        }
    }

    /// The start at a fit's position (`pixel_nm` per px; `z_offset_nm` as in [`JointFitter::refine`]).
    pub fn of_fit(f: &MleFit, pixel_nm: f64, z_offset_nm: f64) -> Self {
        let p = f.params;
        Self {
            x_nm: p[0] * pixel_nm,
            y_nm: p[1] * pixel_nm,
            z_nm: p[2] - z_offset_nm,
        }
    }
}

impl MleScratch {
    /// For each fit of [`Self::last_fits`] that [`JointFitter::begin_frame`] kept, the index of its start.
    pub fn kept(&self) -> &[usize] {
        &self.kept
    }

    /// For each fit of [`Self::last_fits`], whether a neighbour-aware refit replaced the first one.
    pub fn changed(&self) -> &[bool] {
        &self.changed
    }

    /// For each fit of [`Self::last_fits`], where its refits started (or start).
    pub fn starts(&self) -> &[Start] {
        &self.rows
    }

    /// The fits of the frame's last stage ([`JointFitter::begin_frame`], [`JointFitter::neighbour_refits`]),
    /// one per localisation, in order.
    pub fn last_fits(&self) -> &[MleFit] {
        &self.fits
    }

    /// The frame's model between [`JointFitter::begin_frame`] and [`JointFitter::neighbour_refits`]: per
    /// channel region (row-major, e⁻, no background) the sum of the images of its fits (the tentative
    /// ones only with `begin_frame`'s `model`; and those added by [`JointFitter::add_frame_row`]); `None`
    /// outside.
    pub fn frame_model(&self) -> Option<&[Vec<f32>; 2]> {
        self.model_kept.then_some(&self.canvas)
    }
}

impl JointFitter<ProfileGeometry> {
    /// The fitter of a calibration profile with options `opts` (the window is capped 2 px below the spline's
    /// sample window, see the body); `excess_noise` = the camera's EM excess-noise factor F² (None without EM gain).
    ///
    /// # Errors
    /// No spline PSF in the profile; malformed map; invalid options.
    pub fn for_profile(
        profile: &Profile,
        opts: &MleOptions,
        excess_noise: Option<f64>,
    ) -> Result<Self, MleError> {
        let model = profile.spline.clone().ok_or_else(|| {
            MleError::Profile(
                "the profile has no spline PSF (its PSF stacks are missing or cannot be interpolated)"
                    .into(),
            )
        })?;
        let (nx, ny) = model.psf[0].window_px();
        let d = *opts;
        let m = nx.min(ny);
        // The largest odd side whose pixels all lie inside the model's sample box when the window is centred
        // on the pixel holding the image centre (whose fractional offset takes up to one pixel): a window as
        // wide as the box puts an edge column outside it, where the model is 0 and the data are not (with
        // background 0 a 159 px window on a 159 px spline left 6 % of the fits at max-iterations and biased
        // the range ends; 157 px: 0.6 %; the default 61 px on the 63 px spline is this cap).
        let mut side = d.window_px.min(if m.is_multiple_of(2) {
            m - 1
        } else {
            m.saturating_sub(2)
        });
        // Nor larger than a channel region (an odd side that fits both).
        let region = profile
            .rects
            .iter()
            .map(|r| r.width.min(r.height))
            .min()
            .unwrap_or(side);
        if side > region {
            side = if region.is_multiple_of(2) {
                region.saturating_sub(1)
            } else {
                region
            };
        }
        let opts = MleOptions {
            window_px: side,
            excess_noise: excess_noise.unwrap_or(1.0),
            ..d
        };
        Self::new(model, ProfileGeometry::new(profile)?, opts)
    }

    /// Refine one localisation of the Gaussian pipeline with the joint MLE on the channels' photoelectron
    /// images `chan` (rows = y), uniform read-noise variance `var_e2` (e⁻²) per channel, from `start` (its
    /// position as the table reports it; `z_offset_nm` is added to its z to get calibration z: the nominal
    /// focus when z is reported relative to focus). A window outside the channel regions gives
    /// [`FitStatus::OutOfWindow`].
    pub fn refine(
        &self,
        start: &Start,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        s: &mut MleScratch,
    ) -> MleFit {
        self.refine_with(start, chan, var_e2, z_offset_nm, None, s)
    }

    /// Refine all localisations of one frame (as [`Self::refine`]) and refit them with their neighbours
    /// known: [`Self::begin_frame`] then [`Self::neighbour_refits`] (see there; `keep` as in
    /// `begin_frame`). Returns the refits done and skipped; [`MleScratch::last_fits`] holds the fits of the
    /// rows kept ([`MleScratch::kept`]). Allocation-free once the scratch has grown to the frame's size.
    pub fn refine_frame(
        &self,
        starts: &[Start],
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        keep: impl FnMut(usize, &MleFit) -> Option<bool>,
        s: &mut MleScratch,
    ) -> [usize; 2] {
        self.begin_frame(starts, chan, var_e2, z_offset_nm, false, keep, s);
        self.neighbour_refits(chan, var_e2, z_offset_nm, s)
    }

    /// First stage of a frame: refine all its localisations from their `starts` (as [`Self::refine`]),
    /// then `keep(index, fit)` removes a row (`None`; it is not a neighbour below), keeps it
    /// (`Some(true)`) or keeps it tentatively (`Some(false)`: refitted by [`Self::neighbour_refits`], but
    /// never a neighbour of the others). The trusted fits' images are summed into the frame's canvas (each
    /// fit's image evaluated once) when neighbour refits will follow; with `model` always, and the
    /// tentative rows' images too: [`MleScratch::frame_model`] is then the model of every fitted row (for
    /// residual detection and [`Self::add_frame_row`]) until [`Self::neighbour_refits`], which takes the
    /// tentative images out again. [`MleScratch::last_fits`] holds one fit per remaining row, and
    /// [`MleScratch::kept`] the index in `starts` of each.
    #[allow(clippy::too_many_arguments)]
    pub fn begin_frame(
        &self,
        starts: &[Start],
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        model: bool,
        mut keep: impl FnMut(usize, &MleFit) -> Option<bool>,
        s: &mut MleScratch,
    ) {
        self.clear_model(chan, s);
        let mut rows = std::mem::take(&mut s.rows);
        let mut fits = std::mem::take(&mut s.fits);
        let mut trusted = std::mem::take(&mut s.trusted);
        trusted.clear();
        let mut index = std::mem::take(&mut s.kept);
        let mut changed = std::mem::take(&mut s.changed);
        rows.clear();
        fits.clear();
        index.clear();
        changed.clear();
        for st in starts {
            let f = self.refine_with(st, chan, var_e2, z_offset_nm, None, s);
            fits.push(f);
        }
        // Drop rejected rows (order kept) before they can act as neighbours.
        for (i, st) in starts.iter().enumerate() {
            if let Some(t) = keep(i, &fits[i]) {
                trusted.push(t);
                rows.push(*st);
                fits[index.len()] = fits[i];
                index.push(i);
                changed.push(false);
            }
        }
        fits.truncate(index.len());
        let kept = index.len();
        if model || (self.opts.neighbour_passes > 0 && kept > 1) {
            // The known term of a refit is the sum of the other trusted fits' images: kept as one canvas
            // per channel region (each fit's image evaluated once, then only after its own refit) instead
            // of evaluating every neighbour on every window (quadratic in the emitters per frame).
            // The canvas is all zeros between frames: only the rectangles images were added to are cleared
            // at the end (not the whole region, which can be much larger than the emitters' boxes).
            let mut canvas = std::mem::take(&mut s.canvas);
            let mut images = std::mem::take(&mut s.images);
            let mut touched = std::mem::take(&mut s.touched);
            touched.clear();
            Self::size_canvas(&mut canvas, &mut s.canvas_dims, chan);
            images.resize_with(kept.max(images.len()), FitImage::default);
            for i in 0..kept {
                if (trusted[i] || model) && fit_ok(&fits[i]) {
                    self.fit_image(&fits[i], chan, &mut images[i], s);
                    images[i].add_to(&mut canvas, chan, 1.0);
                    touched.push(images[i].rect);
                }
            }
            s.canvas = canvas;
            s.images = images;
            s.touched = touched;
            s.model_kept = true;
            s.tentative_in_model = model;
        }
        s.rows = rows;
        s.fits = fits;
        s.trusted = trusted;
        s.kept = index;
        s.changed = changed;
    }

    /// Second stage of a frame ([`Self::begin_frame`], then any [`Self::add_frame_row`]):
    /// `neighbour_passes` times, refit each row with the fitted images of the trusted others (those whose
    /// model window reaches its fit windows) added to the model as known expected counts: a neighbour's
    /// tails inside the window are then explained instead of biasing the fit and inflating its goodness of
    /// fit. A refit that fails keeps the previous pass's result; a refit whose neighbours' counts could not
    /// move the fit (`Σ k²/μ` over its windows below 1e-3, see `known_is_negligible`) is skipped. Returns
    /// the refits done and skipped; the frame's model is dropped afterwards. [`MleScratch::last_fits`] then
    /// holds one fit per row, and [`MleScratch::changed`] whether a refit replaced it.
    pub fn neighbour_refits(
        &self,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        s: &mut MleScratch,
    ) -> [usize; 2] {
        let mut refits = [0usize; 2];
        let n = s.fits.len();
        if !s.model_kept {
            return refits;
        }
        let pix = self.geometry.pixel_nm;
        let passes = if n > 1 { self.opts.neighbour_passes } else { 0 };
        let mut canvas = std::mem::take(&mut s.canvas);
        let mut images = std::mem::take(&mut s.images);
        let mut touched = std::mem::take(&mut s.touched);
        let rows = std::mem::take(&mut s.rows);
        let mut fits = std::mem::take(&mut s.fits);
        let trusted = std::mem::take(&mut s.trusted);
        if s.tentative_in_model {
            // The tentative rows explained the residual; they are not neighbours of the others.
            for i in 0..n {
                if !trusted[i] && fit_ok(&fits[i]) {
                    images[i].add_to(&mut canvas, chan, -1.0);
                }
            }
        }
        let mut reads = std::mem::take(&mut s.reads);
        for pass in 0..passes {
            // In the last pass the canvas is kept only where the rows still to be refitted read it.
            let last = pass + 1 == passes;
            if last {
                reads.windows.clear();
                for i in 0..n {
                    let w = self.read_windows(&rows[i], &fits[i], trusted[i], chan, z_offset_nm);
                    reads.windows.push(w);
                }
            }
            // `images[i]` added to (sign 1) or taken from the canvas: in the last pass only where rows
            // `from..` read it.
            let update = |canvas: &mut [Vec<f32>; 2],
                          reads: &mut CanvasReads,
                          img: &FitImage,
                          sign: f32,
                          from: usize| {
                if last {
                    for c in 0..2 {
                        reads.runs_for(from, c, img.rect[c], self.opts.window_px);
                        img.add_runs_to(canvas, chan, sign, c, &reads.runs);
                    }
                } else {
                    img.add_to(canvas, chan, sign);
                }
            };
            for i in 0..n {
                let own = trusted[i] && fit_ok(&fits[i]);
                if own {
                    update(&mut canvas, &mut reads, &images[i], -1.0, i);
                }
                if own && self.known_is_negligible(&fits[i], &images[i], &canvas, chan) {
                    // The neighbours cannot move this fit: keep it (its image is unchanged).
                    update(&mut canvas, &mut reads, &images[i], 1.0, i + 1);
                    refits[1] += 1;
                    continue;
                }
                let start = if fit_ok(&fits[i]) {
                    Start::of_fit(&fits[i], pix, z_offset_nm)
                } else {
                    rows[i]
                };
                let f = self.refine_with(&start, chan, var_e2, z_offset_nm, Some(&canvas), s);
                refits[0] += 1;
                let accepted = fit_ok(&f) || !fit_ok(&fits[i]);
                if accepted {
                    fits[i] = f;
                    s.changed[i] = true;
                }
                if trusted[i] && fit_ok(&fits[i]) {
                    if last && (accepted || !own) {
                        // The new image is not kept: nothing reads it after this pass.
                        self.add_image_for_reads(
                            &fits[i],
                            chan,
                            &mut canvas,
                            &mut reads,
                            i + 1,
                            &mut touched,
                            &mut s.spline,
                        );
                    } else {
                        if accepted || !own {
                            self.fit_image(&fits[i], chan, &mut images[i], s);
                            touched.push(images[i].rect);
                        }
                        update(&mut canvas, &mut reads, &images[i], 1.0, i + 1);
                    }
                }
            }
        }
        s.reads = reads;
        s.canvas = canvas;
        s.images = images;
        s.touched = touched;
        s.rows = rows;
        s.fits = fits;
        s.trusted = trusted;
        Self::clear_touched(s);
        refits
    }

    /// Drop the frame model of [`Self::begin_frame`] (the canvas back to zeros; `chan` gives the
    /// regions' sizes).
    pub fn clear_model(&self, chan: &[ndarray::Array2<f32>; 2], s: &mut MleScratch) {
        let same = (0..2).all(|c| s.canvas_dims[c] == chan[c].dim());
        if same {
            Self::clear_touched(s);
        } else {
            s.touched.clear();
            s.model_kept = false;
            s.tentative_in_model = false;
            Self::size_canvas(&mut s.canvas, &mut s.canvas_dims, chan);
            for c in 0..2 {
                s.canvas[c].fill(0.0);
            }
        }
    }

    /// Add one more emitter to the frame (residual detection), between [`Self::begin_frame`] and
    /// [`Self::neighbour_refits`]: it is fitted from `start` with the frame's model as known counts; when
    /// `accept(fit)` holds, its image joins the model, it becomes a trusted row of the frame (after the
    /// others) and its fit is returned. `None` (nothing changed) when rejected or without a frame model.
    #[allow(clippy::too_many_arguments)]
    pub fn add_frame_row(
        &self,
        start: &Start,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        accept: impl Fn(&MleFit) -> bool,
        s: &mut MleScratch,
    ) -> Option<MleFit> {
        if !s.model_kept {
            return None;
        }
        let mut canvas = std::mem::take(&mut s.canvas);
        let f = self.refine_with(start, chan, var_e2, z_offset_nm, Some(&canvas), s);
        if fit_ok(&f) && accept(&f) {
            let n = s.fits.len();
            let mut images = std::mem::take(&mut s.images);
            images.resize_with(images.len().max(n + 1), FitImage::default);
            self.fit_image(&f, chan, &mut images[n], s);
            images[n].add_to(&mut canvas, chan, 1.0);
            s.touched.push(images[n].rect);
            s.images = images;
            // Its refits start from the fit, as the table reports it.
            s.rows
                .push(Start::of_fit(&f, self.geometry.pixel_nm, z_offset_nm));
            s.fits.push(f);
            s.trusted.push(true);
            s.changed.push(false);
            s.canvas = canvas;
            Some(f)
        } else {
            s.canvas = canvas;
            None
        }
    }

    /// Whether the other fits' images `canvas` (the refitted one taken out) are too faint in fit `f`'s windows
    /// to move it: `Σ k²/μ` over both windows (k the known counts, μ = the fit's own image `own` +
    /// background + k) below [`NEGLIGIBLE_KNOWN`]. That sum bounds the Fisher-metric length of the shift
    /// of the estimate caused by adding the known term (the projection of `k/√μ` onto the span of the
    /// model's derivatives `∂μ/√μ` is no longer than `k/√μ`), so the refit would move no parameter by
    /// more than `√NEGLIGIBLE_KNOWN` ≈ 0.03 of its CRLB.
    pub(super) fn known_is_negligible(
        &self,
        f: &MleFit,
        own: &FitImage,
        canvas: &[Vec<f32>; 2],
        chan: &[ndarray::Array2<f32>; 2],
    ) -> bool {
        let side = self.opts.window_px;
        let p = f.params;
        let mut q = 0.0;
        for c in 0..2 {
            let (h, w) = chan[c].dim();
            let Some((wc, wr)) = self.window_corner(c, p[0], p[1], p[2], w, h) else {
                return false;
            };
            let (wc, wr) = (wc as usize, wr as usize);
            let (oc, or, ow, oh) = own.rect[c];
            let b = p[4 + c].max(1e-6);
            for r in wr..wr + side {
                let row = &canvas[c][r * w + wc..r * w + wc + side];
                let inside = r >= or && r < or + oh;
                for (j, &k) in row.iter().enumerate() {
                    let k = f64::from(k.max(0.0));
                    if k == 0.0 {
                        continue;
                    }
                    let col = wc + j;
                    let m = if inside && col >= oc && col < oc + ow {
                        f64::from(own.v[c][(r - or) * ow + col - oc] * own.scale[c])
                    } else {
                        0.0
                    };
                    q += k * k / (m + b + k);
                }
                // The sum only grows: stop at the first row that reaches the limit (in a dense frame
                // that is within the first rows).
                if q >= NEGLIGIBLE_KNOWN {
                    return false;
                }
            }
        }
        true
    }

    /// The windows (per channel, up to two corners) that a neighbour refit of the row with start `row`
    /// and last fit `fit` reads from the canvas: its start's (as [`Self::refine_with`] derives it)
    /// and, for a `trusted` fit, the fit's own ([`Self::known_is_negligible`]).
    pub(super) fn read_windows(
        &self,
        row: &Start,
        fit: &MleFit,
        trusted: bool,
        chan: &[ndarray::Array2<f32>; 2],
        z_offset_nm: f64,
    ) -> RowReads {
        let pix = self.geometry.pixel_nm;
        let ok = fit_ok(fit);
        let p = fit.params;
        let (x_nm, y_nm, z_nm) = if ok {
            (p[0] * pix, p[1] * pix, p[2] - z_offset_nm)
        } else {
            (row.x_nm, row.y_nm, row.z_nm)
        };
        let start = (x_nm / pix, y_nm / pix, z_nm + z_offset_nm);
        std::array::from_fn(|c| {
            let (h, w) = chan[c].dim();
            let corner = |x: f64, y: f64, z: f64| {
                self.window_corner(c, x, y, z, w, h)
                    .map(|(a, b)| (a as usize, b as usize))
            };
            let a = corner(start.0, start.1, start.2);
            let b = if trusted && ok {
                corner(p[0], p[1], p[2]).filter(|&b| Some(b) != a)
            } else {
                None
            };
            [a, b]
        })
    }

    /// The joint fit of the row starting at `start` (as the table reports it), with `canvas` (the other
    /// fits' images) as known counts when given.
    pub(super) fn refine_with(
        &self,
        start: &Start,
        chan: &[ndarray::Array2<f32>; 2],
        var_e2: [f64; 2],
        z_offset_nm: f64,
        canvas: Option<&[Vec<f32>; 2]>,
        s: &mut MleScratch,
    ) -> MleFit {
        let pix = self.geometry.pixel_nm;
        let start = (start.x_nm / pix, start.y_nm / pix, start.z_nm + z_offset_nm);
        let side = self.opts.window_px;
        let mut corner = [(0i64, 0i64); 2];
        let mut bufs = std::mem::take(&mut s.win);
        for c in 0..2 {
            let (h, w) = chan[c].dim();
            let Some(cr) = self.window_corner(c, start.0, start.1, start.2, w, h) else {
                s.win = bufs;
                return self.failed(start, FitStatus::OutOfWindow);
            };
            corner[c] = cr;
            bufs[c].clear();
            let (c0, r0) = (cr.0 as usize, cr.1 as usize);
            for r in r0..r0 + side {
                let row = chan[c].row(r);
                match row.as_slice() {
                    Some(px) => bufs[c].extend_from_slice(&px[c0..c0 + side]),
                    None => bufs[c].extend((c0..c0 + side).map(|q| row[q])),
                }
            }
        }
        let mut known = std::mem::take(&mut s.known);
        let mut have_known = false;
        if let Some(cv) = canvas {
            for c in 0..2 {
                let w = chan[c].dim().1;
                let (c0, r0) = (corner[c].0 as usize, corner[c].1 as usize);
                known[c].clear();
                for r in 0..side {
                    let o = (r0 + r) * w + c0;
                    // The canvas minus the refitted emitter's own image can round below 0.
                    known[c].extend(cv[c][o..o + side].iter().map(|&v| v.max(0.0)));
                }
                have_known |= known[c].iter().any(|&v| v > 0.0);
            }
        }
        let f = {
            let win = JointWindows {
                data: [&bufs[0], &bufs[1]],
                var_map: [None, None],
                var_e2,
                known: if have_known {
                    [Some(&known[0][..]), Some(&known[1][..])]
                } else {
                    [None, None]
                },
                corner,
                side,
            };
            self.fit(&win, start, s)
        };
        s.win = bufs;
        s.known = known;
        f
    }
}
