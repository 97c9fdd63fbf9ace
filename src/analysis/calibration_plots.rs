//! Diagnostic figures of a calibration profile (used by `ckm calibration plots` and the service's
//! `GET /v1/calibrations/{id}/plots/{name}.png`).
//!
//! Everything is recomputed from the profile's files (`profile.json`, `fiducials.csv`, `psf_focus_*.tif`):
//! * `disparity_vs_z` — each bead's signed disparity `u·(p₂ − F(p₁))·pixel` (nm) per plane, with `F` the
//!   focus channel map and `u` the disparity direction, the per-plane mean, and the table curve `d(z)` over
//!   the usable range (and, lighter, over the whole stack);
//! * `z_residuals` — table z − stage z of every bead and plane inside the usable range (nm), with the
//!   per-plane rms; the overall rms matches the profile's `lut_residual_nm`;
//! * `lateral_shift` — both channels' lateral tables (x and y shift, px, relative to the turning point);
//! * `widths_vs_z` — median fitted σx, σy (px) of each channel per plane;
//! * `psf_focus` — the two in-focus PSFs side by side, log-scaled grey (three decades);
//! * `map_residuals` — bead positions at the focus plane (channel 1, px) with the focus map's residual
//!   vectors `p₂ − F(p₁)` (mean removed), magnified;
//! * `map_error` — the channel map's leave-one-out error across the channel-1 field (nm, a heat map; see
//!   [`crate::analysis::calibration_report`]) with every bead pair the calibration found, marked by what
//!   became of it (used, edge, crowded, aggregate, lost, no-focus).

use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::analysis::calibration_report::map_error_field;
use crate::io::colormap::Colormap;
use crate::io::plot::{
    grey_panels, render, render_heat_map, HeatLayer, Plot, Series, Style, PALETTE,
};
use crate::profile::beads::BeadStatus;
use crate::profile::{Profile, ProfileError};

/// Errors drawing the calibration figures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CalibrationPlotError {
    /// The profile cannot be loaded or its focus map is invalid.
    #[error(transparent)]
    Profile(#[from] ProfileError),
    /// `fiducials.csv` cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// `fiducials.csv` is malformed or inconsistent with the profile.
    #[error("{0}")]
    Fiducials(String),
}

/// One row of `fiducials.csv`: bead index, plane index, stage z (nm), channel-1 and channel-2 positions (px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FiducialRow {
    /// Bead index.
    pub bead: usize,
    /// Plane index (0-based).
    pub plane: usize,
    /// Stage depth of the plane (nm).
    pub z_nm: f64,
    /// Channel-1 position (px, channel region, first pixel centre 0.5).
    pub p1: (f64, f64),
    /// Channel-2 position (px, channel region).
    pub p2: (f64, f64),
}

/// Read `fiducials.csv` (header `bead,plane,z_nm,x1_px,y1_px,x2_px,y2_px`).
///
/// # Errors
/// I/O errors; a wrong header or a malformed row ([`CalibrationPlotError::Fiducials`]).
pub fn read_fiducials(path: &Path) -> Result<Vec<FiducialRow>, CalibrationPlotError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibrationPlotError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut lines = text.lines();
    let header = lines.next().unwrap_or("").trim();
    if header != "bead,plane,z_nm,x1_px,y1_px,x2_px,y2_px" {
        return Err(CalibrationPlotError::Fiducials(format!(
            "{}: unexpected header {header:?}",
            path.display()
        )));
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let bad = || {
            CalibrationPlotError::Fiducials(format!(
                "{}: line {}: malformed row {line:?}",
                path.display(),
                i + 2
            ))
        };
        if f.len() != 7 {
            return Err(bad());
        }
        let int = |s: &str| s.trim().parse::<usize>().map_err(|_| bad());
        let num = |s: &str| s.trim().parse::<f64>().map_err(|_| bad());
        rows.push(FiducialRow {
            bead: int(f[0])?,
            plane: int(f[1])?,
            z_nm: num(f[2])?,
            p1: (num(f[3])?, num(f[4])?),
            p2: (num(f[5])?, num(f[6])?),
        });
    }
    Ok(rows)
}

fn series(name: &str, points: Vec<(f64, f64)>, style: Style, color: [u8; 3]) -> Series {
    Series {
        name: name.to_string(),
        points,
        style,
        color,
    }
}

