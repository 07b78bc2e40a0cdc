//! The vector width of the engine's own elementwise loops. The crate compiles for the baseline
//! x86-64 (so a binary runs on any x86-64 host), which gives the compiler 128-bit vectors only;
//! faer picks AVX-512 or AVX2 at run time for the matmuls, and `multiversion!` does the same
//! for our row-wise passes: it compiles a function's body for AVX-512, for AVX2 + FMA and for
//! the baseline, and each call runs the best the CPU has (GELU on a million values: 2.0, 1.05
//! and 0.9 ns a value, baseline, AVX2, AVX-512). Results are the same at every level: Rust
//! never reassociates or contracts `f32` arithmetic, so wider vectors change how many lanes run
//! at once, not what is computed. Calling the compiled-for-AVX bodies after the CPU check is the
//! crate's only `unsafe`.

use std::cell::Cell;
use std::sync::OnceLock;

/// An instruction-set level the engine's loops are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// The x86-64 baseline (SSE2), or any other architecture.
    Base,
    /// AVX2 and FMA.
    Avx2,
    /// AVX-512 (F, VL, DQ, BW) with AVX2 and FMA.
    Avx512,
}

impl Level {
    /// Every level, lowest first.
    pub const ALL: [Level; 3] = [Level::Base, Level::Avx2, Level::Avx512];

    /// Whether this CPU runs it.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Level::Base => true,
                Level::Avx2 => has!("avx2") && has!("fma"),
                Level::Avx512 => {
                    Level::Avx2.supported()
                        && has!("avx512f")
                        && has!("avx512vl")
                        && has!("avx512dq")
                        && has!("avx512bw")
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Level::Base
        }
    }
}

thread_local! {
    static CAP: Cell<Option<Level>> = const { Cell::new(None) };
}

/// The environment variable that caps the level process-wide: `base`, `avx2` or `avx512` (for
/// a host where AVX-512 lowers the clock of other work, or to compare).
pub const LEVEL_VARIABLE: &str = "MATCHING_SIMD";

/// The level a [`LEVEL_VARIABLE`] value names.
pub fn parse_level(value: &str) -> Option<Level> {
    match value {
        "base" => Some(Level::Base),
        "avx2" => Some(Level::Avx2),
        "avx512" => Some(Level::Avx512),
        _ => None,
    }
}

/// The level the engine's loops run at on this thread: the best this CPU has, capped by
/// [`LEVEL_VARIABLE`] and within [`with_level`].
pub fn level() -> Level {
    static BEST: OnceLock<Level> = OnceLock::new();
    let best = *BEST.get_or_init(|| {
        let supported = Level::ALL
            .into_iter()
            .rev()
            .find(|l| l.supported())
            .unwrap_or(Level::Base);
        match std::env::var(LEVEL_VARIABLE) {
            Err(_) => supported,
            Ok(value) => match parse_level(&value) {
                Some(cap) => cap.min(supported),
                None => {
                    eprintln!(
                        "{LEVEL_VARIABLE}={value:?} is not base, avx2 or avx512; using {supported:?}"
                    );
                    supported
                }
            },
        }
    });
    CAP.get().map_or(best, |cap| cap.min(best))
}

/// Runs `f` with the engine's loops that this thread calls at `level` at most (for benchmarks
/// and tests that compare levels).
pub fn with_level<R>(level: Level, f: impl FnOnce() -> R) -> R {
    let before = CAP.replace(Some(level));
    let result = f();
    CAP.set(before);
    result
}

/// Defines a function whose body is compiled once per [`Level`] and dispatched by [`level`] at
/// each call. The closures in the body (those that rayon runs on other threads too) inherit the
/// level's target features; a function it calls gets them only when `#[inline(always)]`.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        #[allow(unsafe_code)]
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
                fn avx512($($arg: $ty),*) $body
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) $body
                match $crate::engine::simd::level() {
                    // SAFETY: `level` reports only levels this CPU supports.
                    $crate::engine::simd::Level::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::engine::simd::Level::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::engine::simd::Level::Base => {}
                }
            }
            $body
        }
    };
}
pub(crate) use multiversion;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_are_named_and_capped() {
        for (name, level) in [
            ("base", Level::Base),
            ("avx2", Level::Avx2),
            ("avx512", Level::Avx512),
        ] {
            assert_eq!(parse_level(name), Some(level));
        }
        assert_eq!(parse_level("sse"), None);
        assert!(Level::Base.supported());
        assert_eq!(with_level(Level::Base, level), Level::Base);
        assert!(level() >= Level::Base);
    }
}
