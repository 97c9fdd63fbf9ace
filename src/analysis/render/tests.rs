//! Tests of rendering: Gaussian mass and placement, histogram counts, colour by depth, saturation,
//! extent and size limits, the annotation strip and its font, PNG output.

use super::annotation::{draw_text, format_length, glyph, nice_floor, text_width, WHITE};
use super::*;

fn loc(x: f64, y: f64, z: f64, unc: f64) -> Localization {
    let mut l = Localization::new(0, x, y, z);
    l.uncertainty_xy_nm = unc;
    l
}

fn bare(mode: RenderMode) -> RenderOptions {
    RenderOptions {
        mode,
        annotate: false,
        ..RenderOptions::default()
    }
}

fn is_black(p: &Rgb<u8>) -> bool {
    p.0 == [0, 0, 0]
}

#[test]
fn size_positions_and_sub_pixel_convention() {
    let ext = Extent {
        x_min_nm: 0.0,
        x_max_nm: 1000.0,
        y_min_nm: 0.0,
        y_max_nm: 500.0,
    };
    // At pixel centres (c + 0.5)·10 nm, and one exactly on a pixel's left/top edge.
    let locs = [
        loc(105.0, 205.0, 0.0, 20.0),
        loc(805.0, 55.0, 100.0, 20.0),
        loc(500.0, 400.0, 50.0, 20.0),
    ];
    let opts = RenderOptions {
        extent: Some(ext),
        ..bare(RenderMode::Histogram)
    };
    let r = render(&locs, &opts).unwrap();
    assert_eq!(r.image.dimensions(), (100, 50));
    assert_eq!(
        (r.data_width_px, r.data_height_px, r.rendered),
        (100, 50, 3)
    );
    for (c, row) in [(10, 20), (80, 5), (50, 40)] {
        assert!(!is_black(r.image.get_pixel(c, row)), "({c}, {row})");
    }
    assert_eq!(r.pixel_of(500.0, 400.0), Some((50, 40)));
    assert_eq!(r.pixel_of(499.99, 400.0), Some((49, 40)));
    let lit = r.image.pixels().filter(|p| !is_black(p)).count();
    assert_eq!(lit, 3);

    // Gaussian: σ = 2 px; the spot is centred on its pixel, its neighbours are dimmer, far pixels black.
    let opts = RenderOptions {
        extent: Some(ext),
        ..bare(RenderMode::Gaussian)
    };
    let r = render(&locs[..1], &opts).unwrap();
    let lum = |c: u32, row: u32| {
        r.image
            .get_pixel(c, row)
            .0
            .iter()
            .map(|v| u32::from(*v))
            .sum::<u32>()
    };
    assert!(lum(10, 20) > lum(12, 20) && lum(12, 20) > lum(14, 20) && lum(14, 20) > 0);
    assert_eq!(lum(8, 20), lum(12, 20));
    assert_eq!(lum(10, 18), lum(10, 22));
    assert_eq!(lum(17, 20), 0);
    assert!(is_black(r.image.get_pixel(90, 45)));

    // With annotations the canvas is at least 256 px wide and has the strip below.
    let r = render(
        &locs,
        &RenderOptions {
            extent: Some(ext),
            ..RenderOptions::default()
        },
    )
    .unwrap();
    let layout = Layout::new(256);
    assert_eq!(r.image.dimensions(), (256, 50 + layout.strip_height));
}

