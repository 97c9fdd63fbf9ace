//! Diagnostic (ignored test): how much of the Fisher information pixel masks of several shapes keep, compared
//! with square windows and the whole PSF domain. Run with
//! `DIAG_BG=B cargo test --release --lib diag_pixel_mask -- --ignored --nocapture` (B: background photons per
//! pixel, default 5).

use super::*;
use crate::instrument::setup::Setup;

/// Information kept by pixel masks vs square windows (diagnostic; `--ignored --nocapture`).
#[test]
#[ignore]
fn diag_pixel_mask_information() {
    let setup = Setup::demo();
    let base = crate::instrument::simulate::pupil_from_setup(&setup);
    let offs = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let chans = channels_for(CrlbConfig::Biplane, &base, offs);
    let pixel = setup.pixel_size_nm;
    let bg: f64 = std::env::var("DIAG_BG")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0);
    let photons = 4000.0;
    let (zmin, zmax) = (-11700.0, 14300.0);
    let models: Vec<PsfModel> = chans
        .iter()
        .map(|ch| {
            PsfModel::new(
                &ch.pupil,
                pixel,
                zmin - ch.focus_offset_nm,
                zmax - ch.focus_offset_nm,
                0,
            )
            .unwrap()
        })
        .collect();
    let dom = models.iter().map(|m| m.domain_px()).max().unwrap();
    println!("domain {dom} px, bg {bg}");
    let labels = [
        "inf", "sq31", "sq45", "sq61", "sq95", "top961", "top2025", "top3721", "ptop961",
        "ptop1600", "ptop2025", "hull961", "hull1600", "hull2025",
    ];
    let mut sums = vec![[0.0f64; 4]; labels.len()];
    let mut cnt = 0.0;
    let mut z = zmin;
    while z <= zmax + 1.0 {
        // per channel: nu, dnu (x,y,z,N,b)
        let mut per: Vec<(Vec<f64>, [Vec<f64>; 4], usize)> = vec![];
        for (model, ch) in models.iter().zip(&chans) {
            let mut s = model.scratch();
            let spec = model.spectrum(z - ch.focus_offset_nm, true, &mut s);
            let base = 4.0 * dom as f64;
            let (xe, ye) = ((base + 0.5) * pixel, (base + 0.5) * pixel);
            let origin = model.domain_origin(xe, ye);
            let rect = place_window(Window::Domain(dom), origin, model.domain_px(), &[]);
            let n = dom * dom;
            let mut v = vec![0.0; n];
            let mut dx = vec![0.0; n];
            let mut dy = vec![0.0; n];
            let mut dz = vec![0.0; n];
            model
                .render_roi(&spec, xe, ye, &rect, Deriv::Value, &mut s, &mut v)
                .unwrap();
            model
                .render_roi(&spec, xe, ye, &rect, Deriv::X, &mut s, &mut dx)
                .unwrap();
            model
                .render_roi(&spec, xe, ye, &rect, Deriv::Y, &mut s, &mut dy)
                .unwrap();
            model
                .render_roi(&spec, xe, ye, &rect, Deriv::Z, &mut s, &mut dz)
                .unwrap();
            let nc = photons * ch.photon_share;
            let nu: Vec<f64> = v.iter().map(|p| nc * p.max(0.0) + bg).collect();
            let sc = |a: &[f64]| a.iter().map(|t| nc * t).collect::<Vec<_>>();
            per.push((nu, [sc(&dx), sc(&dy), sc(&dz), v.clone()], dom));
        }
        let fisher_of = |masks: &[Vec<bool>]| {
            let mut f = DMatrix::<f64>::zeros(6, 6);
            for (c, (nu, d, _)) in per.iter().enumerate() {
                for i in 0..nu.len() {
                    if !masks[c][i] || nu[i] <= 0.0 {
                        continue;
                    }
                    let share = chans[c].photon_share;
                    let r = [
                        d[0][i],
                        d[1][i],
                        d[2][i],
                        share * d[3][i],
                        if c == 0 { 1.0 } else { 0.0 },
                        if c == 1 { 1.0 } else { 0.0 },
                    ];
                    for a in 0..6 {
                        for b in 0..6 {
                            f[(a, b)] += r[a] * r[b] / nu[i];
                        }
                    }
                }
            }
            let b = bounds_from_fisher(&f);
            [
                b[0].unwrap_or(f64::NAN),
                b[1].unwrap_or(f64::NAN),
                b[2].unwrap_or(f64::NAN),
            ]
        };
        let n = dom * dom;
        let mut results = vec![];
        for lab in labels {
            let mut masks = vec![];
            let mut npx = 0usize;
            for (nu, d, _) in &per {
                let mut m = vec![false; n];
                if lab == "inf" {
                    m.iter_mut().for_each(|b| *b = true);
                } else if let Some(side) = lab.strip_prefix("sq") {
                    let side: usize = side.parse().unwrap();
                    let (mut bi, mut bv) = (0, f64::MIN);
                    for (i, &v) in d[3].iter().enumerate() {
                        if v > bv {
                            bv = v;
                            bi = i;
                        }
                    }
                    let (c0, r0) = (
                        (bi % dom) as i64 - side as i64 / 2,
                        (bi / dom) as i64 - side as i64 / 2,
                    );
                    for r in r0.max(0)..(r0 + side as i64).min(dom as i64) {
                        for c in c0.max(0)..(c0 + side as i64).min(dom as i64) {
                            m[r as usize * dom + c as usize] = true;
                        }
                    }
                } else if let Some(k) = lab.strip_prefix("top") {
                    let k: usize = k.parse().unwrap();
                    // score: information per axis, normalised by the axis total.
                    let tot: Vec<f64> = (0..3)
                        .map(|a| {
                            (0..n)
                                .filter(|&i| nu[i] > 0.0)
                                .map(|i| d[a][i] * d[a][i] / nu[i])
                                .sum()
                        })
                        .collect();
                    let mut sc: Vec<(f64, usize)> = (0..n)
                        .map(|i| {
                            (
                                (0..3)
                                    .map(|a| {
                                        if nu[i] > 0.0 {
                                            d[a][i] * d[a][i] / nu[i] / tot[a]
                                        } else {
                                            0.0
                                        }
                                    })
                                    .sum::<f64>(),
                                i,
                            )
                        })
                        .collect();
                    sc.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap());
                    for &(_, i) in sc.iter().take(k) {
                        m[i] = true;
                    }
                } else if lab.starts_with("ptop") || lab.starts_with("hull") {
                    let k: usize = lab[4..].parse().unwrap();
                    let mut sc: Vec<(f64, usize)> = (0..n)
                        .map(|i| {
                            let s = nu[i] - bg;
                            (if nu[i] > 0.0 { s * s / nu[i] } else { 0.0 }, i)
                        })
                        .collect();
                    sc.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap());
                    for &(_, i) in sc.iter().take(k) {
                        m[i] = true;
                    }
                    if lab.starts_with("hull") {
                        for r in 0..dom {
                            let row = &mut m[r * dom..(r + 1) * dom];
                            if let (Some(a), Some(b)) =
                                (row.iter().position(|v| *v), row.iter().rposition(|v| *v))
                            {
                                row[a..=b].iter_mut().for_each(|v| *v = true);
                            }
                        }
                    }
                } else if let Some(t) = lab.strip_prefix("thr") {
                    let t: f64 = t.parse().unwrap();
                    // signal ≥ t·(bg + 1)
                    for i in 0..n {
                        if nu[i] - bg >= t * (bg + 1.0) {
                            m[i] = true;
                        }
                    }
                }
                npx += m.iter().filter(|b| **b).count();
                masks.push(m);
            }
            results.push((fisher_of(&masks), npx));
        }
        let inf = results[0].0;
        for (k, (r, npx)) in results.iter().enumerate() {
            sums[k][0] += r[0] / inf[0];
            sums[k][1] += r[1] / inf[1];
            sums[k][2] += r[2] / inf[2];
            sums[k][3] += *npx as f64;
        }
        cnt += 1.0;
        println!(
            "z {z:7.0}: {}",
            results
                .iter()
                .zip(labels)
                .map(|((r, n), l)| format!(
                    "{l} {:.2}/{:.2}/{:.2} n{n}",
                    r[0] / inf[0],
                    r[1] / inf[1],
                    r[2] / inf[2]
                ))
                .collect::<Vec<_>>()
                .join(" | ")
        );
        z += 2000.0;
    }
    for (k, l) in labels.iter().enumerate() {
        println!(
            "{l:8}: mean ratio x {:.3} y {:.3} z {:.3}, mean pixels (both channels) {:.0}",
            sums[k][0] / cnt,
            sums[k][1] / cnt,
            sums[k][2] / cnt,
            sums[k][3] / cnt
        );
    }
}