/// Light version of a colour (for background data).
fn light(c: [u8; 3]) -> [u8; 3] {
    c.map(|v| (v as u16 + 2 * 255).div_euclid(3) as u8)
}

/// Signed disparity (nm) of every fiducial row, and each bead's channel-1 reference position (nm) as the
/// calibration uses it (its position at the focus plane, else at its first plane).
struct Disparities {
    d_nm: Vec<f64>,
    ref_nm: Vec<(f64, f64)>,
}

/// A candidate reference position: (rank, (x, y) nm).
type RankedPos = (usize, (f64, f64));

fn disparities(p: &Profile, rows: &[FiducialRow]) -> Result<Disparities, CalibrationPlotError> {
    let map = p.focus_map()?;
    let pix = p.setup.pixel_size_nm;
    let u = p.maps.disparity_dir;
    let d_nm = rows
        .iter()
        .map(|r| {
            let m = map.apply(r.p1.0, r.p1.1);
            (u.0 * (r.p2.0 - m.x) + u.1 * (r.p2.1 - m.y)) * pix
        })
        .collect();
    let nb = rows.iter().map(|r| r.bead + 1).max().unwrap_or(0);
    // Per bead: (rank, position nm); rank 0 = the focus plane, else plane + 1 (earliest plane wins).
    let rank = |k: usize| if k == p.maps.focus_plane { 0 } else { k + 1 };
    let mut best: Vec<Option<RankedPos>> = vec![None; nb];
    for r in rows {
        let cand = (rank(r.plane), (r.p1.0 * pix, r.p1.1 * pix));
        let slot = &mut best[r.bead];
        if slot.is_none_or(|b| cand.0 < b.0) {
            *slot = Some(cand);
        }
    }
    let ref_nm = rows
        .iter()
        .map(|r| best[r.bead].map_or((f64::NAN, f64::NAN), |b| b.1))
        .collect();
    Ok(Disparities { d_nm, ref_nm })
}

/// Mean of the values per plane (index = plane); NaN where a plane has none.
fn per_plane_mean(planes: usize, items: impl Iterator<Item = (usize, f64)>) -> Vec<f64> {
    let mut s = vec![0.0; planes];
    let mut n = vec![0usize; planes];
    for (k, v) in items {
        if k < planes && v.is_finite() {
            s[k] += v;
            n[k] += 1;
        }
    }
    s.iter()
        .zip(&n)
        .map(|(s, &n)| if n > 0 { s / n as f64 } else { f64::NAN })
        .collect()
}

/// Curve samples over `[lo, hi]`.
fn sample(lo: f64, hi: f64, n: usize, f: impl Fn(f64) -> f64) -> Vec<(f64, f64)> {
    (0..n)
        .map(|i| {
            let z = lo + (hi - lo) * i as f64 / (n - 1).max(1) as f64;
            (z, f(z))
        })
        .collect()
}

/// Names (without `.png`) of the figures [`calibration_figures`] draws, in order.
pub const CALIBRATION_PLOTS: [&str; 7] = [
    "disparity_vs_z",
    "z_residuals",
    "lateral_shift",
    "widths_vs_z",
    "psf_focus",
    "map_residuals",
    "map_error",
];

