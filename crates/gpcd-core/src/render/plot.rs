//! Small plots on the renderer's canvas: histograms (latency distributions in the bench
//! figures).

use crate::error::{Error, Result};
use crate::render::image::{Image, Rgb};
use crate::render::{colormap, format_value};

/// Histogram options. Sizes in pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct HistogramOptions {
    pub width: u32,
    pub height: u32,
    /// Number of equal-width bins between the smallest and largest value.
    pub bins: usize,
    pub title: String,
    /// Unit / quantity of the x axis, e.g. "ms".
    pub x_label: String,
    /// Mark the median and the 99th percentile with vertical lines.
    pub mark_percentiles: bool,
}

impl Default for HistogramOptions {
    fn default() -> Self {
        HistogramOptions {
            width: 640,
            height: 360,
            bins: 40,
            title: String::new(),
            x_label: String::new(),
            mark_percentiles: true,
        }
    }
}

/// Bin counts of `values` over `[lo, hi]` in `bins` equal bins (the maximum goes into the
/// last bin). Non-finite values are ignored.
pub fn bin_counts(values: &[f64], lo: f64, hi: f64, bins: usize) -> Vec<usize> {
    let mut counts = vec![0usize; bins.max(1)];
    let span = hi - lo;
    for &v in values.iter().filter(|v| v.is_finite()) {
        let t = if span > 0.0 { (v - lo) / span } else { 0.0 };
        let b = ((t * bins as f64).floor().max(0.0) as usize).min(counts.len() - 1);
        counts[b] += 1;
    }
    counts
}

/// The `q`-quantile (0..1) of the finite values by nearest rank (the ⌈q·n⌉-th smallest, at
/// least the first), `None` when there are none. Same definition as the latency tables.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let r = ((q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize).clamp(1, v.len());
    Some(v[r - 1])
}

/// Draws a histogram of `values` with axes, tick labels, title and percentile markers.
pub fn histogram(values: &[f64], opt: &HistogramOptions) -> Result<Image> {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return Err(Error::Empty {
            what: format!("histogram {:?}", opt.title),
        });
    }
    if opt.bins == 0 {
        return Err(Error::invalid("histogram bins", "must be at least 1"));
    }
    let mut im = Image::new(opt.width, opt.height, [255, 255, 255])?;
    let ink: Rgb = [0, 0, 0];
    let (lo, hi) = finite
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let hi = if hi > lo { hi } else { lo + 1.0 };
    let counts = bin_counts(&finite, lo, hi, opt.bins);
    let cmax = counts.iter().copied().max().unwrap_or(1).max(1);
    let th = Image::text_height(1) as i64;
    let (left, right, top, bottom) = (
        48i64,
        opt.width as i64 - 12,
        14 + th + 6,
        opt.height as i64 - 2 * th - 14,
    );
    if right - left < opt.bins as i64 || bottom - top < 10 {
        return Err(Error::invalid(
            "histogram size",
            format!(
                "{}x{} is too small for {} bins",
                opt.width, opt.height, opt.bins
            ),
        ));
    }
    im.draw_text(left, 6, &opt.title, 1, ink);
    let pw = (right - left) as f64;
    let x_of = |v: f64| left + ((v - lo) / (hi - lo) * pw).round() as i64;
    for (b, &c) in counts.iter().enumerate() {
        let x0 = left + (b as f64 * pw / opt.bins as f64).round() as i64;
        let x1 = left + ((b + 1) as f64 * pw / opt.bins as f64).round() as i64;
        let hgt = ((c as f64 / cmax as f64) * (bottom - top) as f64).round() as i64;
        im.fill_rect(
            x0,
            bottom - hgt,
            (x1 - x0 - 1).max(1),
            hgt,
            colormap::viridis(0.35),
        );
    }
    im.draw_line(left, bottom, right, bottom, ink);
    im.draw_line(left, top, left, bottom, ink);
    // Axis labels: count at the top of the y axis, min / mid / max on the x axis.
    let cm = cmax.to_string();
    im.draw_text(
        left - 4 - Image::text_width(&cm, 1) as i64,
        top,
        &cm,
        1,
        ink,
    );
    im.draw_text(left - 10, bottom - th, "0", 1, ink);
    for v in [lo, (lo + hi) / 2.0, hi] {
        let s = format_value(v);
        let tw = Image::text_width(&s, 1) as i64;
        // Centred under the tick, kept inside the image.
        let x = (x_of(v) - tw / 2).min(opt.width as i64 - 1 - tw).max(0);
        im.draw_line(x_of(v), bottom, x_of(v), bottom + 3, ink);
        im.draw_text(x, bottom + 6, &s, 1, ink);
    }
    let xl = format!("{} (n = {})", opt.x_label, finite.len());
    im.draw_text(
        left + (pw as i64 - Image::text_width(&xl, 1) as i64) / 2,
        bottom + 8 + th,
        &xl,
        1,
        ink,
    );
    if opt.mark_percentiles {
        for (q, name, c) in [(0.5, "P50", [200, 60, 40]), (0.99, "P99", [40, 40, 200])] {
            if let Some(v) = quantile(&finite, q) {
                let x = x_of(v);
                for y in (top..bottom).step_by(4) {
                    im.draw_line(x, y, x, y + 1, c);
                }
                let label = format!("{name} {}", format_value(v));
                let w = Image::text_width(&label, 1) as i64;
                let tx = if x + 3 + w < right { x + 3 } else { x - 3 - w };
                let ty = if name == "P50" { top } else { top + th + 3 };
                im.draw_text(tx, ty, &label, 1, c);
            }
        }
    }
    Ok(im)
}

