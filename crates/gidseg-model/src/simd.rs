//! Runtime CPU dispatch for the hand-written kernels: the same Rust loop compiled twice, once for
//! the baseline target and once with AVX2 + FMA, picked once per call by feature detection. The
//! binary stays portable to any x86-64 (or other) CPU while the hot loops vectorise 8-wide.

/// Defines `pub fn $name(args) -> ret` that runs `$body` with AVX2 + FMA where the CPU has them.
macro_rules! dispatch_avx2 {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn generic($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { generic($($arg),*) }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the features `avx2` was compiled for were just detected on this CPU.
                    return unsafe { avx2($($arg),*) };
                }
            }
            generic($($arg),*)
        }
    };
}
pub(crate) use dispatch_avx2;
