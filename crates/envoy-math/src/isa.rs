//! [`Isa`]: which instruction set the SIMD kernels are compiled for, chosen at run time.
//!
//! Kernels are compiled once per ISA (a `#[target_feature]` function per variant, each
//! instantiating the same generic code over [`crate::Float`] lanes) and dispatched on an `Isa`
//! value. Nothing here is global or mutable: the caller obtains an `Isa` once —
//! [`Isa::best`], or [`Isa::from_env`] to honour the `ENVOY_ISA` override — and passes it on.
//! The CPU is queried through `is_x86_feature_detected!`, which the standard library caches.

use core::fmt;
use core::str::FromStr;

/// An instruction-set level for SIMD kernels, ordered from least to most capable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Baseline code for the compilation target (no run-time target features; on x86-64 that
    /// is SSE2). Always available.
    Scalar,
    /// x86 SSE4.2 (and the SSE levels below it).
    Sse42,
    /// x86 AVX2 with FMA.
    Avx2,
    /// x86 AVX-512 F, BW, DQ and VL (with AVX2 and FMA).
    Avx512,
}

/// The environment variable [`Isa::from_env`] reads.
pub const ISA_ENV_VAR: &str = "ENVOY_ISA";

impl Isa {
    /// Every level, in increasing order.
    pub const ALL: [Isa; 4] = [Isa::Scalar, Isa::Sse42, Isa::Avx2, Isa::Avx512];

    /// The name `ENVOY_ISA` accepts for this level: `scalar`, `sse4.2`, `avx2` or `avx512`.
    pub const fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Sse42 => "sse4.2",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// The widest `f32` vector this level handles natively, in lanes (1, 4, 8 or 16).
    pub const fn native_width(self) -> usize {
        match self {
            Isa::Scalar => 1,
            Isa::Sse42 => 4,
            Isa::Avx2 => 8,
            Isa::Avx512 => 16,
        }
    }

    /// True when this CPU can run code compiled for this level.
    #[inline]
    pub fn is_available(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
            Isa::Sse42 => std::arch::is_x86_feature_detected!("sse4.2"),
            #[cfg(all(
                any(target_arch = "x86", target_arch = "x86_64"),
                target_feature = "sse2"
            ))]
            Isa::Avx2 => crate::x86::has_avx2(),
            #[cfg(all(
                any(target_arch = "x86", target_arch = "x86_64"),
                target_feature = "sse2"
            ))]
            Isa::Avx512 => crate::x86::has_avx512(),
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The most capable level this CPU supports.
    #[inline]
    pub fn best() -> Isa {
        Isa::ALL
            .into_iter()
            .rev()
            .find(|isa| isa.is_available())
            .unwrap_or(Isa::Scalar)
    }

    /// Every level this CPU supports, in increasing order (always starts with `Scalar`).
    pub fn available() -> impl Iterator<Item = Isa> {
        Isa::ALL.into_iter().filter(|isa| isa.is_available())
    }

    /// The most capable available level not above `self`: what to run when `self` was asked
    /// for. Never a level the CPU lacks.
    #[inline]
    pub fn clamp_to_available(self) -> Isa {
        Isa::ALL
            .into_iter()
            .rev()
            .find(|isa| *isa <= self && isa.is_available())
            .unwrap_or(Isa::Scalar)
    }

    /// Parses a level name (case-insensitive; `sse4.2`, `sse42` and `sse` are all `Sse42`,
    /// `avx512` may be written `avx-512` or `avx512f`).
    pub fn parse(s: &str) -> Option<Isa> {
        match s.trim().to_ascii_lowercase().as_str() {
            "scalar" | "none" | "generic" => Some(Isa::Scalar),
            "sse4.2" | "sse42" | "sse4" | "sse" => Some(Isa::Sse42),
            "avx2" | "avx" => Some(Isa::Avx2),
            "avx512" | "avx-512" | "avx512f" => Some(Isa::Avx512),
            _ => None,
        }
    }

    /// The level for an override value: `None` (or an unrecognised name) gives [`Isa::best`];
    /// a name gives that level, lowered to the best available one below it when the CPU lacks
    /// it. [`Isa::from_env`] is this applied to `ENVOY_ISA`.
    pub fn resolve(value: Option<&str>) -> Isa {
        match value.and_then(Isa::parse) {
            Some(isa) => isa.clamp_to_available(),
            None => Isa::best(),
        }
    }

    /// The level chosen by the `ENVOY_ISA` environment variable (`scalar`, `sse4.2`, `avx2`,
    /// `avx512`), or [`Isa::best`] when it is unset or unrecognised. A level the CPU lacks is
    /// lowered to the best one it has. Read the variable once and pass the result on.
    pub fn from_env() -> Isa {
        Isa::resolve(std::env::var(ISA_ENV_VAR).ok().as_deref())
    }
}

/// An [`Isa`] this CPU is known to support: the proof dispatchers need before they call a
/// `#[target_feature]` kernel. The only ways to make one check the CPU, so holding one makes
/// calling that level's code sound.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct AvailableIsa(Isa);

impl AvailableIsa {
    /// `Some` when the CPU supports `isa`.
    #[inline]
    pub fn new(isa: Isa) -> Option<Self> {
        isa.is_available().then_some(Self(isa))
    }
    /// `isa`, or the best available level below it ([`Isa::clamp_to_available`]).
    #[inline]
    pub fn clamped(isa: Isa) -> Self {
        Self(isa.clamp_to_available())
    }
    /// The best level of this CPU ([`Isa::best`]).
    #[inline]
    pub fn best() -> Self {
        Self(Isa::best())
    }
    /// The level `ENVOY_ISA` asks for ([`Isa::from_env`]).
    #[inline]
    pub fn from_env() -> Self {
        Self(Isa::from_env())
    }
    /// The scalar level, available everywhere.
    #[inline]
    pub const fn scalar() -> Self {
        Self(Isa::Scalar)
    }
    /// Every available level, in increasing order.
    pub fn all() -> impl Iterator<Item = Self> {
        Isa::available().map(Self)
    }
    /// The level.
    #[inline(always)]
    pub const fn get(self) -> Isa {
        self.0
    }
}

impl fmt::Display for AvailableIsa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.0.name())
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The error of parsing an unknown [`Isa`] name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParseIsaError(pub String);

impl fmt::Display for ParseIsaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "unknown ISA `{}` (expected scalar, sse4.2, avx2 or avx512)",
            self.0
        )
    }
}

impl std::error::Error for ParseIsaError {}

impl FromStr for Isa {
    type Err = ParseIsaError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Isa::parse(s).ok_or_else(|| ParseIsaError(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for isa in Isa::ALL {
            assert_eq!(isa.name().parse::<Isa>(), Ok(isa));
            assert_eq!(isa.to_string(), isa.name());
        }
        assert!("neon".parse::<Isa>().is_err());
    }

    #[test]
    fn never_picks_a_missing_level() {
        assert!(Isa::best().is_available());
        assert_eq!(Isa::resolve(None), Isa::best());
        assert_eq!(Isa::resolve(Some("bogus")), Isa::best());
        assert_eq!(Isa::resolve(Some("scalar")), Isa::Scalar);
        for isa in Isa::ALL {
            let got = Isa::resolve(Some(isa.name()));
            assert!(got.is_available() && got <= isa);
            if isa.is_available() {
                assert_eq!(got, isa);
            }
        }
        assert_eq!(Isa::available().next(), Some(Isa::Scalar));
    }
}
