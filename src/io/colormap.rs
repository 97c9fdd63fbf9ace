//! Colour maps for depth-coded images (renders, depth-map previews).

use serde::{Deserialize, Serialize};

/// Colormap for depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Colormap {
    /// Google's turbo (rainbow-like, perceptually smooth), from a 33-knot table.
    Turbo,
    /// Matplotlib's viridis (monotone luminance), polynomial fit by M. Zucker.
    Viridis,
}

impl Colormap {
    /// sRGB colour (components in [0, 1]) at `t` ∈ [0, 1] (clamped; NaN gives the low end).
    pub fn rgb(self, t: f64) -> [f64; 3] {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        match self {
            Colormap::Turbo => {
                let n = (TURBO_KNOTS.len() - 1) as f64;
                let k = ((t * n).floor() as usize).min(TURBO_KNOTS.len() - 2);
                let f = t * n - k as f64;
                let (a, b) = (TURBO_KNOTS[k], TURBO_KNOTS[k + 1]);
                [0, 1, 2].map(|ch| a[ch] + (b[ch] - a[ch]) * f)
            }
            Colormap::Viridis => [0, 1, 2].map(|ch| {
                // Horner, highest degree first.
                VIRIDIS
                    .iter()
                    .rev()
                    .fold(0.0, |acc, k| acc * t + k[ch])
                    .clamp(0.0, 1.0)
            }),
        }
    }

    /// The colormap as 256 8-bit sRGB entries.
    pub fn lut(self) -> [[u8; 3]; 256] {
        let mut lut = [[0u8; 3]; 256];
        for (i, e) in lut.iter_mut().enumerate() {
            let c = self.rgb(i as f64 / 255.0);
            *e = c.map(|v| (v * 255.0).round() as u8);
        }
        lut
    }
}

/// Turbo (Google, 2019) sampled at t = k/32, k = 0..=32, from its published 256-entry sRGB table;
/// linear interpolation between these knots reproduces the table to within 1.8/255.
const TURBO_KNOTS: [[f64; 3]; 33] = [
    [0.18995, 0.07176, 0.23217],
    [0.22488, 0.16319, 0.45017],
    [0.25090, 0.25169, 0.63243],
    [0.26801, 0.33726, 0.77896],
    [0.27622, 0.41990, 0.88975],
    [0.27552, 0.49961, 0.96479],
    [0.25935, 0.57772, 0.99857],
    [0.21526, 0.65671, 0.98063],
    [0.16015, 0.73318, 0.92519],
    [0.11300, 0.80336, 0.84816],
    [0.09273, 0.86342, 0.76546],
    [0.11794, 0.91014, 0.69001],
    [0.19221, 0.94745, 0.59934],
    [0.29915, 0.97578, 0.49529],
    [0.42100, 0.99353, 0.39122],
    [0.54000, 0.99913, 0.30050],
    [0.63843, 0.99097, 0.23646],
    [0.72055, 0.96685, 0.20733],
    [0.79939, 0.92774, 0.20418],
    [0.87043, 0.87683, 0.21458],
    [0.92904, 0.81729, 0.22606],
    [0.97066, 0.75231, 0.22619],
    [0.99210, 0.68095, 0.20594],
    [0.99630, 0.59525, 0.17242],
    [0.98533, 0.50182, 0.13238],
    [0.96103, 0.40845, 0.09205],
    [0.92526, 0.32289, 0.05769],
    [0.87965, 0.25208, 0.03486],
    [0.82300, 0.19092, 0.01946],
    [0.75468, 0.13672, 0.00933],
    [0.67467, 0.08946, 0.00447],
    [0.58297, 0.04917, 0.00487],
    [0.47960, 0.01583, 0.01055],
];

/// Viridis polynomial coefficients c₀..c₆ per channel (r, g, b).
const VIRIDIS: [[f64; 3]; 7] = [
    [
        0.277_727_327_223_417_7,
        0.005_407_344_544_966_578,
        0.334_099_805_335_306_1,
    ],
    [
        0.105_093_043_108_577_4,
        1.404_613_529_898_575,
        1.384_590_162_594_685,
    ],
    [
        -0.330_861_828_725_556_3,
        0.214_847_559_468_213,
        0.095_095_163_028_236_59,
    ],
    [
        -4.634_230_498_983_486,
        -5.799_100_973_351_585,
        -19.332_440_956_279_87,
    ],
    [
        6.228_269_936_347_081,
        14.179_933_366_805_09,
        56.690_552_600_681_05,
    ],
    [
        4.776_384_997_670_288,
        -13.745_145_377_746_01,
        -65.353_032_633_372_34,
    ],
    [
        -5.435_455_855_934_631,
        4.645_852_612_178_535,
        26.312_435_249_583_2,
    ],
];
