//! Sample-cloud figures (PNG or SVG) with plotters.
//!
//! Layout: a title over two panels. The left panel is the final planar
//! position cloud with equal metres per pixel on both axes, so the shape of
//! the spread is not distorted; the right panel is a command-specific view
//! (a scatter or a histogram).

use crate::output;
use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};
use std::path::Path;
use std::sync::OnceLock;

/// Output formats, chosen by file extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlotFormat {
    Png,
    Svg,
}

impl PlotFormat {
    pub fn from_path(path: &Path) -> Result<Self> {
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
        match ext.as_deref() {
            Some("png") => Ok(PlotFormat::Png),
            Some("svg") => Ok(PlotFormat::Svg),
            _ => bail!(
                "--plot {}: unsupported format; the file name must end in .png or .svg",
                path.display()
            ),
        }
    }
}

/// What the right-hand panel shows.
pub enum SidePanel {
    Scatter {
        title: String,
        points: Vec<(f64, f64)>,
        x_label: String,
        y_label: String,
    },
    Histogram {
        title: String,
        values: Vec<f64>,
        x_label: String,
    },
}

pub struct SamplePlot {
    pub title: String,
    /// Final planar positions, m.
    pub xy: Vec<(f64, f64)>,
    pub side: SidePanel,
}

const SIZE: (u32, u32) = (1400, 700);
pub(crate) const FONT: &str = "sans-serif";
const HIST_BINS: usize = 30;

/// Registers the embedded DejaVu Sans once: the `ab_glyph` text backend
/// has no system font lookup.
pub(crate) fn ensure_font() -> Result<()> {
    static OK: OnceLock<bool> = OnceLock::new();
    let ok = *OK.get_or_init(|| register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok());
    if ok {
        Ok(())
    } else {
        bail!("cannot load the embedded DejaVu Sans font")
    }
}

/// Draws `p` to `path` in format `fmt`, replacing the file atomically.
pub fn draw(path: &Path, fmt: PlotFormat, p: &SamplePlot) -> Result<()> {
    ensure_font()?;
    let ctx = || format!("cannot draw plot {}", path.display());
    match fmt {
        PlotFormat::Png => {
            // The bitmap backend encodes by the path's extension on
            // `present`, so render into a `.png` temporary beside the target.
            let tmp = output::temp_beside(path)?;
            {
                let root = BitMapBackend::new(tmp.path(), SIZE).into_drawing_area();
                render(&root, p).with_context(ctx)?;
                root.present().map_err(|e| anyhow!("{e}")).with_context(ctx)?;
            }
            output::persist(tmp, path)
        }
        PlotFormat::Svg => {
            let mut svg = String::new();
            {
                let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
                render(&root, p).with_context(ctx)?;
                root.present().map_err(|e| anyhow!("{e}")).with_context(ctx)?;
            }
            output::write_atomic(path, svg.as_bytes())
        }
    }
}

/// plotters' errors borrow the backend's error type; flatten to text.
pub(crate) fn pe<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("{e}")
}

fn render<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &SamplePlot) -> Result<()> {
    root.fill(&WHITE).map_err(pe)?;
    let body = root.titled(&p.title, (FONT, 26)).map_err(pe)?;
    let (w, _) = body.dim_in_pixel();
    let (left, right) = body.split_horizontally(w / 2);
    draw_cloud(&left, &p.xy)?;
    match &p.side {
        SidePanel::Scatter {
            title,
            points,
            x_label,
            y_label,
        } => draw_scatter(&right, title, points, x_label, y_label),
        SidePanel::Histogram {
            title,
            values,
            x_label,
        } => draw_histogram(&right, title, values, x_label),
    }
}

/// `[lo, hi]` of `v` padded by 5% (at least `min_span` wide in total).
pub fn padded_range(v: impl Iterator<Item = f64>, min_span: f64) -> (f64, f64) {
    let (lo, hi) = v
        .filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    if lo > hi {
        return (-0.5 * min_span, 0.5 * min_span);
    }
    let mid = 0.5 * (lo + hi);
    let half = (0.5 * (hi - lo) * 1.05).max(0.5 * min_span);
    (mid - half, mid + half)
}

