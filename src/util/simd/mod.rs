//! SIMD in one place: the run-time instruction-set switch, the dispatch of a body to its AVX2 + FMA
//! instance, the lane types of the hand-vectorised sums, and the hand-written AVX2 kernels over plain
//! slices (`poisson`: the joint spline fit's likelihood sums; `scan`: detection's clipped sums and depth
//! scan). This is the only module of the crate with `unsafe` code.
//!
//! # Why
//! The default build targets baseline x86-64 (SSE2: two `f64` or four `f32` lanes per instruction). On CPUs
//! with AVX2 and FMA the hot loops run the same code compiled for those features (four `f64` / eight `f32`
//! lanes) — `dispatch` runs a body's AVX2 + FMA instance, into which the fitters inline their whole fit —
//! and a few kernels the compiler does not vectorise well are written with intrinsics. Results are the same
//! bit for bit either way: Rust never contracts `a·b + c` into a fused multiply–add, the intrinsics kernels
//! do the portable code's operations in its order on the same lanes, and every lane sum has a fixed order
//! (`hsum4`, `hsum8`). The switch is one cached CPU feature test and one process-wide flag
//! (`CKM_NO_SIMD` or [`set_simd_enabled`], for A/B benchmarks and as an escape hatch).
//!
//! # Safety
//! Two kinds of `unsafe`, both only here:
//! * calling a `#[target_feature(enable = "avx2,fma")]` function, which is undefined behaviour on a CPU
//!   without those features: every such call happens with an `Avx2Fma` token in hand, and a token is only
//!   made after the CPU reported both features (`is_x86_feature_detected!`), so the call is sound;
//! * the intrinsics kernels' unaligned loads, stores and gathers through raw pointers: each stays inside a
//!   slice whose length the kernel checked (the `SAFETY` comment at each says why).

// The crate denies `unsafe_code`; this module is where it is allowed.
#![allow(unsafe_code)]

mod poisson;
mod scan;

#[cfg(test)]
pub(crate) use poisson::fisher_chunks;
pub(crate) use poisson::{
    count_lanes, deviance_moment_lanes, fisher_lanes, half_dev32, half_dev64, shape_lanes,
    FisherLanes,
};
pub(crate) use scan::{clipped_lane_sums, depth_scan, MOMENT_LANES};
#[cfg(test)]
pub(crate) use scan::{clipped_lane_sums_portable, clipped_lane_sums_with};

/// True if this CPU supports AVX2 and FMA (cached by the standard library after the first call).
#[cfg(target_arch = "x86_64")]
#[inline]
pub fn avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// Whether the AVX2 path may be used: 0 = not yet decided, 1 = yes, 2 = no.
static SIMD_STATE: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// Allow (`true`, the default unless the environment variable `CKM_NO_SIMD` is set) or forbid the AVX2 + FMA
/// code paths; they are only taken on CPUs that have those features. For A/B benchmarks and as an escape
/// hatch; results are the same either way.
pub fn set_simd_enabled(enabled: bool) {
    SIMD_STATE.store(
        if enabled { 1 } else { 2 },
        std::sync::atomic::Ordering::Relaxed,
    );
}

/// True if this CPU has the AVX2 + FMA features of the fast paths (whether or not they are enabled).
pub fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        avx2_fma()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// True if the crate's hand-vectorised kernels run their AVX2 + FMA instance (allowed and supported by this CPU).
pub fn simd_active() -> bool {
    use std::sync::atomic::Ordering;
    let state = match SIMD_STATE.load(Ordering::Relaxed) {
        0 => {
            let s = if std::env::var_os("CKM_NO_SIMD").is_some() {
                2
            } else {
                1
            };
            SIMD_STATE.store(s, Ordering::Relaxed);
            s
        }
        s => s,
    };
    #[cfg(target_arch = "x86_64")]
    {
        state == 1 && avx2_fma()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = state;
        false
    }
}

/// Proof that this CPU has AVX2 and FMA: the only way to run the AVX2 + FMA kernels (module docs, Safety).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Avx2Fma(());

impl Avx2Fma {
    /// A token when the AVX2 paths are enabled and supported ([`simd_active`]).
    #[inline]
    pub(crate) fn active() -> Option<Self> {
        simd_active().then_some(Self(()))
    }

    /// A token when the CPU supports AVX2 and FMA, whether or not the paths are enabled (tests comparing
    /// the two instances).
    #[cfg(test)]
    pub(crate) fn available() -> Option<Self> {
        simd_available().then_some(Self(()))
    }

    /// `body()` compiled for AVX2 + FMA: everything it inlines (`#[inline(always)]` functions and closures)
    /// is vectorised for those features.
    #[inline(always)]
    pub(crate) fn run<R>(self, body: impl FnOnce() -> R) -> R {
        #[cfg(target_arch = "x86_64")]
        {
            #[allow(unsafe_code)]
            // SAFETY: `self` exists, so the CPU has AVX2 and FMA.
            unsafe {
                avx2_fma_instance(body)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            body()
        }
    }
}

/// The AVX2 + FMA instance of `body` (see [`Avx2Fma::run`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn avx2_fma_instance<R>(body: impl FnOnce() -> R) -> R {
    body()
}

