//! Elementwise functions in plain `f32` arithmetic that the compiler vectorises: no libm call in
//! a hot loop (a scalar libm `exp` after an AVX-512 matmul runs tens of times slower on dirty
//! upper registers).

const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// Adding and subtracting this rounds an `f32` of magnitude below 2²² to the nearest integer.
const ROUND: f32 = 12_582_912.0;

/// `eˣ`, relative error below 1e-6 on [−87, 88]; clamped outside.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let r = (x * LOG2_E + ROUND) - ROUND;
    // x − r·ln2 in two parts (Cody–Waite), in [−ln2/2, ln2/2].
    let y = x - r * 0.693_145_75 - r * 1.428_606_8e-6;
    // e^y by its Taylor series (degree 7).
    let p = 1.0
        + y * (1.0
            + y * (0.5
                + y * (1.0 / 6.0
                    + y * (1.0 / 24.0 + y * (1.0 / 120.0 + y * (1.0 / 720.0 + y / 5040.0))))));
    // 2^r from the bits of r + 127 + ROUND (whole, so its low mantissa bits are r + 127 and
    // the rest shifts out): no integer conversion, so loops over this vectorise.
    let scale = f32::from_bits(((r + 127.0) + ROUND).to_bits() << 23);
    p * scale
}

/// `tanh x` from [`exp`].
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let e = exp(2.0 * x.clamp(-15.0, 15.0));
    (e - 1.0) / (e + 1.0)
}

const GELU_A: f32 = 0.797_884_6; // √(2/π)
const GELU_B: f32 = 0.044_715;

/// GELU (tanh form).
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh(GELU_A * (x + GELU_B * x * x * x)))
}

/// d GELU / dx.
#[inline(always)]
pub fn gelu_derivative(x: f32) -> f32 {
    let th = tanh(GELU_A * (x + GELU_B * x * x * x));
    0.5 * (1.0 + th) + 0.5 * x * (1.0 - th * th) * GELU_A * (1.0 + 3.0 * GELU_B * x * x)
}

/// `(sin x, cos x)` with range reduction to [−π/4, π/4]; absolute error below 1e-6 for
/// |x| < 10³ (a little more above, from `f32` range reduction).
#[inline(always)]
pub fn sin_cos(x: f32) -> (f32, f32) {
    use std::f32::consts::FRAC_2_PI;
    let q = (x * FRAC_2_PI + ROUND) - ROUND; // nearest multiple of π/2
    // Cody–Waite reduction in three parts of π/2.
    let r = x - q * 1.570_312_5 - q * 4.837_513e-4 - q * 7.549_79e-8;
    let r2 = r * r;
    let s =
        r * (1.0 + r2 * (-1.0 / 6.0 + r2 * (1.0 / 120.0 + r2 * (-1.0 / 5040.0 + r2 / 362_880.0))));
    let c = 1.0
        + r2 * (-0.5
            + r2 * (1.0 / 24.0 + r2 * (-1.0 / 720.0 + r2 * (1.0 / 40_320.0 - r2 / 3_628_800.0))));
    // The quadrant q mod 4 in float arithmetic and selects (no integer conversion), so loops
    // over lanes vectorise: 0 → (s, c), 1 → (c, −s), 2 → (−s, −c), 3 → (−c, s).
    // ⌊q/4⌋ by rounding q/4 − 3/8 to nearest (q is whole: q/4's fraction is 0, ¼, ½ or ¾).
    let quadrant = q - 4.0 * (((q * 0.25 - 0.375) + ROUND) - ROUND);
    let odd = quadrant == 1.0 || quadrant == 3.0;
    let (sin, cos) = if odd { (c, s) } else { (s, c) };
    let sin_sign = if quadrant >= 2.0 { -1.0 } else { 1.0 };
    let cos_sign = if quadrant == 1.0 || quadrant == 2.0 {
        -1.0
    } else {
        1.0
    };
    (sin * sin_sign, cos * cos_sign)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_std() {
        for i in -8000..8000 {
            let x = i as f32 * 0.01;
            let rel = (exp(x) - x.exp()).abs() / x.exp();
            assert!(rel < 1e-6, "exp({x}) off by {rel}");
        }
    }

    #[test]
    fn tanh_and_gelu_match_std() {
        for i in -2000..2000 {
            let x = i as f32 * 0.005;
            assert!((tanh(x) - x.tanh()).abs() < 1e-6, "tanh({x})");
            let g = 0.5 * x * (1.0 + (GELU_A * (x + GELU_B * x * x * x)).tanh());
            assert!((gelu(x) - g).abs() < 1e-5, "gelu({x})");
            let h = 1e-3f64;
            let gd =
                |x: f64| 0.5 * x * (1.0 + (0.797_884_560_8 * (x + 0.044_715 * x * x * x)).tanh());
            let fd = (gd(x as f64 + h) - gd(x as f64 - h)) / (2.0 * h);
            assert!((gelu_derivative(x) as f64 - fd).abs() < 1e-4, "gelu'({x})");
        }
    }

    #[test]
    fn sin_cos_match_std() {
        for i in -100_000..100_000 {
            let x = i as f32 * 0.01;
            let (s, c) = sin_cos(x);
            let (xs, xc) = (x as f64).sin_cos();
            assert!(
                (s as f64 - xs).abs() < 2e-5 && (c as f64 - xc).abs() < 2e-5,
                "sin_cos({x})"
            );
        }
    }
}
