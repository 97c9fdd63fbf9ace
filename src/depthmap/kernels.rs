//! Image kernels of the depth map on row-major `h × w` slices: cubic interpolation, the separable Gaussian
//! blur of the cost aggregation and box sums.

/// Keys cubic-convolution weights (a = −0.5) for fractional offset `t` ∈ [0, 1).
#[inline]
fn keys(t: f32) -> [f32; 4] {
    let a = -0.5f32;
    let w = |x: f32| {
        let x = x.abs();
        if x < 1.0 {
            (a + 2.0) * x * x * x - (a + 3.0) * x * x + 1.0
        } else if x < 2.0 {
            a * x * x * x - 5.0 * a * x * x + 8.0 * a * x - 4.0 * a
        } else {
            0.0
        }
    };
    [w(1.0 + t), w(t), w(1.0 - t), w(2.0 - t)]
}

/// Cubic interpolation of a row-major `h × w` image at array coordinates (x = col, y = row); `None` outside
/// `[0, w−1] × [0, h−1]`.
#[inline]
pub(super) fn sample_cubic(img: &[f32], h: usize, w: usize, x: f32, y: f32) -> Option<f32> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
        return None;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (wx, wy) = (keys(x - x0), keys(y - y0));
    let (x0, y0) = (x0 as isize, y0 as isize);
    let mut acc = 0.0f32;
    for (i, &ay) in wy.iter().enumerate() {
        let r = (y0 - 1 + i as isize).clamp(0, h as isize - 1) as usize;
        let row = &img[r * w..(r + 1) * w];
        let mut s = 0.0f32;
        for (jj, &ax) in wx.iter().enumerate() {
            let c = (x0 - 1 + jj as isize).clamp(0, w as isize - 1) as usize;
            s += ax * row[c];
        }
        acc += ay * s;
    }
    Some(acc)
}

/// Normalised Gaussian kernel of standard deviation `sigma` px, radius ⌈3σ⌉.
pub(super) fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let rad = (3.0 * sigma).ceil() as usize;
    let v: Vec<f64> = (0..=2 * rad)
        .map(|i| {
            let d = i as f64 - rad as f64;
            (-0.5 * d * d / (sigma * sigma)).exp()
        })
        .collect();
    let s: f64 = v.iter().sum();
    v.iter().map(|x| (x / s) as f32).collect()
}

/// Separable Gaussian blur with zero padding: `out = G ∗ inp` (row-major `h × w`). Both passes are
/// tap-by-tap AXPYs over whole rows (vectorised), not per-pixel dot products.
pub(super) fn blur(inp: &[f32], out: &mut [f32], tmp: &mut [f32], h: usize, w: usize, k: &[f32]) {
    let r = (k.len() / 2) as isize;
    for y in 0..h {
        let row = &inp[y * w..(y + 1) * w];
        let o = &mut tmp[y * w..(y + 1) * w];
        o.iter_mut().for_each(|v| *v = 0.0);
        for (t, &kv) in k.iter().enumerate() {
            // o[x] += kv · row[x + d] for the x where x + d is inside the row.
            let d = t as isize - r;
            let (x0, x1) = (
                (-d).max(0) as usize,
                (w as isize - d).clamp(0, w as isize) as usize,
            );
            if x0 >= x1 {
                continue;
            }
            let src = &row[(x0 as isize + d) as usize..(x1 as isize + d) as usize];
            for (ov, &v) in o[x0..x1].iter_mut().zip(src) {
                *ov += kv * v;
            }
        }
    }
    out.iter_mut().for_each(|v| *v = 0.0);
    for (t, &kv) in k.iter().enumerate() {
        let dy = t as isize - r;
        for y in 0..h {
            let ys = y as isize + dy;
            if ys < 0 || ys >= h as isize {
                continue;
            }
            let src = &tmp[ys as usize * w..(ys as usize + 1) * w];
            let dst = &mut out[y * w..(y + 1) * w];
            for (d, &s) in dst.iter_mut().zip(src) {
                *d += kv * s;
            }
        }
    }
}

/// `G ∗ 1` with zero padding (row-major `h × w`): the normaliser of a blur where every pixel is valid.
pub(super) fn blurred_ones(h: usize, w: usize, kern: &[f32]) -> Vec<f32> {
    let (mut o, mut t) = (vec![0.0; h * w], vec![0.0; h * w]);
    blur(&vec![1.0; h * w], &mut o, &mut t, h, w, kern);
    o
}

/// Box sums of radius `r` (window clipped at the borders) of a row-major `h × w` image, via an integral image.
pub(super) fn box_sum(a: &[f64], h: usize, w: usize, r: usize) -> Vec<f64> {
    let mut ii = vec![0.0f64; (h + 1) * (w + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += a[y * w + x];
            ii[(y + 1) * (w + 1) + x + 1] = ii[y * (w + 1) + x + 1] + row;
        }
    }
    let mut out = vec![0.0; h * w];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            out[y * w + x] = ii[y1 * (w + 1) + x1] - ii[y0 * (w + 1) + x1] - ii[y1 * (w + 1) + x0]
                + ii[y0 * (w + 1) + x0];
        }
    }
    out
}
