//! Evaluation figures (PNG and SVG, plotters, embedded DejaVu font).
//!
//! Every series comes from [`FigureData`] (also written as `figures.json`),
//! which is derived from the same results as the summary: nothing here
//! computes statistics of its own beyond normalising counts for display.

use crate::output;
use crate::plot::{ensure_font, pe, FONT};
use anyhow::{Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use tandem::eval::{FigureData, Histogram1d, SampleRun};

/// One written figure.
pub struct Figure {
    pub stem: &'static str,
    pub caption: String,
    pub png: PathBuf,
    pub svg: PathBuf,
    /// The SVG document (for embedding in the HTML report).
    pub svg_text: String,
}

#[derive(Clone, Copy)]
enum Kind {
    Trajectories,
    SampleSeries,
    MeanCost,
    StepCost,
    Separation,
    Ranges,
    Transient,
}

impl Kind {
    const ALL: [Kind; 7] = [
        Kind::Trajectories,
        Kind::SampleSeries,
        Kind::MeanCost,
        Kind::StepCost,
        Kind::Separation,
        Kind::Ranges,
        Kind::Transient,
    ];

    fn stem(self) -> &'static str {
        match self {
            Kind::Trajectories => "trajectories",
            Kind::SampleSeries => "sample_run",
            Kind::MeanCost => "mean_cost_hist",
            Kind::StepCost => "step_cost_hist",
            Kind::Separation => "separation_hist",
            Kind::Ranges => "range_density",
            Kind::Transient => "transient",
        }
    }

    fn size(self) -> (u32, u32) {
        match self {
            Kind::Trajectories => (1400, 720),
            Kind::SampleSeries => (1400, 1050),
            Kind::Ranges => (1300, 1200),
            Kind::Transient => (1400, 650),
            _ => (1100, 650),
        }
    }
}

/// Strategy colours, by position in the strategy list.
fn colour(i: usize) -> RGBColor {
    const P: [RGBColor; 6] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
    ];
    P[i % P.len()]
}

/// The two strategies whose sample runs are drawn: the first (the
/// coordinated policy) and the uncoordinated baseline, else the standoff,
/// else the second.
pub fn featured(fd: &FigureData) -> Vec<usize> {
    let pick = ["uncoordinated", "standoff"]
        .iter()
        .find_map(|n| fd.strategies.iter().position(|s| s == n))
        .or(if fd.strategies.len() > 1 { Some(1) } else { None });
    std::iter::once(0).chain(pick.filter(|&p| p != 0)).collect()
}

/// Draws every figure into `dir` as `<stem>.png` and `<stem>.svg`.
pub fn write_all(dir: &Path, fd: &FigureData) -> Result<Vec<Figure>> {
    ensure_font()?;
    let mut out = Vec::new();
    for kind in Kind::ALL {
        let stem = kind.stem();
        let png = dir.join(format!("{stem}.png"));
        let svg = dir.join(format!("{stem}.svg"));
        let ctx = || format!("cannot draw figure {stem}");
        let tmp = output::temp_beside(&png)?;
        {
            // The bitmap backend picks the encoder from the extension.
            let root = BitMapBackend::new(tmp.path(), kind.size()).into_drawing_area();
            render(kind, &root, fd).with_context(ctx)?;
            root.present().map_err(pe).with_context(ctx)?;
        }
        output::persist(tmp, &png)?;
        let mut text = String::new();
        {
            let root = SVGBackend::with_string(&mut text, kind.size()).into_drawing_area();
            render(kind, &root, fd).with_context(ctx)?;
            root.present().map_err(pe).with_context(ctx)?;
        }
        output::write_atomic(&svg, text.as_bytes())?;
        out.push(Figure {
            stem,
            caption: caption(kind, fd),
            png,
            svg,
            svg_text: text,
        });
    }
    Ok(out)
}