/// Angles (rad) moved by whole turns to within half a turn of their
/// circular mean, so a cloud straddling ±180 deg is drawn in one piece.
pub fn unwrap_about_mean(angles: impl Iterator<Item = f64> + Clone) -> Vec<f64> {
    let (s, c) = angles
        .clone()
        .fold((0.0, 0.0), |(s, c), a| (s + a.sin(), c + a.cos()));
    let mean = s.atan2(c);
    angles.map(|a| mean + tandem::wrap_angle(a - mean)).collect()
}

/// Widens the smaller of two ranges so one unit spans the same number of
/// pixels on both axes of a `px` x `py` plotting area.
pub fn equal_aspect(x: (f64, f64), y: (f64, f64), px: u32, py: u32) -> ((f64, f64), (f64, f64)) {
    let (px, py) = (px.max(1) as f64, py.max(1) as f64);
    let per_px = ((x.1 - x.0) / px).max((y.1 - y.0) / py);
    let grow = |r: (f64, f64), pixels: f64| {
        let mid = 0.5 * (r.0 + r.1);
        let half = 0.5 * per_px * pixels;
        (mid - half, mid + half)
    };
    (grow(x, px), grow(y, py))
}

pub(crate) fn axis_style<'a, DB: DrawingBackend, X, Y>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    x_label: &str,
    y_label: &str,
    y_integer: bool,
) -> Result<()>
where
    X: plotters::coord::ranged1d::Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
{
    let count_fmt = |v: &f64| format!("{v:.0}");
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(x_label)
        .y_desc(y_label)
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 18))
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(BLACK.mix(0.04));
    if y_integer {
        mesh.y_label_formatter(&count_fmt);
    }
    mesh.draw().map_err(pe)
}

/// Common chart frame of a panel (same margins for the probe and the chart).
pub(crate) fn frame<'a, 'b, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(area);
    b.margin(15).x_label_area_size(50).y_label_area_size(70);
    b
}

