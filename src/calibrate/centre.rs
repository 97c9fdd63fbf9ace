//! Where the PSF windows sit on a bead. The cubic mask sends most of a PSF's light far from the emitter
//! (rays land up to `3α·λ/NA` from it along both axes, all on one side), so a window centred on the bead
//! holds only part of the light, and the spline model then misses what the data hold. Every window of the
//! calibration (PSF stacks, in-focus PSFs, spline stacks) is therefore placed on the PSF's bulk: the bead's
//! reference point sits at the window's `origin` (row, col px), which the profile stores as `origin_px` and
//! every reader of the windows uses.

use crate::calibrate::CalibrateError;
use rayon::prelude::*;

use crate::instrument::psf::{predicted_cubic_shift_nm, Deriv, PsfModel};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::pupil_from_setup;
use crate::util::geometry::Rect;

/// Energies within this fraction of the emitter's light of the best window count as equally good; among
/// them the window nearest the light's centroid is taken (a window that already holds all the light is
/// then centred on it instead of touching one edge).
const ENERGY_TIE: f64 = 1e-4;

/// The model PSF at focus on a square grid, the emitter at a pixel centre.
struct ModelImage {
    /// Grid side (px).
    side: usize,
    /// Row-major values (fraction of the emitter's light per pixel).
    v: Vec<f64>,
    /// Emitter position on the grid (x, y px; pixel centres at k + 0.5).
    emitter: (f64, f64),
}

/// The setup's model PSF at focus (where each channel's in-focus PSF and its turning point are), on a grid
/// holding its whole domain.
fn model_image(setup: &Setup) -> Result<ModelImage, CalibrateError> {
    let m = PsfModel::new(&pupil_from_setup(setup), setup.pixel_size_nm, -1.0, 1.0, 0)
        .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
    model_image_at(&m, 0.0)
}

/// The model PSF `m` at `defocus_nm` on a square grid holding its whole domain, the emitter at a pixel
/// centre.
fn model_image_at(m: &PsfModel, defocus_nm: f64) -> Result<ModelImage, CalibrateError> {
    let mut s = m.scratch();
    let spec = m.spectrum(defocus_nm, false, &mut s);
    let p = m.pixel_nm();
    let (cx, cy) = m.centre_offset_nm();
    // The domain (side n, centred on emitter + ray-box centre) inside a grid with 2 px to spare.
    let side = m.domain_px() + 4;
    let at = |c: f64| ((0.5 * side as f64 - c / p).floor() + 0.5) * p;
    let (xe, ye) = (at(cx), at(cy));
    let roi = Rect {
        x: 0,
        y: 0,
        width: side,
        height: side,
    };
    let mut v = vec![0.0; side * side];
    m.render_roi(&spec, xe, ye, &roi, Deriv::Value, &mut s, &mut v)
        .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
    Ok(ModelImage {
        side,
        v,
        emitter: (xe / p, ye / p),
    })
}

impl ModelImage {
    /// Sum of the pixels of the `window × window` box whose first pixel is (col `c0`, row `r0`); pixels
    /// outside the grid hold no light.
    fn box_sum(&self, c0: i64, r0: i64, window: usize) -> f64 {
        let n = self.side as i64;
        let (ca, cb) = (
            c0.clamp(0, n) as usize,
            (c0 + window as i64).clamp(0, n) as usize,
        );
        let (ra, rb) = (
            r0.clamp(0, n) as usize,
            (r0 + window as i64).clamp(0, n) as usize,
        );
        (ra..rb)
            .map(|r| {
                self.v[r * self.side + ca..r * self.side + cb]
                    .iter()
                    .sum::<f64>()
            })
            .sum()
    }