/// Run `body` as its AVX2 + FMA instance when [`simd_active`], else as portable code; the hot paths'
/// entry points (the fitters' fits, the spline's evaluation) are `dispatch(#[inline(always)] || body)`.
#[inline(always)]
pub(crate) fn dispatch<R>(body: impl FnOnce() -> R) -> R {
    match Avx2Fma::active() {
        Some(t) => t.run(body),
        None => body(),
    }
}

/// Four lanes of `f64`: per-pixel sums written as operations on these (each a 4-wide vector instruction
/// after inlining), because LLVM's loop vectoriser does not reorder floating-point reductions and its SLP
/// vectoriser only packs small, fully unrolled bodies.
pub(crate) type F4 = [f64; 4];

/// Eight lanes of `f32` (one AVX2 register).
pub(crate) type F8 = [f32; 8];

/// Lane-wise `acc += a`.
#[inline(always)]
pub(crate) fn add4(acc: &mut F4, a: F4) {
    for l in 0..4 {
        acc[l] += a[l];
    }
}

/// Sum of four lanes (fixed order).
#[inline(always)]
pub(crate) fn hsum4(x: F4) -> f64 {
    (x[0] + x[2]) + (x[1] + x[3])
}

/// Lane-wise `a·b`.
#[inline(always)]
pub(crate) fn mul8(a: F8, b: F8) -> F8 {
    let mut o = [0.0; 8];
    for l in 0..8 {
        o[l] = a[l] * b[l];
    }
    o
}

/// Lane-wise `acc += a·b`.
#[inline(always)]
pub(crate) fn mac8(acc: &mut F8, a: F8, b: F8) {
    for l in 0..8 {
        acc[l] += a[l] * b[l];
    }
}

/// Lane-wise `acc += a`.
#[inline(always)]
pub(crate) fn add8(acc: &mut F8, a: F8) {
    for l in 0..8 {
        acc[l] += a[l];
    }
}

/// Sum of eight `f32` lanes in `f64` (fixed order).
#[inline(always)]
pub(crate) fn hsum8(x: F8) -> f64 {
    let x = x.map(f64::from);
    ((x[0] + x[4]) + (x[2] + x[6])) + ((x[1] + x[5]) + (x[3] + x[7]))
}

/// Ask the CPU to bring every cache line of `p` into its caches (a hint: no effect on any value).
#[inline(always)]
pub(crate) fn prefetch(p: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // 16 f32 per 64-byte line; the last element too, as the slice need not start on a line. (A nested
        // function, not a closure, so that it is inlined into the AVX2 instances.)
        #[inline(always)]
        fn hint(r: &f32) {
            #[allow(unsafe_code, unused_unsafe)]
            // SAFETY: a prefetch of a valid address (an element of `p`) reads nothing and cannot fault.
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>((r as *const f32).cast::<i8>())
            };
        }
        let mut i = 0;
        while i < p.len() {
            hint(&p[i]);
            i += 16;
        }
        if let Some(r) = p.last() {
            hint(r);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `unsafe` of the crate is in this module (its safety argument is the module docs'): no other
    /// source file has an `unsafe` block, function or impl.
    #[test]
    fn unsafe_code_lives_only_in_util_simd() {
        fn walk(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
            for e in std::fs::read_dir(dir).expect("readable directory") {
                let p = e.expect("entry").path();
                if p.is_dir() {
                    walk(&p, out);
                } else if p.extension().is_some_and(|x| x == "rs") {
                    out.push(p);
                }
            }
        }
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mine = src.join("util").join("simd");
        let mut files = Vec::new();
        walk(&src, &mut files);
        for f in files.iter().filter(|f| !f.starts_with(&mine)) {
            let text = std::fs::read_to_string(f).expect("readable source");
            for (n, line) in text.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                assert!(
                    !(code.contains("unsafe {")
                        || code.contains("unsafe fn")
                        || code.contains("unsafe impl")
                        || code.contains("target_feature")),
                    "{}:{}: unsafe code or target features outside util::simd",
                    f.display(),
                    n + 1
                );
            }
        }
    }

    /// A body runs the same in its AVX2 instance as portably.
    #[test]
    fn dispatch_runs_the_body() {
        let v: Vec<f64> = (0..100).map(|i| f64::from(i) * 0.37).collect();
        let sum = |v: &[f64]| {
            let mut acc = [0.0; 4];
            for c in v.as_chunks::<4>().0 {
                add4(&mut acc, *c);
            }
            hsum4(acc)
        };
        let a = dispatch(
            #[inline(always)]
            || sum(&v),
        );
        assert_eq!(a.to_bits(), sum(&v).to_bits());
        if let Some(t) = Avx2Fma::available() {
            assert_eq!(t.run(|| sum(&v)).to_bits(), a.to_bits());
        }
    }
}
