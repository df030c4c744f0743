//! Colour maps: a perceptually ordered dark-blue → green → yellow ramp (viridis-like,
//! piecewise linear through nine anchor colours).

use crate::render::Rgb;

const ANCHORS: [[f64; 3]; 9] = [
    [68.0, 1.0, 84.0],
    [71.0, 44.0, 122.0],
    [59.0, 81.0, 139.0],
    [44.0, 113.0, 142.0],
    [33.0, 144.0, 141.0],
    [39.0, 173.0, 129.0],
    [92.0, 200.0, 99.0],
    [170.0, 220.0, 50.0],
    [253.0, 231.0, 37.0],
];

/// Colour for `t ∈ [0, 1]` (clamped; NaN maps to 0).
pub fn viridis(t: f64) -> Rgb {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let x = t * (ANCHORS.len() - 1) as f64;
    let i = (x.floor() as usize).min(ANCHORS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (ANCHORS[i], ANCHORS[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round() as u8)
}

/// Colour of `v` on the scale `[lo, hi]`; non-finite values are drawn mid-grey.
pub fn viridis_or_nan(v: f32, lo: f64, hi: f64) -> Rgb {
    if !v.is_finite() {
        return [128, 128, 128];
    }
    let span = hi - lo;
    let t = if span > 0.0 {
        (v as f64 - lo) / span
    } else {
        0.5
    };
    viridis(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_hits_its_ends_and_brightens_monotonically() {
        assert_eq!(viridis(0.0), [68, 1, 84]);
        assert_eq!(viridis(1.0), [253, 231, 37]);
        assert_eq!(viridis(-3.0), viridis(0.0));
        assert_eq!(viridis(f64::NAN), viridis(0.0));
        let lum = |c: Rgb| 0.2126 * c[0] as f64 + 0.7152 * c[1] as f64 + 0.0722 * c[2] as f64;
        let mut prev = -1.0;
        for i in 0..=100 {
            let l = lum(viridis(i as f64 / 100.0));
            assert!(l >= prev - 0.5, "{i}");
            prev = l;
        }
        assert_eq!(viridis_or_nan(f32::NAN, 0.0, 1.0), [128, 128, 128]);
    }
}