fn draw_cloud<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, xy: &[(f64, f64)]) -> Result<()> {
    let area = area.titled("final position", (FONT, 20)).map_err(pe)?;
    // Measure the plotting area first (a chart without caption draws
    // nothing when built), then fit the ranges to it.
    let (px, py) = frame(&area)
        .build_cartesian_2d(0f64..1f64, 0f64..1f64)
        .map_err(pe)?
        .plotting_area()
        .dim_in_pixel();
    let xr = padded_range(xy.iter().map(|p| p.0), 1.0);
    let yr = padded_range(xy.iter().map(|p| p.1), 1.0);
    let (xr, yr) = equal_aspect(xr, yr, px, py);
    let mut chart = frame(&area)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(pe)?;
    axis_style(&mut chart, "x [m] (east)", "y [m] (north)", false)?;
    let style = BLUE.mix(0.35).filled();
    chart
        .draw_series(xy.iter().map(|&(x, y)| Circle::new((x, y), 2, style)))
        .map_err(pe)?
        .label(format!("samples ({})", xy.len()))
        .legend(move |(x, y)| Circle::new((x, y), 4, BLUE.filled()));
    let n = xy.len().max(1) as f64;
    let mean = (
        xy.iter().map(|p| p.0).sum::<f64>() / n,
        xy.iter().map(|p| p.1).sum::<f64>() / n,
    );
    chart
        .draw_series(std::iter::once(Cross::new(mean, 8, RED.stroke_width(3))))
        .map_err(pe)?
        .label(format!("mean ({:.2}, {:.2}) m", mean.0, mean.1))
        .legend(|(x, y)| Cross::new((x, y), 6, RED.stroke_width(3)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .draw()
        .map_err(pe)
}

fn draw_scatter<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    pts: &[(f64, f64)],
    x_label: &str,
    y_label: &str,
) -> Result<()> {
    let area = area.titled(title, (FONT, 20)).map_err(pe)?;
    let xr = padded_range(pts.iter().map(|p| p.0), 1.0);
    let yr = padded_range(pts.iter().map(|p| p.1), 1.0);
    let mut chart = frame(&area)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(pe)?;
    axis_style(&mut chart, x_label, y_label, false)?;
    let style = GREEN.mix(0.35).filled();
    chart
        .draw_series(pts.iter().map(|&(x, y)| Circle::new((x, y), 2, style)))
        .map_err(pe)?;
    Ok(())
}

/// Counts of `values` in `bins` equal bins over `[lo, hi]` (the top edge
/// belongs to the last bin).
pub fn histogram(values: &[f64], lo: f64, hi: f64, bins: usize) -> Vec<usize> {
    let mut c = vec![0usize; bins];
    let w = (hi - lo) / bins as f64;
    for &v in values.iter().filter(|v| v.is_finite()) {
        let k = (((v - lo) / w).floor().max(0.0) as usize).min(bins - 1);
        c[k] += 1;
    }
    c
}

fn draw_histogram<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    values: &[f64],
    x_label: &str,
) -> Result<()> {
    let area = area.titled(title, (FONT, 20)).map_err(pe)?;
    let (lo, hi) = padded_range(values.iter().copied(), 0.1);
    let counts = histogram(values, lo, hi, HIST_BINS);
    let top = counts.iter().copied().max().unwrap_or(0).max(1) as f64 * 1.1;
    let mut chart = frame(&area).build_cartesian_2d(lo..hi, 0f64..top).map_err(pe)?;
    axis_style(&mut chart, x_label, "samples per bin", true)?;
    let w = (hi - lo) / HIST_BINS as f64;
    let fill = BLUE.mix(0.5).filled();
    chart
        .draw_series(counts.iter().enumerate().map(|(k, &c)| {
            let x0 = lo + k as f64 * w;
            Rectangle::new([(x0, 0.0), (x0 + w, c as f64)], fill)
        }))
        .map_err(pe)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_by_extension() {
        assert_eq!(
            PlotFormat::from_path(Path::new("a/b.png")).unwrap(),
            PlotFormat::Png
        );
        assert_eq!(
            PlotFormat::from_path(Path::new("b.SVG")).unwrap(),
            PlotFormat::Svg
        );
        for bad in ["x.jpg", "x", "x.png.txt"] {
            let e = PlotFormat::from_path(Path::new(bad)).unwrap_err().to_string();
            assert!(e.contains(".png or .svg"), "{e}");
        }
    }

    #[test]
    fn equal_aspect_gives_equal_units_per_pixel() {
        let (x, y) = equal_aspect((0.0, 10.0), (-1.0, 1.0), 500, 250);
        assert!(((x.1 - x.0) / 500.0 - (y.1 - y.0) / 250.0).abs() < 1e-12);
        assert_eq!(x, (0.0, 10.0));
        assert!((y.0 + 2.5).abs() < 1e-12 && (y.1 - 2.5).abs() < 1e-12);
    }

    #[test]
    fn padded_range_handles_degenerate_input() {
        assert_eq!(padded_range([3.0].into_iter(), 1.0), (2.5, 3.5));
        assert_eq!(padded_range(std::iter::empty(), 2.0), (-1.0, 1.0));
        let (lo, hi) = padded_range([0.0, 10.0].into_iter(), 1.0);
        assert!(lo < 0.0 && hi > 10.0);
    }

    #[test]
    fn headings_are_unwrapped_about_their_circular_mean() {
        use std::f64::consts::PI;
        let a = [PI - 0.1, -PI + 0.1, PI - 0.05];
        let u = unwrap_about_mean(a.iter().copied());
        assert!(u.iter().all(|x| (x - PI).abs() < 0.2), "{u:?}");
        let b = [0.1, -0.2];
        let v = unwrap_about_mean(b.iter().copied());
        assert!(v.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12), "{v:?}");
    }

    #[test]
    fn histogram_counts_every_value_once() {
        let v = [0.0, 0.1, 0.5, 0.99, 1.0];
        let c = histogram(&v, 0.0, 1.0, 2);
        assert_eq!(c, vec![2, 3]);
    }
}
