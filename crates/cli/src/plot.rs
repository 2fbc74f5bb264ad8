//! Figures with `plotters`, each as PNG and SVG: the chapter's Figs. 8.5-8.8 for one run
//! (measurement points, the ideal response and ours per axis; the estimate error against
//! the measurement noise) and bar charts of a comparison.

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use tern_sim::compare::{CellSummary, Matrix};
use tern_sim::RunRecord;

const AXES: [&str; 3] = ["roll φ", "pitch θ", "yaw ψ"];
type Fallible = Result<(), String>;

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("drawing failed: {e:?}")
}

/// A figure that can be drawn on any backend.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Fallible;
}

/// Draws `fig` into `DIR/NAME.png` and `DIR/NAME.svg`; returns both paths.
fn both(
    dir: &Path,
    name: &str,
    size: (u32, u32),
    fig: &impl Figure,
) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let png = dir.join(format!("{name}.png"));
    let svg = dir.join(format!("{name}.svg"));
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        fig.draw(&root)?;
        root.present().map_err(err)?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        fig.draw(&root)?;
        root.present().map_err(err)?;
    }
    Ok(vec![png, svg])
}

fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

/// One run's data for the figures (the first seed's record and the ideal one).
struct Series {
    t: Vec<f64>,
    meas: Vec<[f64; 3]>,
    truth: Vec<[f64; 3]>,
    /// `None` on the samples the observer waited on (its start).
    estimate: Vec<Option<[f64; 3]>>,
    /// The ideal run's samples: time, s, and attitude.
    ideal: Vec<(f64, [f64; 3])>,
}

impl Series {
    fn new(rec: &RunRecord, ideal: &RunRecord) -> Self {
        Self {
            t: rec.samples.iter().map(|s| s.t_s).collect(),
            meas: rec
                .samples
                .iter()
                .map(|s| s.measurement.euler_rad)
                .collect(),
            truth: rec.samples.iter().map(|s| s.truth.euler_rad).collect(),
            estimate: rec
                .samples
                .iter()
                .map(|s| s.estimate.map(|e| e.euler_rad))
                .collect(),
            ideal: ideal
                .samples
                .iter()
                .map(|s| (s.t_s, s.truth.euler_rad))
                .collect(),
        }
    }
}

/// One axis's panel: time on x (s), radians on y, with its mesh drawn.
fn time_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    caption: &str,
    t_max: f64,
    (lo, hi): (f64, f64),
) -> Result<ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>, String> {
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(40)
        .y_label_area_size(52)
        .build_cartesian_2d(0f64..t_max, lo..hi)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc("rad")
        .draw()
        .map_err(err)?;
    Ok(chart)
}

/// The series' legend, boxed, at `pos`.
fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    pos: SeriesLabelPosition,
) -> Fallible {
    chart
        .configure_series_labels()
        .position(pos)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err)
}

fn response_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    s: &Series,
    axis: usize,
    title: &str,
) -> Fallible {
    let t_max = s.t.last().copied().unwrap_or(1.0).max(1e-3);
    let (lo, hi) = span(
        s.meas
            .iter()
            .chain(s.ideal.iter().map(|(_, x)| x))
            .chain(&s.truth)
            .map(|v| v[axis]),
    );
    let mut chart = time_chart(area, &format!("{title}: {}", AXES[axis]), t_max, (lo, hi))?;
    let pts = s.t.iter().zip(&s.meas).map(|(t, m)| (*t, m[axis]));
    chart
        .draw_series(pts.map(|p| Circle::new(p, 2, RGBColor(160, 160, 160).filled())))
        .map_err(err)?
        .label("measurement")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, RGBColor(160, 160, 160).filled()));
    let line = |v: &Vec<[f64; 3]>| -> Vec<(f64, f64)> {
        s.t.iter().zip(v).map(|(t, x)| (*t, x[axis])).collect()
    };
    let ideal: Vec<(f64, f64)> = s.ideal.iter().map(|(t, x)| (*t, x[axis])).collect();
    let estimate: Vec<(f64, f64)> =
        s.t.iter()
            .zip(&s.estimate)
            .filter_map(|(t, e)| e.map(|e| (*t, e[axis])))
            .collect();
    for (name, data, color) in [
        ("ideal response", ideal, RGBColor(0, 0, 0)),
        (
            "Tern (true attitude)",
            line(&s.truth),
            RGBColor(214, 39, 40),
        ),
        ("Tern estimate", estimate, RGBColor(31, 119, 180)),
    ] {
        chart
            .draw_series(LineSeries::new(data, color.stroke_width(2)))
            .map_err(err)?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    legend(&mut chart, SeriesLabelPosition::LowerRight)
}