    /// The image as it appears through the linear map `a` (row-major 2×2, channel-1 px → this channel's px,
    /// about the emitter): a grid twice as large, the emitter at the same place relative to its centre,
    /// each pixel sampled bilinearly at its pre-image. The identity returns the image itself.
    fn mapped(&self, a: [[f64; 2]; 2]) -> ModelImage {
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        let identity = a == [[1.0, 0.0], [0.0, 1.0]];
        if identity || !(det.is_finite() && det.abs() > 1e-9) {
            return ModelImage {
                side: self.side,
                v: self.v.clone(),
                emitter: self.emitter,
            };
        }
        let inv = [
            [a[1][1] / det, -a[0][1] / det],
            [-a[1][0] / det, a[0][0] / det],
        ];
        let n = self.side;
        let side = 2 * n;
        let shift = 0.5 * n as f64;
        let emitter = (self.emitter.0 + shift, self.emitter.1 + shift);
        let sample = |x: f64, y: f64| -> f64 {
            // Bilinear between pixel centres.
            let (fx, fy) = (x - 0.5, y - 0.5);
            let (x0, y0) = (fx.floor(), fy.floor());
            let (tx, ty) = (fx - x0, fy - y0);
            let px = |c: f64, r: f64| -> f64 {
                if c < 0.0 || r < 0.0 || c >= n as f64 || r >= n as f64 {
                    0.0
                } else {
                    self.v[r as usize * n + c as usize]
                }
            };
            (1.0 - ty) * ((1.0 - tx) * px(x0, y0) + tx * px(x0 + 1.0, y0))
                + ty * ((1.0 - tx) * px(x0, y0 + 1.0) + tx * px(x0 + 1.0, y0 + 1.0))
        };
        let mut v = vec![0.0; side * side];
        for r in 0..side {
            for c in 0..side {
                let (dx, dy) = (c as f64 + 0.5 - emitter.0, r as f64 + 0.5 - emitter.1);
                let (ux, uy) = (
                    inv[0][0] * dx + inv[0][1] * dy,
                    inv[1][0] * dx + inv[1][1] * dy,
                );
                v[r * side + c] = sample(self.emitter.0 + ux, self.emitter.1 + uy) / det.abs();
            }
        }
        ModelImage { side, v, emitter }
    }

    /// The origin (row, col px) of the `window × window` placement holding the most light (ties within
    /// [`ENERGY_TIE`]: the one whose centre is nearest the light's centroid), the emitter at least 1 px
    /// inside the window.
    fn best_origin(&self, window: usize) -> (f64, f64) {
        let n = self.side;
        // Summed-area table with a zero first row and column.
        let mut sat = vec![0.0; (n + 1) * (n + 1)];
        let (mut m0, mut mx, mut my) = (0.0, 0.0, 0.0);
        for r in 0..n {
            let mut row = 0.0;
            for c in 0..n {
                let v = self.v[r * n + c];
                row += v;
                sat[(r + 1) * (n + 1) + c + 1] = sat[r * (n + 1) + c + 1] + row;
                m0 += v;
                mx += v * (c as f64 + 0.5);
                my += v * (r as f64 + 0.5);
            }
        }
        let centroid = if m0 > 0.0 {
            (mx / m0, my / m0)
        } else {
            self.emitter
        };
        let clamp = |k: i64| k.clamp(0, n as i64) as usize;
        let energy = |c0: i64, r0: i64| {
            let (a, b) = (clamp(c0), clamp(c0 + window as i64));
            let (u, d) = (clamp(r0), clamp(r0 + window as i64));
            sat[d * (n + 1) + b] - sat[u * (n + 1) + b] - sat[d * (n + 1) + a]
                + sat[u * (n + 1) + a]
        };
        // The emitter's pixel is (ex, ey); the window's first pixel ranges so that it lies ≥ 1 px inside.
        let (ex, ey) = (self.emitter.0.floor() as i64, self.emitter.1.floor() as i64);
        let w = window as i64;
        let range = |e: i64| (e - w + 2)..=(e - 1);
        let mut all = Vec::with_capacity(window * window);
        let mut best = f64::NEG_INFINITY;
        for r0 in range(ey) {
            for c0 in range(ex) {
                let e = energy(c0, r0);
                best = best.max(e);
                all.push((e, c0, r0));
            }
        }
        let half = 0.5 * window as f64;
        let dist =
            |c0: i64, r0: i64| (c0 as f64 + half - centroid.0).hypot(r0 as f64 + half - centroid.1);
        let pick = all
            .iter()
            .filter(|t| t.0 >= best - ENERGY_TIE)
            .min_by(|a, b| dist(a.1, a.2).total_cmp(&dist(b.1, b.2)))
            .map_or((ex - w / 2, ey - w / 2), |t| (t.1, t.2));
        (
            self.emitter.1 - pick.1 as f64,
            self.emitter.0 - pick.0 as f64,
        )
    }
}

/// Origins (row, col px) of `window`-sided windows on the PSF's bulk in both channels: channel 1 from the
/// setup's model PSF at focus, channel 2 from the same PSF seen through `linear` (the linear part of the
/// channel-1 → channel-2 map: rotation, scale or mirror of the relay; the mask sits before the split, so
/// channel 2 images the same pupil through it). The in-focus PSF is the reference because the stacks are
/// registered on the tracked bead, which follows the PSF as it translates with depth, and the cubic PSF
/// keeps its shape through focus.
///
/// The placement maximises the model light inside the window rather than centring the window on the
/// light's centroid or on the rays' bounding box: both leave light out when the window is smaller than the
/// PSF (the centroid is pulled towards the bright main lobe, the ray box ignores where the light is), and
/// the maximum is the placement that leaves least light outside the model.
///
/// # Errors
/// Setup optics the PSF model rejects.
pub(super) fn bulk_origins(
    setup: &Setup,
    window: usize,
    linear: [[f64; 2]; 2],
) -> Result<[(f64, f64); 2], CalibrateError> {
    let img = model_image(setup)?;
    let o1 = img.best_origin(window);
    let o2 = img.mapped(linear).best_origin(window);
    Ok([o1, o2])
}

