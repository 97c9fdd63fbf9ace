//! The figure of a design sweep: heat maps of mean σz and mean σxy over (δ, α) with the optimum marked,
//! and σz(z) of the optimum and of the current setup.

use image::RgbImage;

use super::DesignReport;
use crate::instrument::crlb::CrlbReport;
use crate::io::colormap::Colormap;
use crate::io::plot::{render, render_heatmap, tile, Heatmap, Plot, Series, Style, PALETTE};

/// Figure size (px): two heat maps side by side above one line plot.
pub const FIGURE_SIZE_PX: (u32, u32) = (1400, 1000);

/// Colour range of a heat map: the smallest value up to 3× it (the worst designs saturate, so that the
/// region of the optimum keeps its contrast).
fn range(values: &[f64]) -> Option<(f64, f64)> {
    let lo = values
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min);
    let hi = values
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    (lo.is_finite() && hi > lo).then(|| (lo, hi.min(3.0 * lo)))
}

/// Render the figure of `report`; `current` is the current setup's bound (`ckm crlb` of the setup) under the
/// same conditions.
pub fn design_figure(report: &DesignReport, current: Option<&CrlbReport>) -> RgbImage {
    let p = &report.params;
    let nd = p.separations_nm.len();
    let x_um: Vec<f64> = p.separations_nm.iter().map(|d| d / 1000.0).collect();
    let marker = report.optimum.map(|i| (i % nd, i / nd));
    let grid = |f: &dyn Fn(usize) -> Option<f64>| -> Vec<f64> {
        (0..report.points.len())
            .map(|i| f(i).unwrap_or(f64::NAN))
            .collect()
    };
    let sz = grid(&|i| report.points[i].mean.sigma_z_nm);
    let sxy = grid(&|i| report.points[i].mean_sigma_xy_nm);
    let head = format!(
        "{} aperture, z {} to {} µm",
        p.aperture.name(),
        p.z_min_nm / 1000.0,
        p.z_max_nm / 1000.0
    );
    let map = |title: String, label: &str, values: Vec<f64>| Heatmap {
        title,
        x_label: "plane separation [µm]".into(),
        y_label: "mask alpha [waves]".into(),
        value_label: label.into(),
        x_values: x_um.clone(),
        y_values: p.alphas_waves.clone(),
        range: range(&values),
        values,
        colormap: Colormap::Viridis,
        marker,
    };
    let (w, h) = FIGURE_SIZE_PX;
    let top = h * 11 / 20;
    let left = render_heatmap(
        &map(format!("mean σz, {head}"), "mean σz [nm]", sz),
        w / 2,
        top,
    );
    let right = render_heatmap(
        &map(format!("mean σxy, {head}"), "mean σxy [nm]", sxy),
        w / 2,
        top,
    );
    let mut series = Vec::new();
    if let Some(i) = report.optimum {
        let q = &report.points[i];
        series.push(Series {
            name: format!(
                "optimum: alpha {} waves, separation {} µm",
                q.alpha_waves,
                q.separation_nm / 1000.0
            ),
            points: report
                .z_nm
                .iter()
                .zip(&q.sigma_z_nm)
                .map(|(&z, s)| (z / 1000.0, s.unwrap_or(f64::NAN)))
                .collect(),
            style: Style::Line,
            color: PALETTE[0],
        });
    }
    if let Some(c) = current {
        series.push(Series {
            name: "current setup".into(),
            points: c
                .z_nm
                .iter()
                .zip(&c.sigma_z_nm)
                .map(|(&z, s)| (z / 1000.0, s.unwrap_or(f64::NAN)))
                .collect(),
            style: Style::Line,
            color: PALETTE[1],
        });
    }
    let curves = render(
        &Plot {
            title: format!(
                "σz(z), {} photons, background {} e-/px/channel",
                p.photons, p.background
            ),
            x_label: "z [µm]".into(),
            y_label: "σz [nm]".into(),
            series,
        },
        w,
        h - top,
    );
    tile(
        &[(0, 0, &left), (w / 2, 0, &right), (0, top, &curves)],
        w,
        h,
    )
}