fn error_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    s: &Series,
    axis: usize,
    title: &str,
) -> Fallible {
    let t_max = s.t.last().copied().unwrap_or(1.0).max(1e-3);
    let noise: Vec<(f64, f64)> =
        s.t.iter()
            .zip(s.meas.iter().zip(&s.truth))
            .map(|(t, (m, x))| (*t, tern_model::wrap_pi(m[axis] - x[axis])))
            .collect();
    let est: Vec<(f64, f64)> =
        s.t.iter()
            .zip(s.estimate.iter().zip(&s.truth))
            .filter_map(|(t, (e, x))| e.map(|e| (*t, tern_model::wrap_pi(e[axis] - x[axis]))))
            .collect();
    let (lo, hi) = span(noise.iter().chain(&est).map(|p| p.1));
    let mut chart = time_chart(area, &format!("{title}: {}", AXES[axis]), t_max, (lo, hi))?;
    chart
        .draw_series(
            noise
                .iter()
                .map(|p| Circle::new(*p, 2, RGBColor(160, 160, 160).filled())),
        )
        .map_err(err)?
        .label("measurement noise (measurement − truth)")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, RGBColor(160, 160, 160).filled()));
    let blue = RGBColor(31, 119, 180);
    chart
        .draw_series(LineSeries::new(est, blue.stroke_width(2)))
        .map_err(err)?
        .label("estimate error (estimate − truth)")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], blue.stroke_width(2)));
    legend(&mut chart, SeriesLabelPosition::UpperRight)
}

/// Figs. 8.5/8.7: per axis, the measurements, the ideal response, ours and the estimate.
struct Response<'a>(&'a Series, &'a str);
/// Figs. 8.6/8.8: per axis, the estimate error against the measurement noise.
struct Errors<'a>(&'a Series, &'a str);

impl Figure for Response<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Fallible {
        for (axis, area) in root.split_evenly((3, 1)).iter().enumerate() {
            response_panel(area, self.0, axis, self.1)?;
        }
        Ok(())
    }
}

impl Figure for Errors<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Fallible {
        for (axis, area) in root.split_evenly((3, 1)).iter().enumerate() {
            error_panel(area, self.0, axis, self.1)?;
        }
        Ok(())
    }
}

/// Figs. 8.5/8.7 (`NAME-response`) and 8.6/8.8 (`NAME-error`) of one run into `dir`.
pub fn run_figures(
    dir: &Path,
    name: &str,
    rec: &RunRecord,
    ideal: &RunRecord,
) -> Result<Vec<PathBuf>, String> {
    let s = Series::new(rec, ideal);
    let mut out = both(
        dir,
        &format!("{name}-response"),
        (1100, 1000),
        &Response(&s, name),
    )?;
    out.extend(both(
        dir,
        &format!("{name}-error"),
        (1100, 1000),
        &Errors(&s, name),
    )?);
    Ok(out)
}

/// Horizontal bars with 95 % whiskers, one per cell, the first on top; `colors[i]`
/// picks bar i's palette entry (one per estimator × controller, so a method keeps its
/// color across scenarios and noise families).
struct Bars<'a> {
    title: &'a str,
    labels: &'a [String],
    values: &'a [(f64, f64)],
    colors: &'a [usize],
}

