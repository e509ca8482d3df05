//! Tone curves for cross-spectral augmentation: a monotonic remapping of a normalised grey
//! image (values in `[0, 1]`) that keeps 0 and 1 fixed, so a network trained on stereo
//! pairs whose views went through different curves learns to match structure, not
//! absolute brightness (the VIS and NIR views of one surface differ in exactly that way).
//!
//! | name | curve |
//! |---|---|
//! | `identity` | `y = x` |
//! | `sqrt` | `y = sqrt(x)` |
//! | `1-sqrt(1-x)` | `y = 1 - sqrt(1 - x)` |
//! | `pow2`, `pow4` | `y = x^n` |
//! | `1-pow2(1-x)`, `1-pow4(1-x)` | `y = 1 - (1 - x)^n` |
//! | `log2(x+1)` | `y = log2(x + 1)` |
//! | `1-log2(2-x)` | `y = 1 - log2(2 - x)` |

use std::fmt;
use std::str::FromStr;

use crate::rng::Rng;

/// One tone curve (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ToneCurve {
    Identity,
    Sqrt,
    OneMinusSqrtOneMinus,
    /// `x^n`.
    Pow(u32),
    /// `1 - (1 - x)^n`.
    OneMinusPowOneMinus(u32),
    Log2,
    OneMinusLog2TwoMinus,
}

impl ToneCurve {
    /// The augmentation's nine curves (the powered ones with `n` = 2 and 4).
    pub const ALL: [ToneCurve; 9] = [
        ToneCurve::Identity,
        ToneCurve::Sqrt,
        ToneCurve::OneMinusSqrtOneMinus,
        ToneCurve::Pow(2),
        ToneCurve::Pow(4),
        ToneCurve::OneMinusPowOneMinus(2),
        ToneCurve::OneMinusPowOneMinus(4),
        ToneCurve::Log2,
        ToneCurve::OneMinusLog2TwoMinus,
    ];

    /// The curve at `x`, which is first clamped to `[0, 1]` (NaN stays NaN).
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        let x = x.clamp(0.0, 1.0);
        match self {
            ToneCurve::Identity => x,
            ToneCurve::Sqrt => x.sqrt(),
            ToneCurve::OneMinusSqrtOneMinus => 1.0 - (1.0 - x).sqrt(),
            ToneCurve::Pow(n) => x.powi(n as i32),
            ToneCurve::OneMinusPowOneMinus(n) => 1.0 - (1.0 - x).powi(n as i32),
            ToneCurve::Log2 => (x + 1.0).log2(),
            ToneCurve::OneMinusLog2TwoMinus => 1.0 - (2.0 - x).log2(),
        }
    }

    /// A curve drawn uniformly from [`ToneCurve::ALL`].
    pub fn random(rng: &mut Rng) -> ToneCurve {
        ToneCurve::ALL[(rng.next_u64() % ToneCurve::ALL.len() as u64) as usize]
    }

    /// The curve's name (what [`FromStr`] reads).
    pub fn name(self) -> String {
        match self {
            ToneCurve::Identity => "identity".into(),
            ToneCurve::Sqrt => "sqrt".into(),
            ToneCurve::OneMinusSqrtOneMinus => "1-sqrt(1-x)".into(),
            ToneCurve::Pow(n) => format!("pow{n}"),
            ToneCurve::OneMinusPowOneMinus(n) => format!("1-pow{n}(1-x)"),
            ToneCurve::Log2 => "log2(x+1)".into(),
            ToneCurve::OneMinusLog2TwoMinus => "1-log2(2-x)".into(),
        }
    }
}

impl fmt::Display for ToneCurve {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// A tone-curve name that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown tone curve {0:?} (known: identity, sqrt, 1-sqrt(1-x), powN, 1-powN(1-x), log2(x+1), 1-log2(2-x))")]
pub struct ToneCurveError(pub String);

impl FromStr for ToneCurve {
    type Err = ToneCurveError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t: String = s
            .chars()
            .filter(|c| !c.is_whitespace())
            .collect::<String>()
            .to_ascii_lowercase();
        let err = || ToneCurveError(s.to_string());
        let power = |p: &str| match p.parse::<u32>() {
            Ok(n) if n >= 1 => Ok(n),
            _ => Err(err()),
        };
        Ok(match t.as_str() {
            "identity" => ToneCurve::Identity,
            "sqrt" => ToneCurve::Sqrt,
            "1-sqrt(1-x)" => ToneCurve::OneMinusSqrtOneMinus,
            "log2(x+1)" | "log2" => ToneCurve::Log2,
            "1-log2(2-x)" => ToneCurve::OneMinusLog2TwoMinus,
            _ => {
                if let Some(n) = t.strip_prefix("1-pow").and_then(|r| r.strip_suffix("(1-x)")) {
                    ToneCurve::OneMinusPowOneMinus(power(n)?)
                } else if let Some(n) = t.strip_prefix("pow") {
                    ToneCurve::Pow(power(n)?)
                } else {
                    return Err(err());
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_curve_is_monotonic_and_fixes_the_ends() {
        for c in ToneCurve::ALL {
            assert!(c.apply(0.0).abs() < 1e-6, "{c}: f(0) = {}", c.apply(0.0));
            assert!((c.apply(1.0) - 1.0).abs() < 1e-6, "{c}: f(1) = {}", c.apply(1.0));
            let mut prev = c.apply(0.0);
            for i in 1..=1000 {
                let y = c.apply(i as f32 / 1000.0);
                // Non-decreasing in f32 (1 - (1 - x)^4 rounds to 1 near x = 1).
                assert!(y >= prev, "{c} decreases at {}", i as f32 / 1000.0);
                prev = y;
            }
            let (a, m, b) = (c.apply(0.25), c.apply(0.5), c.apply(0.75));
            assert!(0.0 < a && a < m && m < b && b < 1.0, "{c}: {a} {m} {b}");
            assert_eq!(c.apply(-0.5), c.apply(0.0));
            assert_eq!(c.apply(7.0), c.apply(1.0));
        }
        assert!((ToneCurve::Pow(2).apply(0.5) - 0.25).abs() < 1e-7);
        assert!((ToneCurve::OneMinusPowOneMinus(4).apply(0.5) - 0.9375).abs() < 1e-7);
        assert!((ToneCurve::Log2.apply(0.5) - 1.5f32.log2()).abs() < 1e-7);
    }

    #[test]
    fn names_parse_back_and_random_draws_every_curve() {
        for c in ToneCurve::ALL {
            assert_eq!(c.name().parse::<ToneCurve>().unwrap(), c);
        }
        assert_eq!(" POW4 ".parse::<ToneCurve>().unwrap(), ToneCurve::Pow(4));
        assert!("pow0".parse::<ToneCurve>().is_err());
        assert!("gamma".parse::<ToneCurve>().unwrap_err().to_string().contains("gamma"));
        let mut rng = Rng::new(&[1]);
        let mut seen = std::collections::HashSet::new();
        for _ in 0..500 {
            seen.insert(ToneCurve::random(&mut rng));
        }
        assert_eq!(seen.len(), ToneCurve::ALL.len());
    }
}