fn caption(kind: Kind, fd: &FigureData) -> String {
    let names = |idx: &[usize]| {
        idx.iter()
            .map(|&i| fd.strategies[i].as_str())
            .collect::<Vec<_>>()
            .join(" and ")
    };
    let run = fd.samples.first().map(|s| s.run).unwrap_or(0);
    match kind {
        Kind::Trajectories => format!(
            "Sample trajectories of {} over the first 3 minutes of steady-state run {run} (same target path), world frame.",
            names(&featured(fd))
        ),
        Kind::SampleSeries => format!(
            "Distances, separation angle and cost over time in the same run ({}).",
            names(&featured(fd))
        ),
        Kind::MeanCost => "Time-averaged cost per run (after warm-up), per strategy.".into(),
        Kind::StepCost => "Per-step cost after warm-up, log counts.".into(),
        Kind::Separation => "Separation angle between the UAVs' bearings from the target, after warm-up.".into(),
        Kind::Ranges => "Joint density of the planar distances (rho_1, rho_2) after warm-up.".into(),
        Kind::Transient => "Transient from z0: mean and 98th percentile of the cost with 95% intervals.".into(),
    }
}

fn render<DB: DrawingBackend>(kind: Kind, root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    root.fill(&WHITE).map_err(pe)?;
    match kind {
        Kind::Trajectories => trajectories(root, fd),
        Kind::SampleSeries => sample_series(root, fd),
        Kind::MeanCost => mean_cost(root, fd),
        Kind::StepCost => step_cost(root, fd),
        Kind::Separation => separation(root, fd),
        Kind::Ranges => ranges(root, fd),
        Kind::Transient => transient(root, fd),
    }
}

fn legend<
    'a,
    DB: DrawingBackend + 'a,
    X: plotters::coord::ranged1d::Ranged,
    Y: plotters::coord::ranged1d::Ranged,
>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    pos: SeriesLabelPosition,
) -> Result<()> {
    chart
        .configure_series_labels()
        .position(pos)
        .label_font((FONT, 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .draw()
        .map_err(pe)
}

fn builder<'a, 'b, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    caption: &str,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(area);
    b.caption(caption, (FONT, 20))
        .margin(12)
        .x_label_area_size(48)
        .y_label_area_size(72);
    b
}

fn mesh<DB: DrawingBackend, X, Y>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>,
    x_label: &str,
    y_label: &str,
) -> Result<()>
where
    X: plotters::coord::ranged1d::Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
{
    let fmt = |v: &f64| short(*v);
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .x_label_formatter(&fmt)
        .y_label_formatter(&fmt)
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 17))
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(BLACK.mix(0.04))
        .draw()
        .map_err(pe)
}

/// Tick labels without float noise.
fn short(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.0e}")
    } else if a >= 100.0 || (v - v.round()).abs() < 1e-9 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// `[lo, hi]` of finite values padded by 5% (at least `min_span`).
fn span(v: impl Iterator<Item = f64>, min_span: f64) -> (f64, f64) {
    crate::plot::padded_range(v, min_span)
}

/// Range of every position of `runs` (target and UAVs).
fn world_ranges(runs: &[&SampleRun]) -> ((f64, f64), (f64, f64)) {
    let coord = |k: usize| {
        runs.iter()
            .flat_map(move |r| {
                r.target
                    .iter()
                    .map(move |p| p[k])
                    .chain(r.uav.iter().flat_map(move |u| u.iter().map(move |p| p[k])))
            })
            .collect::<Vec<f64>>()
    };
    (span(coord(0).into_iter(), 50.0), span(coord(1).into_iter(), 50.0))
}

