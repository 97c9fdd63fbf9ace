//! The frame's model for neighbour-aware refits: each fit's image (photons × PSF where the model reaches)
//! summed into one canvas per channel region, and, in the last pass, only where later refits read it.

use super::{ChannelGeometry, JointFitter, MleFit, MleScratch, ProfileGeometry};
use crate::profile::spline::{PsfWindow, Run, SplineScratch};

/// Per channel, the corners (col, row) px of the up to two fit windows one row's refit reads.
pub(super) type RowReads = [[Option<(usize, usize)>; 2]; 2];

/// The windows of the neighbour canvas that the rest of the last neighbour pass reads
/// ([`JointFitter::neighbour_refits`]), and the buffers that turn them into row runs of an image. After a
/// refit in the last pass, its image is needed only where a later row's refit (or its
/// [`JointFitter::known_is_negligible`] test) reads the canvas: it is evaluated and added only there.
/// A pixel that row j reads lies in its own windows, so every row before j updated it: each read sees
/// exactly the values of a canvas kept whole (the tables are identical); the rest of the canvas is stale
/// until it is cleared at the end of the frame.
#[derive(Debug, Clone, Default)]
pub(super) struct CanvasReads {
    /// Per row of the pass, per channel: the corners (col, row, px in the channel region) of the up to two
    /// `window_px`-sided windows the row's refit reads (its start's and, for a trusted fit, the fit's).
    pub(super) windows: Vec<RowReads>,
    /// The last [`Self::runs_for`] result: runs relative to the image's rectangle.
    pub(super) runs: Vec<Run>,
    /// Buffers of [`Self::runs_for`]: the windows meeting the rectangle, the rows where their set
    /// changes, and the merged column spans of one such band of rows.
    pub(super) near: Vec<(usize, usize)>,
    pub(super) bands: Vec<usize>,
    pub(super) spans: Vec<(usize, usize)>,
    /// PSF values on `runs` (compact, run after run).
    pub(super) vals: PsfWindow,
}

impl CanvasReads {
    /// Into `self.runs`: the row runs (relative to `rect` = first column, first row, width, height, px in
    /// channel `c`'s region) of the pixels of `rect` inside a window of a row `from..`; row-sorted and
    /// non-overlapping. A sweep over the rows where the set of windows changes: each band of rows gets the
    /// merged spans of its windows once.
    pub(super) fn runs_for(
        &mut self,
        from: usize,
        c: usize,
        rect: (usize, usize, usize, usize),
        side: usize,
    ) {
        self.runs.clear();
        let (c0, r0, bw, bh) = rect;
        if bw == 0 || bh == 0 {
            return;
        }
        let (c1, r1) = (c0 + bw, r0 + bh);
        self.near.clear();
        for w in self.windows.iter().skip(from) {
            for &(wc, wr) in w[c].iter().flatten() {
                if wc < c1 && wc + side > c0 && wr < r1 && wr + side > r0 {
                    self.near.push((wc, wr));
                }
            }
        }
        if self.near.is_empty() {
            return;
        }
        self.bands.clear();
        self.bands.push(r0);
        self.bands.push(r1);
        for &(_, wr) in &self.near {
            self.bands.push(wr.max(r0));
            self.bands.push((wr + side).min(r1));
        }
        self.bands.sort_unstable();
        self.bands.dedup();
        for b in 0..self.bands.len() - 1 {
            let (ra, rb) = (self.bands[b], self.bands[b + 1]);
            self.spans.clear();
            for &(wc, wr) in &self.near {
                if wr <= ra && wr + side > ra {
                    self.spans.push((wc.max(c0), (wc + side).min(c1)));
                }
            }
            if self.spans.is_empty() {
                continue;
            }
            self.spans.sort_unstable();
            // Merge in place: overlapping or touching spans become one.
            let mut k = 0;
            for j in 1..self.spans.len() {
                if self.spans[j].0 <= self.spans[k].1 {
                    self.spans[k].1 = self.spans[k].1.max(self.spans[j].1);
                } else {
                    k += 1;
                    self.spans[k] = self.spans[j];
                }
            }
            self.spans.truncate(k + 1);
            for r in ra..rb {
                for &(a, e) in &self.spans {
                    self.runs.push(Run {
                        row: (r - r0) as u32,
                        c0: (a - c0) as u32,
                        c1: (e - c0) as u32,
                    });
                }
            }
        }
    }

