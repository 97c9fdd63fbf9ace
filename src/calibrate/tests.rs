//! Unit tests of the calibration's helpers.

use super::beads::min_bead_spacing_px;
use super::psf::default_spline_window;

#[test]
fn default_spline_window_follows_the_psf_window_and_the_bead_spacing() {
    // Isolated beads: 2.5 × a 63 px PSF window, rounded up to odd.
    assert_eq!(default_spline_window(63, 104.0, 256), 159);
    assert_eq!(default_spline_window(63, f64::INFINITY, 256), 159);
    // Beads 40 px apart: 2.4 × 40 = 96 → 95 (the measured safe size there).
    assert_eq!(default_spline_window(63, 40.0, 256), 95);
    // Never below the PSF window, never beyond the channel (odd).
    assert_eq!(default_spline_window(63, 10.0, 256), 63);
    assert_eq!(default_spline_window(63, 500.0, 128), 127);
    assert_eq!(default_spline_window(31, 500.0, 64), 63);
}

#[test]
fn min_bead_spacing_is_the_closest_pair_in_either_channel() {
    let beads = [
        [(0.0, 0.0), (100.0, 0.0)],
        [(50.0, 0.0), (150.0, 30.0)],
        [(0.0, 80.0), (100.0, 80.0)],
    ];
    // Channel 1: 50, 80, 94.3; channel 2: 58.3, 80, 71.6.
    assert!((min_bead_spacing_px(&beads) - 50.0).abs() < 1e-12);
    assert!(min_bead_spacing_px(&beads[..1]).is_infinite());
}