/// Fraction of the setup's in-focus model PSF inside a `window × window` window whose origin (the
/// emitter's place in it, row/col px) is `origin`.
///
/// # Errors
/// Setup optics the PSF model rejects.
pub fn model_energy_in_window(
    setup: &Setup,
    window: usize,
    origin: (f64, f64),
) -> Result<f64, CalibrateError> {
    let m = PsfModel::new(&pupil_from_setup(setup), setup.pixel_size_nm, -1.0, 1.0, 0)
        .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
    let mut s = m.scratch();
    let spec = m.spectrum(0.0, false, &mut s);
    let p = m.pixel_nm();
    let roi = Rect {
        x: 0,
        y: 0,
        width: window,
        height: window,
    };
    let mut v = vec![0.0; window * window];
    m.render_roi(
        &spec,
        origin.1 * p,
        origin.0 * p,
        &roi,
        Deriv::Value,
        &mut s,
        &mut v,
    )
    .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))
}

/// Depths at which [`window_energy`] renders the model PSF; energies between them are interpolated
/// linearly (the fraction changes by ≲ 1 % per µm of defocus).
const ENERGY_DEPTHS: usize = 25;

/// Fraction of an emitter's light inside each channel's `window × window` window (origin `origins[c]`,
/// row/col px) at each defocus of `defocus_nm[c]` (nm, object side), from the setup's model PSF: the window
/// follows the PSF's translation with defocus (the quadratic law, through `linear` in channel 2) as the
/// calibration's windows follow the tracked bead. These are the sums the spline model's planes are given,
/// so that its fitted photon count is the emitter's light, not the part of it inside the window.
///
/// # Errors
/// Setup optics the PSF model rejects; an empty defocus list.
pub(super) fn window_energy(
    setup: &Setup,
    window: usize,
    origins: [(f64, f64); 2],
    linear: [[f64; 2]; 2],
    defocus_nm: [&[f64]; 2],
) -> Result<[Vec<f64>; 2], CalibrateError> {
    let all = defocus_nm.iter().flat_map(|d| d.iter().copied());
    let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), d| {
        (a.min(d), b.max(d))
    });
    if !(lo.is_finite() && hi.is_finite()) {
        return Err(CalibrateError::Input(
            "no finite defocus for the window energy".into(),
        ));
    }
    let pupil = pupil_from_setup(setup);
    let m = PsfModel::new(&pupil, setup.pixel_size_nm, lo - 1.0, hi + 1.0, 0)
        .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
    let p = m.pixel_nm();
    let n = if hi > lo { ENERGY_DEPTHS } else { 1 };
    let depths: Vec<f64> = (0..n)
        .map(|i| {
            if n == 1 {
                lo
            } else {
                lo + (hi - lo) * i as f64 / (n - 1) as f64
            }
        })
        .collect();
    let samples: Vec<Result<[f64; 2], CalibrateError>> = depths
        .par_iter()
        .map(|&d| {
            let img = model_image_at(&m, d)?;
            let (sx, sy) = predicted_cubic_shift_nm(&pupil, d);
            let (sx, sy) = (sx / p, sy / p);
            let mut e = [0.0; 2];
            for (c, out) in e.iter_mut().enumerate() {
                let (im, (dx, dy)) = if c == 0 {
                    (img.mapped([[1.0, 0.0], [0.0, 1.0]]), (sx, sy))
                } else {
                    (
                        img.mapped(linear),
                        (
                            linear[0][0] * sx + linear[0][1] * sy,
                            linear[1][0] * sx + linear[1][1] * sy,
                        ),
                    )
                };
                let o = origins[c];
                let c0 = (im.emitter.0 + dx - o.1).round() as i64;
                let r0 = (im.emitter.1 + dy - o.0).round() as i64;
                *out = im.box_sum(c0, r0, window);
            }
            Ok(e)
        })
        .collect();
    let samples: Vec<[f64; 2]> = samples.into_iter().collect::<Result<_, _>>()?;
    let at = |c: usize, d: f64| -> f64 {
        if n == 1 {
            return samples[0][c];
        }
        let t = ((d - lo) / (hi - lo) * (n - 1) as f64).clamp(0.0, (n - 1) as f64);
        let i = (t.floor() as usize).min(n - 2);
        let f = t - i as f64;
        let v = (1.0 - f) * samples[i][c] + f * samples[i + 1][c];
        v.clamp(1e-6, 1.0)
    };
    Ok([
        defocus_nm[0].iter().map(|&d| at(0, d)).collect(),
        defocus_nm[1].iter().map(|&d| at(1, d)).collect(),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    const IDENTITY: [[f64; 2]; 2] = [[1.0, 0.0], [0.0, 1.0]];

    #[test]
    fn bulk_window_holds_the_most_light_and_beats_the_bead_centred_one() {
        let setup = Setup::demo();
        for window in [31usize, 63, 81] {
            let [o, _] = bulk_origins(&setup, window, IDENTITY).expect("origins");
            let centred = (window as f64 / 2.0, window as f64 / 2.0);
            let e_bulk = model_energy_in_window(&setup, window, o).expect("energy");
            let e_centred = model_energy_in_window(&setup, window, centred).expect("energy");
            // No whole-pixel move of the window that keeps the emitter ≥ 1 px inside holds more light
            // (rendered independently of the search).
            let inside = |v: f64| (1.5..=window as f64 - 1.5).contains(&v);
            for (dr, dc) in [
                (-1.0, 0.0),
                (1.0, 0.0),
                (0.0, -1.0),
                (0.0, 1.0),
                (-3.0, -3.0),
                (3.0, 3.0),
            ] {
                let moved = (o.0 + dr, o.1 + dc);
                if !(inside(moved.0) && inside(moved.1)) {
                    continue;
                }
                let e = model_energy_in_window(&setup, window, moved).expect("energy");
                assert!(e <= e_bulk + 2.0 * ENERGY_TIE, "w {window}: {e} > {e_bulk}");
            }
            assert!(
                e_bulk > e_centred + 0.1,
                "w {window}: {e_bulk} vs centred {e_centred}"
            );
            // A 63 px window on the bulk holds nearly all of the thesis instrument's light (≈ 70 % centred).
            if window == 63 {
                assert!(e_bulk > 0.95, "w 63: {e_bulk}");
            }
            // The light lies up-left of the emitter (the mask's rays land at negative x and y): the emitter
            // sits right of and below the window centre.
            assert!(
                o.0 > centred.0 && o.1 > centred.1,
                "w {window}: origin {o:?}"
            );
        }
    }

    #[test]
    fn window_energy_follows_the_translating_psf_and_falls_with_defocus() {
        let setup = Setup::demo();
        let w = 63;
        let [o, _] = bulk_origins(&setup, w, IDENTITY).expect("origins");
        let d = [-8000.0, -4000.0, 0.0, 4000.0, 8000.0];
        let [e, e2] = window_energy(&setup, w, [o, o], IDENTITY, [&d, &d]).expect("energy");
        assert_eq!(e, e2, "identity map: both channels alike");
        // At focus: the same light as the in-focus window rendered directly.
        let direct = model_energy_in_window(&setup, w, o).expect("energy");
        assert!((e[2] - direct).abs() < 2e-3, "{} vs {direct}", e[2]);
        // The cubic PSF widens slowly with defocus, so a window that follows it loses light slowly and
        // symmetrically; a window that stayed put would lose the PSF (it moves ≈ 10 px at 8 µm).
        assert!(e[1] < e[2] && e[0] < e[1], "{e:?}");
        assert!(
            (e[0] - e[4]).abs() < 0.02 && (e[1] - e[3]).abs() < 0.02,
            "{e:?}"
        );
        assert!(e[0] > 0.75, "{e:?}");
    }

    #[test]
    fn mapped_origins_follow_a_mirror_exactly() {
        // A mirror of x maps the best window of channel 1 to the mirrored window of channel 2.
        let setup = Setup::demo();
        let w = 63;
        let [o1, o2] = bulk_origins(&setup, w, [[-1.0, 0.0], [0.0, 1.0]]).expect("origins");
        assert!((o2.0 - o1.0).abs() < 1.01, "rows {o1:?} {o2:?}");
        assert!(
            (o2.1 - (w as f64 - o1.1)).abs() < 1.01,
            "cols {o1:?} {o2:?}"
        );
        // The identity gives the same origin in both channels.
        let [a, b] = bulk_origins(&setup, w, IDENTITY).expect("origins");
        assert_eq!(a, b);
    }
}