    /// The bounding rectangle (channel-region px) of `self.runs` of an image at `rect`; width 0 when empty.
    pub(super) fn runs_rect(
        &self,
        rect: (usize, usize, usize, usize),
    ) -> (usize, usize, usize, usize) {
        let (Some(first), Some(last)) = (self.runs.first(), self.runs.last()) else {
            return (0, 0, 0, 0);
        };
        let (a, e) = self
            .runs
            .iter()
            .fold((u32::MAX, 0), |(a, e), r| (a.min(r.c0), e.max(r.c1)));
        (
            rect.0 + a as usize,
            rect.1 + first.row as usize,
            (e - a) as usize,
            (last.row - first.row) as usize + 1,
        )
    }
}

/// One fit's expected photoelectrons (no background) over the part of each channel region its model
/// reaches ([`JointFitter::refine_frame`]).
#[derive(Debug, Clone, Default)]
pub(super) struct FitImage {
    /// Per channel: first column, first row, width, height (px, channel region; width 0 = nothing).
    pub(super) rect: [(usize, usize, usize, usize); 2],
    /// Per channel: the PSF values (fraction of the photons per pixel, row-major over `rect`) and the
    /// photons they scale to (e⁻, the fit's photons × the channel's share).
    pub(super) v: [Vec<f32>; 2],
    pub(super) scale: [f32; 2],
}

impl FitImage {
    /// `canvas += sign · image` (canvas row length: the width of `chan[c]`). In `f32` like the images: the
    /// residue a subtraction leaves (≈ 1e-7 of the sum) is far below a photon.
    pub(super) fn add_to(
        &self,
        canvas: &mut [Vec<f32>; 2],
        chan: &[ndarray::Array2<f32>; 2],
        sign: f32,
    ) {
        for c in 0..2 {
            let (c0, r0, bw, bh) = self.rect[c];
            let w = chan[c].dim().1;
            let k = sign * self.scale[c];
            for r in 0..bh {
                let o = (r0 + r) * w + c0;
                for (d, &v) in canvas[c][o..o + bw]
                    .iter_mut()
                    .zip(&self.v[c][r * bw..(r + 1) * bw])
                {
                    *d += k * v;
                }
            }
        }
    }

    /// As [`Self::add_to`] on channel `c` only, and there only on `runs` (relative to the image's
    /// rectangle, inside it).
    pub(super) fn add_runs_to(
        &self,
        canvas: &mut [Vec<f32>; 2],
        chan: &[ndarray::Array2<f32>; 2],
        sign: f32,
        c: usize,
        runs: &[Run],
    ) {
        let (c0, r0, bw, _) = self.rect[c];
        let w = chan[c].dim().1;
        let k = sign * self.scale[c];
        for run in runs {
            let (row, a, e) = (run.row as usize, run.c0 as usize, run.c1 as usize);
            let o = (r0 + row) * w + c0;
            for (d, &v) in canvas[c][o + a..o + e]
                .iter_mut()
                .zip(&self.v[c][row * bw + a..row * bw + e])
            {
                *d += k * v;
            }
        }
    }
}

impl JointFitter<ProfileGeometry> {
    /// Give each channel's canvas the size of its region in `chan`, all zeros where it is new.
    pub(super) fn size_canvas(
        canvas: &mut [Vec<f32>; 2],
        dims: &mut [(usize, usize); 2],
        chan: &[ndarray::Array2<f32>; 2],
    ) {
        for c in 0..2 {
            let d = chan[c].dim();
            if dims[c] != d || canvas[c].len() != d.0 * d.1 {
                canvas[c].clear();
                canvas[c].resize(d.0 * d.1, 0.0);
                dims[c] = d;
            }
        }
    }

    /// Zero the rectangles of the canvas written since it was last cleared (the whole canvas when they add
    /// up to more: in a crowded frame the images overlap many times over).
    pub(super) fn clear_touched(s: &mut MleScratch) {
        for c in 0..2 {
            let area: usize = s.touched.iter().map(|r| r[c].2 * r[c].3).sum();
            if area >= s.canvas[c].len() {
                s.canvas[c].fill(0.0);
                for r in &mut s.touched {
                    r[c] = (0, 0, 0, 0);
                }
            }
        }
        for rect in &s.touched {
            for c in 0..2 {
                let (c0, r0, bw, bh) = rect[c];
                let w = s.canvas_dims[c].1;
                for r in r0..r0 + bh {
                    s.canvas[c][r * w + c0..r * w + c0 + bw].fill(0.0);
                }
            }
        }
        s.touched.clear();
        s.model_kept = false;
        s.tentative_in_model = false;
    }