/// One run's world-frame paths on `area`, equal metres per pixel.
fn trajectory_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    r: &SampleRun,
    xr: (f64, f64),
    yr: (f64, f64),
) -> Result<()> {
    let title = format!("{} (run {})", r.strategy, r.run);
    let (px, py) = builder(area, &title)
        .build_cartesian_2d(0f64..1f64, 0f64..1f64)
        .map_err(pe)?
        .plotting_area()
        .dim_in_pixel();
    let (xr, yr) = crate::plot::equal_aspect(xr, yr, px, py);
    let mut chart = builder(area, &title)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(pe)?;
    mesh(&mut chart, "x [m] (east)", "y [m] (north)")?;
    let series: [(&str, &Vec<[f64; 4]>, RGBColor); 3] = [
        ("target", &r.target, BLACK),
        ("UAV 1", &r.uav[0], colour(0)),
        ("UAV 2", &r.uav[1], colour(3)),
    ];
    for (name, pts, col) in series {
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p[0], p[1])),
                col.stroke_width(2),
            ))
            .map_err(pe)?
            .label(format!("{name} (start o, end ▲)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(3)));
        if let (Some(a), Some(b)) = (pts.first(), pts.last()) {
            chart
                .draw_series([Circle::new((a[0], a[1]), 5, col.filled())])
                .map_err(pe)?;
            chart
                .draw_series([TriangleMarker::new((b[0], b[1]), 7, col.filled())])
                .map_err(pe)?;
        }
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

fn trajectories<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    let body = root
        .titled("Sample trajectories (world frame, first 3 minutes)", (FONT, 26))
        .map_err(pe)?;
    let runs: Vec<&SampleRun> = featured(fd).iter().filter_map(|&i| fd.samples.get(i)).collect();
    // One range for both panels: they share the target path.
    let (xr, yr) = world_ranges(&runs);
    let panels = body.split_evenly((1, runs.len().max(1)));
    for (area, r) in panels.iter().zip(&runs) {
        trajectory_panel(area, r, xr, yr)?;
    }
    Ok(())
}

/// Common axis limits of the time-series panels.
struct SeriesLimits {
    t_max: f64,
    rho_hi: f64,
    cost_hi: f64,
}

fn series_limits(runs: &[&SampleRun], ts: f64) -> SeriesLimits {
    SeriesLimits {
        t_max: runs
            .iter()
            .filter_map(|r| r.time.last().copied())
            .fold(ts, f64::max),
        rho_hi: runs
            .iter()
            .flat_map(|r| r.rho.iter().flat_map(|p| p.iter().copied()))
            .filter(|x| x.is_finite())
            .fold(10.0, f64::max)
            * 1.05,
        cost_hi: runs
            .iter()
            .flat_map(|r| r.cost.iter().copied())
            .filter(|c| c.is_finite())
            .fold(1.0, f64::max)
            * 1.05,
    }
}

/// Distances, separation and cost of one run on three areas.
fn series_panels<DB: DrawingBackend>(
    areas: [&DrawingArea<DB, Shift>; 3],
    r: &SampleRun,
    lim: &SeriesLimits,
) -> Result<()> {
    let name = &r.strategy;
    let t_max = lim.t_max;
    let mut ch = builder(areas[0], &format!("{name}: distances"))
        .build_cartesian_2d(0.0..t_max, 0.0..lim.rho_hi)
        .map_err(pe)?;
    mesh(&mut ch, "time [s]", "planar distance [m]")?;
    for (j, col) in [(0usize, colour(0)), (1, colour(3))] {
        ch.draw_series(LineSeries::new(
            r.time.iter().zip(&r.rho).map(|(t, p)| (*t, p[j])),
            col.stroke_width(2),
        ))
        .map_err(pe)?
        .label(format!("rho_{} (UAV {})", j + 1, j + 1))
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(3)));
    }
    legend(&mut ch, SeriesLabelPosition::UpperRight)?;

    let mut ch = builder(areas[1], &format!("{name}: separation angle"))
        .build_cartesian_2d(0.0..t_max, 0.0..180.0)
        .map_err(pe)?;
    mesh(&mut ch, "time [s]", "gamma [deg]")?;
    ch.draw_series(LineSeries::new([(0.0, 90.0), (t_max, 90.0)], BLACK.mix(0.4)))
        .map_err(pe)?
        .label("90 deg")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.4)));
    ch.draw_series(LineSeries::new(
        r.time.iter().zip(&r.gamma).map(|(t, g)| (*t, g.to_degrees())),
        colour(2).stroke_width(2),
    ))
    .map_err(pe)?
    .label("gamma")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour(2).stroke_width(3)));
    legend(&mut ch, SeriesLabelPosition::UpperRight)?;

    let mut ch = builder(areas[2], &format!("{name}: fused error"))
        .build_cartesian_2d(0.0..t_max, 0.0..lim.cost_hi)
        .map_err(pe)?;
    mesh(&mut ch, "time [s]", "trace(Pf) [m^2]")?;
    ch.draw_series(LineSeries::new(
        r.time.iter().zip(&r.cost).map(|(t, g)| (*t, *g)),
        colour(4).stroke_width(2),
    ))
    .map_err(pe)?
    .label("cost g")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour(4).stroke_width(3)));
    legend(&mut ch, SeriesLabelPosition::UpperRight)
}

