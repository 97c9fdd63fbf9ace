//! The calibration quality report: the bead ledger as a table (`ckm calibration show --beads`) and the
//! channel map's error across the field (`map_error.png`).
//!
//! The map-error field is measured, not modelled: every map fiducial's leave-one-out error is the error of
//! the map fitted without it at a place where it had no control point, which is what an emitter there meets.
//! The field at a point is the Gaussian-weighted rms of the fiducials' leave-one-out errors, with a kernel σ
//! of half the fiducials' median nearest-neighbour spacing (so each fiducial speaks for its own
//! neighbourhood); farther than two spacings from every fiducial it is unknown (NaN).

use ndarray::Array2;

use crate::profile::beads::{status_counts, BeadEntry, BeadStatus};

/// The ledger as a fixed-width text table, one line per bead pair (positions px, errors nm; `-` where not
/// measured), preceded by a header and followed by the count of each status.
pub fn bead_table(beads: &[BeadEntry]) -> String {
    let opt = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |x| format!("{x:.d$}"));
    let mut out = format!(
        "{:>4} {:<9} {:>7} {:>7} {:>7} {:>7} {:>6} {:>8} {:>5} {:>10} {:>8}\n",
        "bead",
        "status",
        "x1 px",
        "y1 px",
        "x2 px",
        "y2 px",
        "planes",
        "map nm",
        "where",
        "affine nm",
        "z rms nm"
    );
    for (i, b) in beads.iter().enumerate() {
        let place = match b.map_loo_interior {
            Some(true) => "in",
            Some(false) => "hull",
            None => "-",
        };
        out += &format!(
            "{:>4} {:<9} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>6} {:>8} {:>5} {:>10} {:>8}\n",
            i,
            b.status.name(),
            b.p1_px[0],
            b.p1_px[1],
            b.p2_px[0],
            b.p2_px[1],
            b.planes_tracked,
            opt(b.map_loo_nm, 1),
            place,
            opt(b.affine_loo_nm, 1),
            opt(b.z_rms_nm, 0)
        );
    }
    let counts: Vec<String> = status_counts(beads)
        .iter()
        .filter(|(_, n)| *n > 0)
        .map(|(s, n)| format!("{n} {}", s.name()))
        .collect();
    out += &format!("{} bead pairs: {}\n", beads.len(), counts.join(", "));
    out
}

/// The map-error field (nm) over a channel region of `width_px` × `height_px` in cells of `cell_px` (rows =
/// y, row 0 at y = 0), from the leave-one-out errors of the map fiducials in `beads` (see the module docs);
/// all NaN with fewer than two fiducials.
pub fn map_error_field(
    beads: &[BeadEntry],
    width_px: f64,
    height_px: f64,
    cell_px: f64,
) -> Array2<f64> {
    let fid: Vec<((f64, f64), f64)> = beads
        .iter()
        .filter(|b| b.status == BeadStatus::Used)
        .filter_map(|b| Some(((b.p1_px[0], b.p1_px[1]), b.map_loo_nm?)))
        .filter(|(_, e)| e.is_finite())
        .collect();
    let cell = if cell_px > 0.0 { cell_px } else { 1.0 };
    let nx = (width_px / cell).ceil().max(1.0) as usize;
    let ny = (height_px / cell).ceil().max(1.0) as usize;
    let mut out = Array2::from_elem((ny, nx), f64::NAN);
    if fid.len() < 2 {
        return out;
    }
    let mut nn: Vec<f64> = fid
        .iter()
        .enumerate()
        .map(|(i, (p, _))| {
            fid.iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, (q, _))| (p.0 - q.0).hypot(p.1 - q.1))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    nn.sort_by(f64::total_cmp);
    let spacing = nn[nn.len() / 2].max(1e-6);
    let h = 0.5 * spacing;
    for ((r, c), v) in out.indexed_iter_mut() {
        let (x, y) = ((c as f64 + 0.5) * cell, (r as f64 + 0.5) * cell);
        let (mut sw, mut swe2, mut dmin) = (0.0, 0.0, f64::INFINITY);
        for ((px, py), e) in &fid {
            let d = (x - px).hypot(y - py);
            dmin = dmin.min(d);
            let w = (-0.5 * (d / h).powi(2)).exp();
            sw += w;
            swe2 += w * e * e;
        }
        if dmin <= 2.0 * spacing && sw > 0.0 {
            *v = (swe2 / sw).sqrt();
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn used(x: f64, y: f64, e: f64) -> BeadEntry {
        let mut b = BeadEntry::found(BeadStatus::Used, (x, y), (x + 1.0, y));
        b.map_loo_nm = Some(e);
        b.map_loo_interior = Some(true);
        b
    }

    #[test]
    fn field_follows_the_local_errors_and_is_unknown_far_from_fiducials() {
        // A 4 × 4 grid of fiducials 20 px apart on a 100 × 100 field: 2 nm errors on the left half, 10 nm on
        // the right half.
        let mut beads = Vec::new();
        for i in 0..4 {
            for j in 0..4 {
                let (x, y) = (10.0 + 20.0 * i as f64, 10.0 + 20.0 * j as f64);
                beads.push(used(x, y, if i < 2 { 2.0 } else { 10.0 }));
            }
        }
        beads.push(BeadEntry::found(
            BeadStatus::Crowded,
            (95.0, 95.0),
            (96.0, 95.0),
        ));
        let f = map_error_field(&beads, 100.0, 100.0, 5.0);
        assert_eq!(f.dim(), (20, 20));
        // Near a fiducial of the left column the field is ≈ 2 nm, of the right column ≈ 10 nm (the kernel
        // mixes in the neighbouring column a little).
        let left = f[[2, 2]];
        let right = f[[2, 14]];
        assert!((2.0..2.6).contains(&left), "{left}");
        assert!((9.5..=10.0).contains(&right), "{right}");
        // Between the halves it lies between them.
        let mid = f[[2, 8]];
        assert!(left < mid && mid < right, "{left} {mid} {right}");
        // More than two spacings (40 px) from every fiducial: unknown. The crowded bead does not count.
        let g = map_error_field(&beads, 200.0, 200.0, 5.0);
        assert!(g[[39, 39]].is_nan());
        assert!(g[[3, 3]].is_finite());
        // Fewer than two fiducials: nothing to say.
        assert!(map_error_field(&beads[..1], 100.0, 100.0, 5.0)
            .iter()
            .all(|v| v.is_nan()));
    }

    #[test]
    fn table_lists_every_pair_with_its_status_and_counts() {
        let mut beads = vec![used(10.0, 10.0, 3.25)];
        let mut lost = BeadEntry::found(BeadStatus::Lost, (50.0, 20.0), (51.0, 20.0));
        lost.planes_tracked = 4;
        beads.push(lost);
        beads.push(BeadEntry::found(BeadStatus::Edge, (1.0, 2.0), (2.0, 2.0)));
        let t = bead_table(&beads);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 5, "{t}");
        assert!(lines[1].contains("used") && lines[1].contains("3.2") && lines[1].contains(" in "));
        assert!(lines[2].contains("lost") && lines[2].contains(" 4 "), "{t}");
        assert!(lines[3].contains("edge"), "{t}");
        assert_eq!(lines[4], "3 bead pairs: 1 used, 1 edge, 1 lost");
    }
}