#[test]
fn gaussian_has_unit_mass_and_right_centroid() {
    let mut acc = Accumulator::new(64, 64, 10.0);
    let (px, py, sigma) = (30.3, 21.8, 2.7);
    acc.add_gaussian(px, py, sigma, 7.0);
    let mass: f64 = acc.density.iter().map(|d| f64::from(*d)).sum();
    // Truncated at ⌈3σ⌉ = 9 px ≥ 3σ on each side: mass ≥ (1 − 2·Q(3))² = 0.99461.
    assert!(mass > 0.9946 && mass <= 1.0 + 1e-5, "{mass}");
    let (mut cx, mut cy) = (0.0, 0.0);
    for (i, d) in acc.density.iter().enumerate() {
        cx += f64::from(*d) * ((i % 64) as f64 + 0.5);
        cy += f64::from(*d) * ((i / 64) as f64 + 0.5);
    }
    assert!(
        (cx / mass - px).abs() < 0.02 && (cy / mass - py).abs() < 0.02,
        "{} {}",
        cx / mass,
        cy / mass
    );
    let zmass: f64 = acc.zsum.iter().map(|d| f64::from(*d)).sum();
    assert!((zmass / mass - 7.0).abs() < 1e-4);
    // Near and beyond the edge: clipped, no panic.
    acc.add_gaussian(-3.0, 63.9, 10.0, 0.0);
    acc.add_gaussian(-1e6, 1e9, 10.0, 0.0);
}

#[test]
fn auto_extent_is_padded_bounding_box() {
    // σ = 20 nm / 10 nm = 2 px → pad ⌈6⌉ = 6 px each side; span 1000 nm = 100 px → 112 px.
    let locs = [loc(0.0, 0.0, 0.0, 20.0), loc(1000.0, 300.0, 0.0, 20.0)];
    let r = render(&locs, &bare(RenderMode::Gaussian)).unwrap();
    assert_eq!((r.data_width_px, r.data_height_px), (112, 42));
    assert!((r.extent.x_min_nm + 60.0).abs() < 1e-9 && (r.extent.x_max_nm - 1060.0).abs() < 1e-9);
    // Both points are inside and lit.
    for l in &locs {
        let (c, row) = r.pixel_of(l.x_nm, l.y_nm).unwrap();
        assert!(!is_black(r.image.get_pixel(c, row)));
    }
}

#[test]
fn colour_follows_depth() {
    // Three isolated points at increasing z (histogram: each pixel density 1 = full brightness).
    let locs = [
        loc(0.0, 0.0, -500.0, 10.0),
        loc(500.0, 0.0, 0.0, 10.0),
        loc(1000.0, 0.0, 500.0, 10.0),
    ];
    let r = render(&locs, &bare(RenderMode::Histogram)).unwrap();
    assert_eq!(r.z_range_nm, [-500.0, 500.0]);
    let px: Vec<[u8; 3]> = locs
        .iter()
        .map(|l| {
            let (c, row) = r.pixel_of(l.x_nm, l.y_nm).unwrap();
            r.image.get_pixel(c, row).0
        })
        .collect();
    let lut = Colormap::Turbo.lut();
    assert_eq!(px, vec![lut[0], lut[128], lut[255]]);
    // Turbo: deep blue/violet at the bottom, green in the middle, red at the top.
    assert!(px[0][2] > px[0][0], "{:?}", px[0]);
    assert!(px[1][1] > px[1][0] && px[1][1] > px[1][2], "{:?}", px[1]);
    assert!(px[2][0] > px[2][2] && px[2][0] > px[2][1], "{:?}", px[2]);

    // Viridis: luminance increases with z; an explicit z range is honoured (z beyond it clamps).
    let opts = RenderOptions {
        colormap: Colormap::Viridis,
        z_range_nm: Some([-1000.0, 0.0]),
        ..bare(RenderMode::Histogram)
    };
    let r = render(&locs, &opts).unwrap();
    let lum: Vec<f64> = locs
        .iter()
        .map(|l| {
            let (c, row) = r.pixel_of(l.x_nm, l.y_nm).unwrap();
            luminance(r.image.get_pixel(c, row).0)
        })
        .collect();
    assert!(lum[0] < lum[1], "{lum:?}");
    assert_eq!(lum[1], lum[2]);
}

fn srgb_to_linear(v: f64) -> f64 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// Relative luminance of an 8-bit sRGB colour.
fn luminance(c: [u8; 3]) -> f64 {
    let lin = |v: u8| srgb_to_linear(f64::from(v) / 255.0);
    0.2126 * lin(c[0]) + 0.7152 * lin(c[1]) + 0.0722 * lin(c[2])
}