fn sample_series<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    let body = root
        .titled("Sample run: distances, separation and cost", (FONT, 26))
        .map_err(pe)?;
    let runs: Vec<&SampleRun> = featured(fd).iter().filter_map(|&i| fd.samples.get(i)).collect();
    let cols = runs.len().max(1);
    let cells = body.split_evenly((3, cols));
    let lim = series_limits(&runs, fd.ts);
    for (c, r) in runs.iter().enumerate() {
        series_panels([&cells[c], &cells[cols + c], &cells[2 * cols + c]], r, &lim)?;
    }
    Ok(())
}

/// `tandem simulate --plot`: the run's paths (left) and time series (right).
pub fn draw_simulation(path: &Path, r: &SampleRun, ts: f64) -> Result<()> {
    ensure_font()?;
    let fmt = crate::plot::PlotFormat::from_path(path)?;
    let size = (1500, 900);
    let ctx = || format!("cannot draw plot {}", path.display());
    match fmt {
        crate::plot::PlotFormat::Png => {
            let tmp = output::temp_beside(path)?;
            {
                let root = BitMapBackend::new(tmp.path(), size).into_drawing_area();
                simulation(&root, r, ts).with_context(ctx)?;
                root.present().map_err(pe).with_context(ctx)?;
            }
            output::persist(tmp, path)
        }
        crate::plot::PlotFormat::Svg => {
            let mut text = String::new();
            {
                let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
                simulation(&root, r, ts).with_context(ctx)?;
                root.present().map_err(pe).with_context(ctx)?;
            }
            output::write_atomic(path, text.as_bytes())
        }
    }
}

fn simulation<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, r: &SampleRun, ts: f64) -> Result<()> {
    root.fill(&WHITE).map_err(pe)?;
    let body = root
        .titled(
            &format!(
                "Closed-loop run: {} ({:.0} s)",
                r.strategy,
                r.time.last().copied().unwrap_or(0.0)
            ),
            (FONT, 26),
        )
        .map_err(pe)?;
    let (l, right) = body.split_horizontally(body.dim_in_pixel().0 / 2);
    let (xr, yr) = world_ranges(&[r]);
    trajectory_panel(&l, r, xr, yr)?;
    let cells = right.split_evenly((3, 1));
    series_panels([&cells[0], &cells[1], &cells[2]], r, &series_limits(&[r], ts))
}

/// Step outline of bars `edges`/`values` from `floor`.
fn outline(edges: &[f64], values: &[f64], floor: f64) -> Vec<(f64, f64)> {
    let mut pts = Vec::with_capacity(2 * values.len() + 2);
    if let Some(&e0) = edges.first() {
        pts.push((e0, floor));
    }
    for (k, &v) in values.iter().enumerate() {
        pts.push((edges[k], v));
        pts.push((edges[k + 1], v));
    }
    if let Some(&e) = edges.get(values.len()) {
        pts.push((e, floor));
    }
    pts
}

fn hist_lines<DB: DrawingBackend, X, Y>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>,
    h: &Histogram1d,
    values: &dyn Fn(usize, u64) -> f64,
    floor: f64,
    label: &dyn Fn(usize) -> String,
) -> Result<()>
where
    X: plotters::coord::ranged1d::Ranged<ValueType = f64>,
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64>,
{
    for (i, counts) in h.counts.iter().enumerate() {
        let v: Vec<f64> = counts.iter().map(|&c| values(i, c)).collect();
        let col = colour(i);
        chart
            .draw_series(LineSeries::new(outline(&h.edges, &v, floor), col.stroke_width(2)))
            .map_err(pe)?
            .label(label(i))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(3)));
    }
    Ok(())
}