    /// The image (photons × PSF, no background) of fit `f` over the part of each channel region of `chan`
    /// that its model reaches (the pixels whose spline stencil lies inside the sample box, around the
    /// predicted image centre), into `out`. The PSF is evaluated straight into the image's buffers and
    /// scaled where the image is used (no copy, no zero-filled margin).
    pub(super) fn fit_image(
        &self,
        f: &MleFit,
        chan: &[ndarray::Array2<f32>; 2],
        out: &mut FitImage,
        s: &mut MleScratch,
    ) {
        let p = f.params;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        for c in 0..2 {
            // (The buffer keeps its length: most images have the same size, so that evaluating into it
            // needs no zero fill.)
            out.rect[c] = (0, 0, 0, 0);
            let ((px, py), _) = centres[c];
            let Some((c0, r0, bw, bh)) = self.image_rect(c, px, py, chan) else {
                continue;
            };
            let mut win = crate::profile::spline::PsfWindow {
                v: std::mem::take(&mut out.v[c]),
                ..Default::default()
            };
            self.model.psf[c].eval_values(
                px,
                py,
                p[2],
                c0 as i64,
                r0 as i64,
                bw,
                bh,
                &mut win,
                &mut s.spline,
            );
            win.v.truncate(bw * bh);
            out.v[c] = win.v;
            out.scale[c] = (p[3] * self.frac(c)) as f32;
            out.rect[c] = (c0, r0, bw, bh);
        }
    }

    /// The rectangle (first column, first row, width, height; px in channel `c`'s region of `chan`) that the
    /// model of an emitter imaged at `(px, py)` reaches: the pixels whose spline stencil lies inside the
    /// sample box (elsewhere the model is 0). `None` when it misses the region.
    pub(super) fn image_rect(
        &self,
        c: usize,
        px: f64,
        py: f64,
        chan: &[ndarray::Array2<f32>; 2],
    ) -> Option<(usize, usize, usize, usize)> {
        let (nx, ny) = self.model.psf[c].window_px();
        let (oy, ox) = self.model.psf[c].origin_px();
        let (h, w) = chan[c].dim();
        // Pixel q has sample coordinate q − px + ox (see `SplinePsf::eval_runs_inline`), whose
        // stencil lies inside the box when 0 ≤ q + ⌊ox − px⌋ ≤ n − 2.
        let (fx, fy) = ((ox - px).floor(), (oy - py).floor());
        if !(fx.is_finite() && fy.is_finite()) {
            return None;
        }
        let clip = |a: f64, n: usize| a.clamp(0.0, n as f64) as usize;
        let (c0, c1) = (clip(-fx, w), clip(nx as f64 - 1.0 - fx, w));
        let (r0, r1) = (clip(-fy, h), clip(ny as f64 - 1.0 - fy, h));
        (c0 < c1 && r0 < r1).then_some((c0, r0, c1 - c0, r1 - r0))
    }

    /// Fit `f`'s image added to `canvas` only where rows `from..` of the last neighbour pass read it
    /// (`reads`, see [`CanvasReads`]); the rectangles written are appended to `touched`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn add_image_for_reads(
        &self,
        f: &MleFit,
        chan: &[ndarray::Array2<f32>; 2],
        canvas: &mut [Vec<f32>; 2],
        reads: &mut CanvasReads,
        from: usize,
        touched: &mut Vec<[(usize, usize, usize, usize); 2]>,
        spline: &mut SplineScratch,
    ) {
        let p = f.params;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        let mut written = [(0, 0, 0, 0); 2];
        for c in 0..2 {
            let ((px, py), _) = centres[c];
            let Some(rect) = self.image_rect(c, px, py, chan) else {
                continue;
            };
            reads.runs_for(from, c, rect, self.opts.window_px);
            if reads.runs.is_empty() {
                continue;
            }
            let (c0, r0, bw, bh) = rect;
            self.model.psf[c].eval_values_runs(
                px,
                py,
                p[2],
                c0 as i64,
                r0 as i64,
                bw,
                bh,
                &reads.runs,
                &mut reads.vals,
                spline,
            );
            let w = chan[c].dim().1;
            let k = (p[3] * self.frac(c)) as f32;
            let mut at = 0;
            for run in &reads.runs {
                let (a, e) = (run.c0 as usize, run.c1 as usize);
                let o = (r0 + run.row as usize) * w + c0;
                for (d, &v) in canvas[c][o + a..o + e]
                    .iter_mut()
                    .zip(&reads.vals.v[at..at + e - a])
                {
                    *d += k * v;
                }
                at += e - a;
            }
            written[c] = reads.runs_rect(rect);
        }
        if written.iter().any(|r| r.2 > 0) {
            touched.push(written);
        }
    }
}