impl Figure for Bars<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Fallible {
        bars(root, self)
    }
}

fn bars<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, fig: &Bars) -> Fallible {
    let (title, labels, values) = (fig.title, fig.labels, fig.values);
    let n = values.len().max(1);
    // Row i is drawn at y = n − 1 − i, so the table's order reads top to bottom.
    let row_y = |i: usize| (n - 1 - i) as f64;
    let x_max = values
        .iter()
        .map(|(m, h)| m + h)
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-6)
        * 1.1;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(330)
        .build_cartesian_2d(0f64..x_max, -0.5f64..(n as f64 - 0.5))
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(n)
        .y_label_formatter(&|y| {
            let r = y.round();
            if (y - r).abs() < 1e-6 && r >= 0.0 && (r as usize) < n {
                labels.get(n - 1 - r as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .x_desc("RMS error over the three axes [mrad], mean and 95 % interval")
        .draw()
        .map_err(err)?;
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
    ];
    chart
        .draw_series(values.iter().enumerate().map(|(i, (m, _))| {
            let y = row_y(i);
            let c = palette[fig.colors.get(i).copied().unwrap_or(0) % palette.len()];
            Rectangle::new([(0.0, y - 0.35), (*m, y + 0.35)], c.filled())
        }))
        .map_err(err)?;
    chart
        .draw_series(values.iter().enumerate().map(|(i, (m, h))| {
            let y = row_y(i);
            PathElement::new(vec![(m - h, y), (m + h, y)], BLACK.stroke_width(2))
        }))
        .map_err(err)?;
    Ok(())
}

/// Bar charts of a comparison (`compare-estimate`, `compare-tracking`) into `dir`.
pub fn comparison(
    dir: &Path,
    matrix: &Matrix,
    rows: &[CellSummary],
) -> Result<Vec<PathBuf>, String> {
    let labels: Vec<String> = rows
        .iter()
        .map(|r| {
            let mut parts = Vec::new();
            if matrix.scenarios.len() > 1 {
                parts.push(r.cell.scenario.clone());
            }
            if matrix.noise.len() > 1 {
                parts.push(format!("{:?}", r.cell.noise).to_lowercase());
            }
            parts.push(tern_sim::compare::estimator_label(r));
            if matrix.controllers.len() > 1 {
                parts.push(r.cell.controller.as_str().to_string());
            }
            parts.join(" / ")
        })
        .collect();
    let mrad = |i: &tern_sim::compare::Interval| (i.mean * 1e3, i.half_width * 1e3);
    let est: Vec<(f64, f64)> = rows.iter().map(|r| mrad(&r.estimate_rms_rad)).collect();
    let trk: Vec<(f64, f64)> = rows.iter().map(|r| mrad(&r.tracking_rms_rad)).collect();
    let h = (160 + 34 * rows.len()) as u32;
    let colors: Vec<usize> = rows
        .iter()
        .map(|r| {
            let e = matrix
                .estimators
                .iter()
                .position(|k| *k == r.cell.estimator);
            let c = matrix
                .controllers
                .iter()
                .position(|k| *k == r.cell.controller);
            e.unwrap_or(0) * matrix.controllers.len() + c.unwrap_or(0)
        })
        .collect();
    let est_fig = Bars {
        title: "Estimate error (estimate − truth)",
        labels: &labels,
        values: &est,
        colors: &colors,
    };
    let trk_fig = Bars {
        title: "Tracking error (truth − ideal response)",
        labels: &labels,
        values: &trk,
        colors: &colors,
    };
    let mut out = both(dir, "compare-estimate", (1100, h), &est_fig)?;
    out.extend(both(dir, "compare-tracking", (1100, h), &trk_fig)?);
    Ok(out)
}
