//! Run-time dispatch to an AVX2 copy of a kernel.

/// Defines `fn $name` that calls `$body` (an `#[inline(always)]` function with the same
/// parameters) through a copy compiled with AVX2 enabled where the processor has it, and
/// directly otherwise. The copy inlines `$body` and runs the same operations in the same
/// order (no fused multiply-adds are formed), so both give bit-identical results. The body
/// must be a named function: a closure handed to the AVX2 copy is not inlined into it (HyQ's
/// discrete Riccati segment measured 20.7 against 16–17 µs).
///
/// Generics and a `where` clause go in brackets:
/// `avx2_dispatch! { pub fn f[const N: usize](x: &[f64; N]) -> f64 where [] => f_body; }`.
macro_rules! avx2_dispatch {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident [$($gen:tt)*] ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)?
        where [$($wh:tt)*] => $body:ident;
    ) => {
        $(#[$meta])*
        $vis fn $name<$($gen)*>($($arg: $ty),*) $(-> $ret)? where $($wh)* {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2<$($gen)*>($($arg: $ty),*) $(-> $ret)? where $($wh)* {
                    $body($($arg),*)
                }
                // SAFETY: the processor supports the enabled feature (checked just above).
                return unsafe { avx2($($arg),*) };
            }
            $body($($arg),*)
        }
    };
}

pub(crate) use avx2_dispatch;