/// The diagnostic figures of a profile and the z-residual figure of merit they show.
#[derive(Debug, Clone)]
pub struct CalibrationFigures {
    /// (name from [`CALIBRATION_PLOTS`], image), in the order of [`CALIBRATION_PLOTS`].
    pub images: Vec<(&'static str, RgbImage)>,
    /// rms of table z − stage z over the usable range (nm), recomputed from the fiducials.
    pub z_residual_rms_nm: f64,
    /// Bead-planes that entered [`Self::z_residual_rms_nm`].
    pub z_residual_count: usize,
}

/// Draw every figure of [`CALIBRATION_PLOTS`] for profile `p` and its fiducial rows (`fiducials.csv`), the
/// line plots at `width_px` × `height_px`.
///
/// # Errors
/// A fiducial row names a plane the profile does not have; the focus map is invalid.
pub fn calibration_figures(
    p: &Profile,
    rows: &[FiducialRow],
    width_px: u32,
    height_px: u32,
) -> Result<CalibrationFigures, CalibrationPlotError> {
    let np = p.z_nm.len();
    if let Some(r) = rows.iter().find(|r| r.plane >= np) {
        return Err(CalibrationPlotError::Fiducials(format!(
            "fiducials.csv: plane {} out of range (profile has {np} planes)",
            r.plane
        )));
    }
    let (w, h) = (width_px, height_px);
    let mut images: Vec<(&'static str, RgbImage)> = Vec::with_capacity(CALIBRATION_PLOTS.len());
    let stack = stack_range_nm(p);
    let dis = disparities(p, rows)?;
    images.push((
        "disparity_vs_z",
        render(&disparity_plot(p, rows, &dis, stack), w, h),
    ));
    let (plot, rms, count) = z_residual_plot(p, rows, &dis);
    images.push(("z_residuals", render(&plot, w, h)));
    images.push(("lateral_shift", render(&lateral_plot(p, stack), w, h)));
    images.push(("widths_vs_z", render(&widths_plot(p), w, h)));
    images.push(("psf_focus", psf_panels(p)));
    images.push(("map_residuals", render(&map_residual_plot(p, rows)?, w, h)));
    let (plot, heat) = map_error_plot(p);
    images.push(("map_error", render_heat_map(&plot, &heat, w, h)));
    Ok(CalibrationFigures {
        images,
        z_residual_rms_nm: rms,
        z_residual_count: count,
    })
}

/// The z range of the whole stack (nm): lowest and highest plane.
fn stack_range_nm(p: &Profile) -> (f64, f64) {
    p.z_nm
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &z| {
            (l.min(z), h.max(z))
        })
}

/// Disparity versus z: every bead per plane, the plane means and the table curve d(z) over the usable
/// range (lighter over the whole stack `(zlo_all, zhi_all)`, nm).
fn disparity_plot(
    p: &Profile,
    rows: &[FiducialRow],
    dis: &Disparities,
    (zlo_all, zhi_all): (f64, f64),
) -> Plot {
    let np = p.z_nm.len();
    let (ulo, uhi) = p.z_table.z_range_nm;
    let zd: Vec<(f64, f64)> = rows
        .iter()
        .zip(&dis.d_nm)
        .map(|(r, &d)| (r.z_nm, d))
        .collect();
    let mean_d = per_plane_mean(np, rows.iter().zip(&dis.d_nm).map(|(r, &d)| (r.plane, d)));
    let curve = |z: f64| p.z_table.curve.eval(z);
    Plot {
        title: format!(
            "Disparity vs z ({}), usable {:.0} to {:.0} nm",
            p.summary.z_table_curve, ulo, uhi
        ),
        x_label: "stage z [nm]".into(),
        y_label: "disparity [nm]".into(),
        series: vec![
            series("beads", zd, Style::Points, light(PALETTE[0])),
            series(
                "plane mean",
                p.z_nm.iter().copied().zip(mean_d).collect(),
                Style::Points,
                PALETTE[0],
            ),
            series(
                "",
                sample(zlo_all, zhi_all, 400, curve),
                Style::Line,
                light(PALETTE[1]),
            ),
            series(
                "table d(z)",
                sample(ulo, uhi, 400, curve),
                Style::Line,
                PALETTE[1],
            ),
        ],
    }
}

/// Table z − stage z of every bead-plane inside the usable range, with the per-plane rms; also returns the
/// overall rms (nm) and the number of bead-planes in it.
fn z_residual_plot(p: &Profile, rows: &[FiducialRow], dis: &Disparities) -> (Plot, f64, usize) {
    let np = p.z_nm.len();
    let (ulo, uhi) = p.z_table.z_range_nm;
    let mut resid = Vec::new();
    let mut per_plane: Vec<(usize, f64)> = Vec::new();
    for ((r, &d), &(x, y)) in rows.iter().zip(&dis.d_nm).zip(&dis.ref_nm) {
        if r.z_nm < ulo || r.z_nm > uhi {
            continue;
        }
        let z = p.sections.z_of(&p.z_table, x, y, d).z_nm;
        if z.is_finite() {
            resid.push((r.z_nm, z - r.z_nm));
            per_plane.push((r.plane, (z - r.z_nm).powi(2)));
        }
    }
    let rms = (resid.iter().map(|v| v.1 * v.1).sum::<f64>() / resid.len().max(1) as f64).sqrt();
    let plane_rms: Vec<(f64, f64)> = per_plane_mean(np, per_plane.into_iter())
        .into_iter()
        .enumerate()
        .map(|(k, ms)| (p.z_nm[k], ms.sqrt()))
        .collect();
    let plot = Plot {
        title: format!("Table z - stage z (rms {rms:.1} nm over the usable range)"),
        x_label: "stage z [nm]".into(),
        y_label: "z error [nm]".into(),
        series: vec![
            series("beads", resid.clone(), Style::Points, PALETTE[0]),
            series("plane rms", plane_rms, Style::Line, PALETTE[1]),
        ],
    };
    (plot, rms, resid.len())
}

/// Both channels' lateral tables (x and y shift, px) over the whole stack `(zlo_all, zhi_all)` (nm).
fn lateral_plot(p: &Profile, (zlo_all, zhi_all): (f64, f64)) -> Plot {
    let mut lat = Vec::new();
    for c in 0..2 {
        let t = &p.lateral[c];
        lat.push(series(
            &format!("ch{} x", c + 1),
            sample(zlo_all, zhi_all, 400, |z| t.x.eval(z)),
            Style::Line,
            PALETTE[2 * c],
        ));
        lat.push(series(
            &format!("ch{} y", c + 1),
            sample(zlo_all, zhi_all, 400, |z| t.y.eval(z)),
            Style::Line,
            PALETTE[2 * c + 1],
        ));
    }
    Plot {
        title: format!(
            "Lateral shift vs z (turning points {:.0} nm, {:.0} nm)",
            p.lateral[0].turning_point_nm, p.lateral[1].turning_point_nm
        ),
        x_label: "stage z [nm]".into(),
        y_label: "shift [px]".into(),
        series: lat,
    }
}

/// Median fitted σx, σy (px) of each channel per plane.
fn widths_plot(p: &Profile) -> Plot {
    let mut ws = Vec::new();
    for c in 0..2 {
        let wc = &p.widths_px[c];
        for (axis, pick) in [("x", 0usize), ("y", 1)] {
            let pts: Vec<(f64, f64)> = p
                .z_nm
                .iter()
                .zip(wc)
                .map(|(&z, s)| (z, if pick == 0 { s.0 } else { s.1 }))
                .collect();
            ws.push(series(
                &format!("ch{} σ{axis}", c + 1),
                pts,
                Style::Line,
                PALETTE[2 * c + pick],
            ));
        }
    }
    Plot {
        title: "Fitted widths (median over beads, deconvolved)".into(),
        x_label: "stage z [nm]".into(),
        y_label: "σ [px]".into(),
        series: ws,
    }
}

/// The in-focus PSFs of both channels side by side, log-scaled grey (three decades).
fn psf_panels(p: &Profile) -> RgbImage {
    let names: Vec<String> = (0..p.psf_focus.len())
        .map(|c| {
            format!(
                "ch{} ({}) plane {}",
                c + 1,
                p.setup.channels.get(c).map_or("", |ch| ch.name.as_str()),
                p.psf.deconvolution_plane.get(c).copied().unwrap_or(0)
            )
        })
        .collect();
    let panels: Vec<(&str, ndarray::ArrayView2<'_, f32>)> = names
        .iter()
        .zip(&p.psf_focus)
        .map(|(n, a)| (n.as_str(), a.view()))
        .collect();
    let side = p.psf.window_px.max(1) as u32;
    let zoom = (360 / side).clamp(1, 16);
    grey_panels(&panels, zoom, Some(3.0))
}

/// Bead positions at the focus plane (channel 1, px) with the focus map's residual vectors p₂ − F(p₁)
/// (mean removed), magnified so that the rms vector is about 4 % of the field.
fn map_residual_plot(p: &Profile, rows: &[FiducialRow]) -> Result<Plot, CalibrationPlotError> {
    let map = p.focus_map()?;
    let kf = p.maps.focus_plane;
    let at_focus: Vec<&FiducialRow> = rows.iter().filter(|r| r.plane == kf).collect();
    let res: Vec<(f64, f64)> = at_focus
        .iter()
        .map(|r| {
            let m = map.apply(r.p1.0, r.p1.1);
            (r.p2.0 - m.x, r.p2.1 - m.y)
        })
        .collect();
    let n = res.len().max(1) as f64;
    let mean = (
        res.iter().map(|v| v.0).sum::<f64>() / n,
        res.iter().map(|v| v.1).sum::<f64>() / n,
    );
    let rms_px = (res
        .iter()
        .map(|v| (v.0 - mean.0).powi(2) + (v.1 - mean.1).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    let (cw, ch) = (p.rects[0].width as f64, p.rects[0].height as f64);
    // Magnify so that the rms vector is about 4 % of the field.
    let gain = if rms_px > 0.0 && rms_px.is_finite() {
        let g = 0.04 * cw.max(ch) / rms_px;
        let mag = 10f64.powf(g.log10().floor());
        (g / mag).floor().max(1.0) * mag
    } else {
        1.0
    };
    let mut vec_pts = Vec::new();
    for (r, v) in at_focus.iter().zip(&res) {
        vec_pts.push(r.p1);
        vec_pts.push((
            r.p1.0 + gain * (v.0 - mean.0),
            r.p1.1 + gain * (v.1 - mean.1),
        ));
        vec_pts.push((f64::NAN, f64::NAN));
    }
    let all_beads: Vec<(f64, f64)> = p
        .fiducials
        .focus_positions_px
        .iter()
        .map(|f| (f[0], f[1]))
        .collect();
    Ok(Plot {
        title: format!(
            "Focus map residuals at plane {kf} (rms {:.2} nm)",
            rms_px * p.setup.pixel_size_nm
        ),
        x_label: "x1 [px]".into(),
        y_label: "y1 [px]".into(),
        series: vec![
            series(
                "",
                vec![(0.0, 0.0), (cw, ch)],
                Style::Points,
                [255, 255, 255],
            ),
            series("map fiducials", all_beads, Style::Points, PALETTE[0]),
            series(
                &format!("residual ×{gain}"),
                vec_pts,
                Style::Line,
                PALETTE[1],
            ),
        ],
    })
}

/// The channel map's error across the channel-1 field (the leave-one-out field of
/// [`crate::analysis::calibration_report::map_error_field`], nm) with every bead pair of the ledger marked
/// by its status.
fn map_error_plot(p: &Profile) -> (Plot, HeatLayer) {
    let (cw, ch) = (p.rects[0].width as f64, p.rects[0].height as f64);
    let cell = (cw.max(ch) / 120.0).max(1.0);
    let beads = &p.summary.beads;
    let values = map_error_field(beads, cw, ch, cell);
    let hi = values
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0f64, |a, &v| a.max(v));
    let mut series_list = Vec::new();
    let colours = [
        [0, 0, 0],
        PALETTE[1],
        PALETTE[3],
        PALETTE[4],
        PALETTE[5],
        PALETTE[6],
    ];
    for (st, colour) in BeadStatus::ALL.iter().zip(colours) {
        let pts: Vec<(f64, f64)> = beads
            .iter()
            .filter(|b| b.status == *st)
            .map(|b| (b.p1_px[0], b.p1_px[1]))
            .collect();
        if !pts.is_empty() {
            let name = format!("{} ({})", st.name(), pts.len());
            series_list.push(series(&name, pts, Style::Points, colour));
        }
    }
    let s = &p.summary;
    let title = if beads.is_empty() {
        "Map error: no bead ledger in this profile (recalibrate)".to_string()
    } else {
        format!(
            "Map error ({}): leave-one-out {:.1} nm inside, {:.1} nm hull",
            s.map_model, s.map_loo_residual_nm, s.map_loo_hull_nm
        )
    };
    (
        Plot {
            title,
            x_label: "x1 [px]".into(),
            y_label: "y1 [px]".into(),
            series: series_list,
        },
        HeatLayer {
            values,
            x_range: (0.0, cw),
            y_range: (0.0, ch),
            colormap: Colormap::Viridis,
            value_range: Some((0.0, if hi > 0.0 { hi } else { 1.0 })),
            label: "map error [nm]".into(),
        },
    )
}

/// Load the profile in `dir` and draw its figures ([`calibration_figures`]).
///
/// # Errors
/// The profile or its `fiducials.csv` cannot be read; see [`calibration_figures`].
pub fn calibration_figures_of_dir(
    dir: &Path,
    width_px: u32,
    height_px: u32,
) -> Result<(Profile, CalibrationFigures), CalibrationPlotError> {
    let p = Profile::load(dir)?;
    let rows = read_fiducials(&dir.join("fiducials.csv"))?;
    let figs = calibration_figures(&p, &rows, width_px, height_px)?;
    Ok((p, figs))
}