#[test]
fn colormaps_match_reference_and_viridis_is_monotone() {
    // matplotlib viridis endpoints and midpoint: #440154, #21918c, #fde725.
    let lut = Colormap::Viridis.lut();
    for (got, want) in [
        (lut[0], [0x44, 0x01, 0x54]),
        (lut[128], [0x21, 0x91, 0x8c]),
        (lut[255], [0xfd, 0xe7, 0x25]),
    ] {
        for ch in 0..3 {
            assert!(got[ch].abs_diff(want[ch]) <= 4, "{got:?} vs {want:?}");
        }
    }
    // Luminance strictly increasing along the continuous map, non-decreasing along the 8-bit LUT.
    let lum_f = |c: [f64; 3]| {
        0.2126 * srgb_to_linear(c[0])
            + 0.7152 * srgb_to_linear(c[1])
            + 0.0722 * srgb_to_linear(c[2])
    };
    let lum: Vec<f64> = (0..=1000)
        .map(|i| lum_f(Colormap::Viridis.rgb(f64::from(i) / 1000.0)))
        .collect();
    assert!(
        lum.windows(2).all(|w| w[1] > w[0]),
        "viridis luminance not increasing"
    );
    // Turbo against its published table (entries 0, 64, 128, 192, 255, ×255 rounded).
    let lut = Colormap::Turbo.lut();
    for (i, want) in [
        (0, [48, 18, 59]),
        (64, [40, 188, 235]),
        (128, [164, 252, 60]),
        (192, [251, 126, 33]),
        (255, [122, 4, 3]),
    ] {
        for ch in 0..3 {
            assert!(
                lut[i][ch].abs_diff(want[ch]) <= 2,
                "turbo[{i}] = {:?} vs {want:?}",
                lut[i]
            );
        }
    }
    // Turbo runs blue → green → red.
    let t = Colormap::Turbo;
    let [r, g, b] = t.rgb(0.15);
    assert!(b > r && b > g, "{r} {g} {b}");
    let [r, g, b] = t.rgb(0.5);
    assert!(g > r && g > b, "{r} {g} {b}");
    let [r, g, b] = t.rgb(0.9);
    assert!(r > g && r > b, "{r} {g} {b}");
    assert_eq!(t.rgb(f64::NAN), t.rgb(0.0));
    assert_eq!(t.rgb(2.0), t.rgb(1.0));
}