fn mean_cost<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    let h = &fd.mean_cost;
    let (lo, hi) = (h.edges[0], *h.edges.last().unwrap_or(&1.0));
    let top = h.counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
    let mut chart = builder(root, "Time-averaged cost per run")
        .build_cartesian_2d((lo..hi).log_scale(), 0.0..top)
        .map_err(pe)?;
    mesh(
        &mut chart,
        "time-averaged trace(Pf) [m^2] (log scale)",
        "runs per bin",
    )?;
    let label = |i: usize| {
        let n: u64 = h.counts[i].iter().sum();
        format!("{} ({n} runs)", fd.strategies[i])
    };
    hist_lines(&mut chart, h, &|_, c| c as f64, 0.0, &label)?;
    legend(&mut chart, SeriesLabelPosition::UpperRight)
}

fn step_cost<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    let h = &fd.step_cost;
    let (lo, hi) = (h.edges[0], *h.edges.last().unwrap_or(&1.0));
    let top = h.counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64 * 2.0;
    // Empty bins sit on the floor of the log axis.
    let floor = 0.5;
    let mut chart = builder(root, "Per-step cost (log counts)")
        .build_cartesian_2d((lo..hi).log_scale(), (floor..top).log_scale())
        .map_err(pe)?;
    mesh(
        &mut chart,
        "trace(Pf) [m^2] (log scale)",
        "steps per bin (log scale)",
    )?;
    let label = |i: usize| fd.strategies[i].clone();
    hist_lines(&mut chart, h, &|_, c| (c as f64).max(floor), floor, &label)?;
    if fd.cost_threshold > lo && fd.cost_threshold < hi {
        let t = fd.cost_threshold;
        chart
            .draw_series(LineSeries::new([(t, floor), (t, top)], BLACK.mix(0.5)))
            .map_err(pe)?
            .label(format!("threshold {t} m^2"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.5)));
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight)
}

fn separation<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    let h = &fd.separation;
    let totals: Vec<f64> = h
        .counts
        .iter()
        .map(|c| c.iter().sum::<u64>().max(1) as f64)
        .collect();
    let width = h.edges.get(1).copied().unwrap_or(5.0) - h.edges[0];
    // Density per degree, so the curve does not depend on the bin width.
    let dens = |i: usize, c: u64| c as f64 / totals[i] / width;
    let top = h
        .counts
        .iter()
        .enumerate()
        .flat_map(|(i, c)| c.iter().map(move |&x| dens(i, x)))
        .fold(1e-6, f64::max)
        * 1.1;
    let mut chart = builder(root, "Separation angle")
        .build_cartesian_2d(0.0..180.0, 0.0..top)
        .map_err(pe)?;
    mesh(&mut chart, "gamma [deg]", "fraction of steps per deg")?;
    chart
        .draw_series(LineSeries::new([(90.0, 0.0), (90.0, top)], BLACK.mix(0.3)))
        .map_err(pe)?;
    let label = |i: usize| fd.strategies[i].clone();
    hist_lines(&mut chart, h, &dens, 0.0, &label)?;
    legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

/// A perceptual-ish sequential colour map (viridis anchors), `t` in [0, 1].
fn heat(t: f64) -> RGBColor {
    const A: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let x = t.clamp(0.0, 1.0) * (A.len() - 1) as f64;
    let k = (x.floor() as usize).min(A.len() - 2);
    let f = x - k as f64;
    let m = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
    RGBColor(
        m(A[k].0, A[k + 1].0),
        m(A[k].1, A[k + 1].1),
        m(A[k].2, A[k + 1].2),
    )
}