/// One [`histogram`] per named series (e.g. seconds per cloud of each method), stacked
/// top to bottom in one image with a 6-pixel gap; each is titled `"{name}: {title}"` and
/// drawn with `opt` otherwise. Every series needs at least one finite value.
pub fn histogram_stack(series: &[(String, Vec<f64>)], opt: &HistogramOptions) -> Result<Image> {
    if series.is_empty() {
        return Err(Error::Empty {
            what: "histogram stack (no series)".into(),
        });
    }
    let plots = series
        .iter()
        .map(|(name, v)| {
            let o = HistogramOptions {
                title: if opt.title.is_empty() {
                    name.clone()
                } else {
                    format!("{name}: {}", opt.title)
                },
                ..opt.clone()
            };
            histogram(v, &o)
        })
        .collect::<Result<Vec<_>>>()?;
    Image::vstack(&plots, 6, [255, 255, 255])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_and_quantiles_match_hand_counts() {
        let v = [0.0, 0.1, 0.2, 0.5, 0.9, 1.0, f64::NAN];
        assert_eq!(bin_counts(&v, 0.0, 1.0, 2), vec![3, 3]);
        assert_eq!(bin_counts(&v, 0.0, 1.0, 4), vec![3, 0, 1, 2]);
        // Six finite values: the median is the 3rd smallest, q = 0 the smallest.
        assert_eq!(quantile(&v, 0.5), Some(0.2));
        assert_eq!(quantile(&v, 0.51), Some(0.5));
        assert_eq!(quantile(&v, 0.0), Some(0.0));
        assert_eq!(quantile(&v, 1.0), Some(1.0));
        assert_eq!(quantile(&[f64::NAN], 0.5), None);
    }

    #[test]
    fn histogram_draws_bars_proportional_to_counts() {
        // 3 values in the first bin, 1 in the last: the first bar is 3× as tall.
        let v = [1.0, 1.0, 1.0, 2.0];
        let opt = HistogramOptions {
            bins: 2,
            mark_percentiles: false,
            ..HistogramOptions::default()
        };
        let im = histogram(&v, &opt).unwrap();
        let bar = colormap::viridis(0.35);
        let column = |x: i64| {
            (0..im.height as i64)
                .filter(|&y| im.get(x, y) == Some(bar))
                .count()
        };
        let (a, b) = (column(100), column(600));
        assert!(a > 0 && b > 0);
        assert!((a as f64 / b as f64 - 3.0).abs() < 0.05, "{a} {b}");
        assert!(histogram(&[f64::NAN], &opt).is_err());
        let tiny = HistogramOptions {
            width: 40,
            height: 30,
            ..opt
        };
        assert!(histogram(&v, &tiny).is_err());
    }

    #[test]
    fn stack_has_one_plot_per_series() {
        let opt = HistogramOptions {
            width: 300,
            height: 120,
            bins: 5,
            title: "time per cloud".into(),
            ..HistogramOptions::default()
        };
        let s = vec![
            ("a".to_string(), vec![1.0, 2.0, 3.0]),
            ("b".to_string(), vec![0.5]),
        ];
        let im = histogram_stack(&s, &opt).unwrap();
        assert_eq!((im.width, im.height), (300, 2 * 120 + 6));
        assert!(histogram_stack(&[], &opt).is_err());
        assert!(histogram_stack(&[("c".into(), vec![f64::NAN])], &opt).is_err());
    }
}
