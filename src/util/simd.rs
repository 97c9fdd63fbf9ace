//! The run-time instruction-set switch shared by every hand-vectorised kernel (fitters, detection,
//! spline evaluation, fast math): one cached CPU feature test, one process-wide enable flag
//! (`CKM_NO_SIMD` or [`set_simd_enabled`]).

/// True if this CPU supports AVX2 and FMA (cached by the standard library after the first call).
#[cfg(target_arch = "x86_64")]
#[inline]
pub fn avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// Whether the AVX2 path may be used: 0 = not yet decided, 1 = yes, 2 = no.
static SIMD_STATE: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// Allow (`true`, the default unless the environment variable `CKM_NO_SIMD` is set) or forbid the fitter's
/// AVX2 + FMA code path; it is only taken on CPUs that have those features. For A/B benchmarks and as an
/// escape hatch; results agree to rounding either way.
pub fn set_simd_enabled(enabled: bool) {
    SIMD_STATE.store(
        if enabled { 1 } else { 2 },
        std::sync::atomic::Ordering::Relaxed,
    );
}

/// True if this CPU has the AVX2 + FMA features of the fitter's fast path (whether or not it is enabled).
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
