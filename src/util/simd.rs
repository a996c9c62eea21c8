//! Hot loops compiled twice: for the baseline x86-64 the crate is built for (SSE2, two
//! doubles a vector) and for AVX2 and FMA (four), the second chosen at run time where the CPU
//! has both ([`wide`]). The build stays portable (a binary built here runs on any x86-64 CPU)
//! while the numerical kernels of the adjustments use the vector width of the machine.
//!
//! Both builds give the same results bit for bit: Rust never fuses a multiply and an add
//! (no contraction without fast-math), and vectorising a loop over independent elements does
//! not reorder any sum, so the wider registers change only how many elements one instruction
//! computes. Each kernel's unit test checks this against its baseline build.

/// Set to `baseline` to run the baseline build of every kernel (for comparisons; the match
/// stage's scan too, which has its own variable for its narrower builds).
pub const KERNEL_ENV: &str = "ARMCAL_KERNEL";

/// Whether the AVX2 and FMA builds of the kernels run: the CPU has both, and
/// [`KERNEL_ENV`] does not ask for the baseline.
pub fn wide() -> bool {
    use std::sync::OnceLock;
    static WIDE: OnceLock<bool> = OnceLock::new();
    *WIDE.get_or_init(|| {
        if std::env::var(KERNEL_ENV).is_ok_and(|v| v == "baseline") {
            return false;
        }
        #[cfg(target_arch = "x86_64")]
        {
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// `$vis fn $name(args) -> ret` calling `$body(args)` (an `#[inline(always)]` function) built
/// for AVX2 and FMA where [`wide`] says so, for the baseline otherwise; `$name` is the
/// dispatching function, `$body` stays callable as the baseline build.
macro_rules! wide_kernel {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) -> $ret:ty = $body:path) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn wide_build($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                if $crate::util::simd::wide() {
                    // SAFETY: wide() checked that the CPU has AVX2 and FMA.
                    return unsafe { wide_build($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use wide_kernel;
