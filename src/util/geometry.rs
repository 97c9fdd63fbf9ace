//! Small geometric types shared by every stage: pixel rectangles and 2D affine maps.
//!
//! Coordinates follow `docs/conventions.md`: inside a channel region, pixel (row r, column c) covers
//! `x ∈ [c·p, (c+1)·p)`, `y ∈ [r·p, (r+1)·p)`; so the centre of the first pixel is `(p/2, p/2)`.
//! Functions here are unit-agnostic unless a name says otherwise (affine maps work in nm or px alike).

use serde::{Deserialize, Serialize};

/// A rectangular region of a frame, in pixels: columns `x..x+width`, rows `y..y+height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rect {
    /// First column (px).
    pub x: usize,
    /// First row (px).
    pub y: usize,
    /// Number of columns (px).
    pub width: usize,
    /// Number of rows (px).
    pub height: usize,
}

impl Rect {
    /// True if the two rectangles share at least one pixel.
    pub fn overlaps(&self, other: &Rect) -> bool {
        self.x < other.x + other.width
            && other.x < self.x + self.width
            && self.y < other.y + other.height
            && other.y < self.y + self.height
    }

    /// True if this rectangle lies inside a `width × height` frame.
    pub fn fits_in(&self, width: usize, height: usize) -> bool {
        self.x + self.width <= width && self.y + self.height <= height
    }
}

/// A 2D affine map `p' = A·p + t`, stored row-major as `[[a11, a12, t1], [a21, a22, t2]]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Affine2 {
    /// Row-major 2×3 matrix `[[a11, a12, t1], [a21, a22, t2]]`.
    pub m: [[f64; 3]; 2],
}

impl Default for Affine2 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Affine2 {
    /// The identity map.
    pub fn identity() -> Self {
        Self {
            m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        }
    }

    /// A similarity-plus-shear map built from its parts: rotation `rot_rad`, isotropic `scale`,
    /// shear `shear` (x' += shear·y before rotation) and translation `(tx, ty)`.
    pub fn from_parts(rot_rad: f64, scale: f64, shear: f64, tx: f64, ty: f64) -> Self {
        let (s, c) = rot_rad.sin_cos();
        // A = scale · R(rot) · [[1, shear], [0, 1]]
        let a11 = scale * c;
        let a12 = scale * (c * shear - s);
        let a21 = scale * s;
        let a22 = scale * (s * shear + c);
        Self {
            m: [[a11, a12, tx], [a21, a22, ty]],
        }
    }