fn ranges<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    let body = root
        .titled(
            "Joint density of (rho_1, rho_2); colour: log10 of the count, per panel",
            (FONT, 24),
        )
        .map_err(pe)?;
    let n = fd.ranges.len().max(1);
    let cols = if n == 1 { 1 } else { 2 };
    let rows = n.div_ceil(cols);
    let panels = body.split_evenly((rows, cols));
    for (area, r) in panels.iter().zip(&fd.ranges) {
        let h = &r.hist;
        let w = h.max / h.bins as f64;
        let total = h.total();
        let max = h.counts.iter().copied().max().unwrap_or(0).max(1) as f64;
        let title = format!(
            "{} ({:.1}% outside {:.0} m)",
            r.strategy,
            100.0 * h.outside as f64 / total.max(1) as f64,
            h.max
        );
        let mut chart = builder(area, &title)
            .build_cartesian_2d(0.0..h.max, 0.0..h.max)
            .map_err(pe)?;
        mesh(&mut chart, "rho_1 [m]", "rho_2 [m]")?;
        let lmax = (1.0 + max).log10();
        chart
            .draw_series(
                h.counts
                    .iter()
                    .enumerate()
                    .filter(|(_, &c)| c > 0)
                    .map(|(k, &c)| {
                        let (i, j) = (k / h.bins, k % h.bins);
                        let t = (1.0 + c as f64).log10() / lmax;
                        Rectangle::new(
                            [
                                (i as f64 * w, j as f64 * w),
                                ((i + 1) as f64 * w, (j + 1) as f64 * w),
                            ],
                            heat(t).filled(),
                        )
                    }),
            )
            .map_err(pe)?;
    }
    Ok(())
}

fn transient<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fd: &FigureData) -> Result<()> {
    let body = root
        .titled("Transient from z0 (95% intervals shaded)", (FONT, 26))
        .map_err(pe)?;
    let (l, r) = body.split_horizontally(body.dim_in_pixel().0 / 2);
    type Pick = fn(&tandem::eval::TransientStats) -> (&Vec<f64>, &Vec<f64>, &Vec<f64>);
    let panels: [(&DrawingArea<DB, Shift>, &str, Pick); 2] = [
        (&l, "mean cost", |t| (&t.mean, &t.mean_lo, &t.mean_hi)),
        (&r, "98th percentile of the cost", |t| {
            (&t.p98, &t.p98_lo, &t.p98_hi)
        }),
    ];
    let t_max = fd
        .transient
        .iter()
        .filter_map(|t| t.time.last().copied())
        .fold(fd.ts, f64::max);
    for (area, title, pick) in panels {
        let hi = fd
            .transient
            .iter()
            .flat_map(|t| pick(t).2.iter().copied())
            .filter(|x| x.is_finite())
            .fold(1.0, f64::max)
            * 1.05;
        let mut chart = builder(area, title)
            .build_cartesian_2d(0.0..t_max, 0.0..hi)
            .map_err(pe)?;
        mesh(&mut chart, "time since z0 [s]", "trace(Pf) [m^2]")?;
        for (i, t) in fd.transient.iter().enumerate() {
            let (mid, lo, up) = pick(t);
            let col = colour(i);
            let band: Vec<(f64, f64)> = t
                .time
                .iter()
                .zip(up)
                .map(|(a, b)| (*a, *b))
                .chain(t.time.iter().zip(lo).rev().map(|(a, b)| (*a, *b)))
                .collect();
            chart
                .draw_series([Polygon::new(band, col.mix(0.2).filled())])
                .map_err(pe)?;
            chart
                .draw_series(LineSeries::new(
                    t.time.iter().zip(mid).map(|(a, b)| (*a, *b)),
                    col.stroke_width(2),
                ))
                .map_err(pe)?
                .label(format!("{} ({} runs)", t.strategy, t.runs))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(3)));
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outline_closes_at_the_floor() {
        let p = outline(&[0.0, 1.0, 2.0], &[3.0, 4.0], 0.0);
        assert_eq!(
            p,
            vec![
                (0.0, 0.0),
                (0.0, 3.0),
                (1.0, 3.0),
                (1.0, 4.0),
                (2.0, 4.0),
                (2.0, 0.0)
            ]
        );
    }

    #[test]
    fn short_labels() {
        assert_eq!(short(100.0), "100");
        assert_eq!(short(2.5), "2.5");
        assert_eq!(short(0.0), "0");
        assert_eq!(short(1e6), "1e6");
    }

    #[test]
    fn heat_map_ends() {
        assert_eq!(heat(0.0), RGBColor(68, 1, 84));
        assert_eq!(heat(1.0), RGBColor(253, 231, 37));
    }
}
