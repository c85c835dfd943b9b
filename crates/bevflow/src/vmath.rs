//! Element-wise functions of `f32` written without branches, table lookups or float-to-int
//! conversions, so that a loop of them compiles to vector instructions (the standard
//! library's `exp` and `ln_1p` are calls into libm, one value at a time).

/// `exp(x)` within 2 ulp: `x = k ln 2 + r` with `|r| <= ln 2 / 2`, `exp(r)` from the Cephes
/// `expf` polynomial, `2^k` written into the exponent bits. Inputs are clamped to
/// `[-87, 88]`: below, the result is `exp(-87) = 1.6e-38` instead of a denormal or zero.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to the nearest integer k, which then sits in the low
    // mantissa bits (two's complement), so the integer needs no conversion
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let k = shifted - ROUND;
    let r = x - k * LN2_HI - k * LN2_LO;
    let mut p = 1.987_569_2e-4_f32;
    for coefficient in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        0.5,
    ] {
        p = p * r + coefficient;
    }
    let k_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits()); // k mod 2^32
    let scale = f32::from_bits(k_bits.wrapping_add(127) << 23);
    (p * r * r + r + 1.0) * scale
}

/// `ln(1 + y)` for `y` in `[0, 1]`, within 2 ulp: `1 + y = 2^e m` with `m` in
/// `[sqrt(1/2), sqrt(2))` (`e` is 0 or 1 here), `ln(m)` from the Cephes `logf` polynomial in
/// `m - 1`, plus the rounding error of `1 + y` divided by `1 + y` (so that a tiny `y` keeps
/// its digits).
#[inline(always)]
pub fn ln_1p_unit(y: f32) -> f32 {
    let one_plus = 1.0 + y;
    let e = f32::from(u8::from(one_plus > std::f32::consts::SQRT_2)); // 0 or 1, no branch
    let f = one_plus * (1.0 - 0.5 * e) - 1.0;
    let lost = (y - (one_plus - 1.0)) / one_plus;
    let mut p = 7.037_683_6e-2_f32;
    for coefficient in [
        -1.151_461e-1,
        1.167_699_9e-1,
        -1.242_014_1e-1,
        1.424_932_3e-1,
        -1.666_805_8e-1,
        2.000_071_4e-1,
        -2.499_999_4e-1,
        3.333_333e-1,
    ] {
        p = p * f + coefficient;
    }
    let z = f * f;
    f * z * p - 0.5 * z + f + e * std::f32::consts::LN_2 + lost
}

/// `ln(1 + exp(x))`, as `max(x, 0) + ln(1 + exp(-|x|))` (no overflow at any `x`).
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + ln_1p_unit(exp(-x.abs()))
}

/// `1 / (1 + exp(-x))`, the derivative of [`softplus`].
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `count` points spread over `[lo, hi]`, ends included.
    fn points(lo: f64, hi: f64, count: usize) -> impl Iterator<Item = f32> {
        (0..count).map(move |i| (lo + (hi - lo) * i as f64 / (count - 1) as f64) as f32)
    }

    fn assert_relative(found: f32, expected: f64, tolerance: f64, what: &str) {
        let error = (found as f64 - expected).abs();
        assert!(
            error <= tolerance * expected.abs().max(1e-30),
            "{what}: {found} vs {expected}"
        );
    }

    #[test]
    fn exp_matches_f64() {
        for x in points(-87.0, 88.0, 100_001).chain([0.0, -1e-9, 1e-9]) {
            assert_relative(exp(x), (x as f64).exp(), 3e-7, &format!("exp({x})"));
        }
        assert!(exp(-1e4) > 0.0 && exp(-1e4) < 1e-37);
        assert!(exp(1e4).is_finite());
    }

    #[test]
    fn ln_1p_matches_f64_down_to_tiny_arguments() {
        for y in points(0.0, 1.0, 100_001).chain([1e-30, 1e-12, 3e-8, 0.414, 0.4143]) {
            assert_relative(
                ln_1p_unit(y),
                (y as f64).ln_1p(),
                3e-7,
                &format!("ln_1p({y})"),
            );
        }
    }

    #[test]
    fn softplus_and_sigmoid_match_f64() {
        for x in points(-60.0, 60.0, 100_001) {
            let e = (x as f64).exp();
            assert_relative(softplus(x), e.ln_1p(), 4e-7, &format!("softplus({x})"));
            assert_relative(sigmoid(x), e / (1.0 + e), 4e-7, &format!("sigmoid({x})"));
        }
        assert_eq!(softplus(30.0), 30.0);
        assert_eq!(sigmoid(30.0), 1.0);
    }
}