#[test]
fn png_bytes_decode_to_the_rendering() {
    let locs: Vec<Localization> = (0..50)
        .map(|i| {
            loc(
                f64::from(i) * 37.0,
                f64::from(i % 7) * 51.0,
                f64::from(i) * 20.0,
                15.0,
            )
        })
        .collect();
    let r = render(&locs, &RenderOptions::default()).unwrap();
    let bytes = render_png_bytes(&locs, &RenderOptions::default()).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .unwrap()
        .to_rgb8();
    assert_eq!(decoded, r.image);

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("render.png");
    render_png(&locs, &RenderOptions::default(), &path).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn annotation_strip_has_colour_bar_scale_bar_and_labels() {
    let locs = [
        loc(0.0, 0.0, -1500.0, 10.0),
        loc(4000.0, 2000.0, 2300.0, 10.0),
    ];
    let r = render(&locs, &RenderOptions::default()).unwrap();
    let w = r.image.width();
    assert_eq!(w, r.data_width_px.max(256));
    let layout = Layout::new(w);
    let y = r.data_height_px + layout.margin + 1;
    let lut = Colormap::Turbo.lut();
    assert_eq!(r.image.get_pixel(layout.margin, y).0, lut[0]);
    assert_eq!(r.image.get_pixel(w / 2 - layout.margin - 1, y).0, lut[255]);
    // Scale bar: a 1-2-5 length whose white run has the right number of pixels.
    let len = r.scale_bar_nm.unwrap();
    let mantissa = len / 10f64.powf(len.log10().floor());
    assert!(
        [1.0, 2.0, 5.0].iter().any(|m| (mantissa - m).abs() < 1e-9),
        "{len}"
    );
    let white_run = (w / 2..w)
        .filter(|x| r.image.get_pixel(*x, y).0 == [255; 3])
        .count() as f64;
    assert_eq!(white_run, (len / r.pixel_nm).round());
    assert!(white_run <= f64::from(w / 2));
    // Some label pixels are drawn in the text row.
    let text_row = y - 1 + layout.bar_h + 2 * layout.s;
    let lit = (0..w)
        .filter(|x| r.image.get_pixel(*x, text_row + 3).0 == [255; 3])
        .count();
    assert!(lit > 10, "{lit}");
    assert_eq!(format_length(500.0), "500 nm");
    assert_eq!(format_length(2000.0), "2 µm");
    assert_eq!(nice_floor(730.0), 500.0);
    assert_eq!(nice_floor(0.3), 0.2);
    assert_eq!(nice_floor(1000.0), 1000.0);
}

#[test]
fn font_draws_known_glyphs() {
    let mut img = RgbImage::new(12, 8);
    draw_text(&mut img, 0, 0, "1-", 1, WHITE);
    let bits: Vec<String> = (0..7)
        .map(|r| {
            (0..11)
                .map(|c| {
                    if is_black(img.get_pixel(c, r)) {
                        '.'
                    } else {
                        '#'
                    }
                })
                .collect()
        })
        .collect();
    assert_eq!(
        bits,
        vec![
            "..#........",
            ".##........",
            "..#........",
            "..#...#####",
            "..#........",
            "..#........",
            ".###.......",
        ]
    );
    for c in "0123456789.-µumnz ".chars() {
        assert!(glyph(c).is_some(), "{c}");
    }
    assert_eq!(text_width("2 µm", 2), 46);
    // Drawing off the edge clips instead of panicking.
    draw_text(&mut img, 10, 6, "888", 3, WHITE);
}

#[test]
fn errors_for_empty_oversize_and_invalid_options() {
    assert!(matches!(
        render(&[], &RenderOptions::default()),
        Err(RenderError::Empty)
    ));
    let nan = [
        loc(f64::NAN, 0.0, 0.0, 1.0),
        loc(0.0, 0.0, f64::INFINITY, 1.0),
    ];
    assert!(matches!(
        render(&nan, &RenderOptions::default()),
        Err(RenderError::Empty)
    ));
    let far = [loc(0.0, 0.0, 0.0, 10.0), loc(100_000.0, 0.0, 0.0, 10.0)];
    match render(&far, &RenderOptions::default()) {
        Err(RenderError::TooLarge { width, max, .. }) => assert!(width > 10_000 && max == 8192),
        other => panic!("{other:?}"),
    }
    // A larger pixel makes it fit.
    let r = render(
        &far,
        &RenderOptions {
            pixel_nm: 20.0,
            ..RenderOptions::default()
        },
    )
    .unwrap();
    assert!(r.data_width_px <= 8192);
    for opts in [
        RenderOptions {
            pixel_nm: f64::NAN,
            ..RenderOptions::default()
        },
        RenderOptions {
            pixel_nm: 0.0,
            ..RenderOptions::default()
        },
        RenderOptions {
            saturation_percentile: 0.0,
            ..RenderOptions::default()
        },
        RenderOptions {
            max_sigma_px: 0.1,
            ..RenderOptions::default()
        },
        RenderOptions {
            max_size_px: 100_000,
            ..RenderOptions::default()
        },
        RenderOptions {
            z_range_nm: Some([1.0, 1.0]),
            ..RenderOptions::default()
        },
        RenderOptions {
            extent: Some(Extent {
                x_min_nm: 0.0,
                x_max_nm: f64::NAN,
                y_min_nm: 0.0,
                y_max_nm: 1.0,
            }),
            ..RenderOptions::default()
        },
    ] {
        assert!(
            matches!(render(&far, &opts), Err(RenderError::InvalidOption { .. })),
            "{opts:?}"
        );
    }
}