    /// Apply the map to a point.
    #[inline]
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let m = &self.m;
        (
            m[0][0] * x + m[0][1] * y + m[0][2],
            m[1][0] * x + m[1][1] * y + m[1][2],
        )
    }

    /// Apply only the linear part (for vectors, e.g. displacements).
    #[inline]
    pub fn apply_linear(&self, dx: f64, dy: f64) -> (f64, f64) {
        let m = &self.m;
        (m[0][0] * dx + m[0][1] * dy, m[1][0] * dx + m[1][1] * dy)
    }

    /// Determinant of the linear part.
    pub fn det(&self) -> f64 {
        self.m[0][0] * self.m[1][1] - self.m[0][1] * self.m[1][0]
    }

    /// The inverse map, or `None` if the linear part is singular.
    pub fn inverse(&self) -> Option<Self> {
        let d = self.det();
        if !d.is_finite() || d.abs() < 1e-300 {
            return None;
        }
        let [[a, b, tx], [c, e, ty]] = self.m;
        let ia = e / d;
        let ib = -b / d;
        let ic = -c / d;
        let ie = a / d;
        Some(Self {
            m: [
                [ia, ib, -(ia * tx + ib * ty)],
                [ic, ie, -(ic * tx + ie * ty)],
            ],
        })
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn compose(&self, other: &Affine2) -> Self {
        let a = &self.m;
        let b = &other.m;
        let mut m = [[0.0; 3]; 2];
        for i in 0..2 {
            for j in 0..3 {
                m[i][j] =
                    a[i][0] * b[0][j] + a[i][1] * b[1][j] + if j == 2 { a[i][2] } else { 0.0 };
            }
        }
        Self { m }
    }

    /// Rotation angle of the linear part (rad), from its polar decomposition's first column.
    pub fn rotation_rad(&self) -> f64 {
        (self.m[1][0] - self.m[0][1]).atan2(self.m[0][0] + self.m[1][1])
    }

    /// Mean isotropic scale of the linear part, `sqrt(|det|)`.
    pub fn mean_scale(&self) -> f64 {
        self.det().abs().sqrt()
    }

    /// Least-squares affine map taking `src[i]` to `dst[i]`; `None` with fewer than 3 points or a
    /// degenerate (collinear) configuration.
    pub fn fit(src: &[(f64, f64)], dst: &[(f64, f64)]) -> Option<Self> {
        if src.len() != dst.len() || src.len() < 3 {
            return None;
        }
        // Centre for conditioning.
        let n = src.len() as f64;
        let (mut sx, mut sy, mut dx, mut dy) = (0.0, 0.0, 0.0, 0.0);
        for (s, d) in src.iter().zip(dst) {
            sx += s.0;
            sy += s.1;
            dx += d.0;
            dy += d.1;
        }
        let (sx, sy, dx, dy) = (sx / n, sy / n, dx / n, dy / n);
        let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
        let (mut uxx, mut uxy, mut uyx, mut uyy) = (0.0, 0.0, 0.0, 0.0);
        for (s, d) in src.iter().zip(dst) {
            let (x, y) = (s.0 - sx, s.1 - sy);
            let (u, v) = (d.0 - dx, d.1 - dy);
            sxx += x * x;
            sxy += x * y;
            syy += y * y;
            uxx += u * x;
            uxy += u * y;
            uyx += v * x;
            uyy += v * y;
        }
        let det = sxx * syy - sxy * sxy;
        let scale = (sxx + syy).max(1e-300);
        if det.abs() <= 1e-12 * scale * scale {
            return None;
        }
        // [a11 a12] = [uxx uxy] · inv([[sxx sxy],[sxy syy]])
        let a11 = (uxx * syy - uxy * sxy) / det;
        let a12 = (uxy * sxx - uxx * sxy) / det;
        let a21 = (uyx * syy - uyy * sxy) / det;
        let a22 = (uyy * sxx - uyx * sxy) / det;
        let t1 = dx - a11 * sx - a12 * sy;
        let t2 = dy - a21 * sx - a22 * sy;
        Some(Self {
            m: [[a11, a12, t1], [a21, a22, t2]],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn affine_fit_inverse_compose_roundtrip() {
        let a = Affine2::from_parts(0.03, 1.01, 0.002, 5.0, -3.0);
        let src: Vec<(f64, f64)> = (0..20)
            .map(|i| ((i * 37 % 101) as f64, (i * 53 % 97) as f64))
            .collect();
        let dst: Vec<(f64, f64)> = src.iter().map(|&(x, y)| a.apply(x, y)).collect();
        let f = Affine2::fit(&src, &dst).expect("fit");
        for i in 0..2 {
            for j in 0..3 {
                assert!((f.m[i][j] - a.m[i][j]).abs() < 1e-9, "{:?} vs {:?}", f, a);
            }
        }
        let id = a.inverse().expect("inv").compose(&a);
        let (x, y) = id.apply(12.0, -7.0);
        assert!((x - 12.0).abs() < 1e-9 && (y + 7.0).abs() < 1e-9);
        assert!((a.rotation_rad() - 0.03).abs() < 2e-3);
        assert!((a.mean_scale() - 1.01).abs() < 1e-6);
    }

    #[test]
    fn affine_fit_rejects_collinear() {
        let src = [(0.0, 0.0), (1.0, 1.0), (2.0, 2.0), (3.0, 3.0)];
        assert!(Affine2::fit(&src, &src).is_none());
    }

    #[test]
    fn rect_overlap() {
        let a = Rect {
            x: 0,
            y: 0,
            width: 10,
            height: 10,
        };
        let b = Rect {
            x: 10,
            y: 0,
            width: 10,
            height: 10,
        };
        let c = Rect {
            x: 9,
            y: 9,
            width: 2,
            height: 2,
        };
        assert!(!a.overlaps(&b));
        assert!(a.overlaps(&c) && b.overlaps(&c));
        assert!(b.fits_in(20, 10) && !b.fits_in(19, 10));
    }
}
