//! Charts as PNG files, drawn with the `plotters` crate; text uses the embedded DejaVu Sans
//! font.
//!
//! - [`plot_run`]: the training curves of one run from its `metrics.jsonl` (one JSON object per
//!   iteration, see `docs/METRICS.md`), env steps on the x axis: formation error (mean, second
//!   half, final; E/G), episode return and its form/navi/avoid components, curriculum level,
//!   collision-free and arrival rates, and the PPO losses (policy loss, value loss, entropy).
//!   Iterations in which no episode finished carry `null` episode metrics; those points are
//!   skipped.
//! - [`plot_comparison`]: controllers side by side (`relform eval --plot`, the paper's Fig. 4):
//!   mean E/G and navigation reward against the episode step.
//! - [`plot_groups`]: several groups of runs (the training seeds of each setting) against env
//!   steps, each group's mean and range (`relform plot --group`, the paper's Fig. 5b).
//! - [`plot_adaptation`]: mean E/G against the step through disconnections (`relform eval
//!   --scenario adaptation --plot`, the paper's Fig. 5a), the events and the threshold marked.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow, bail};
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

use crate::run::metrics::json_lines;

const FONT: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");
const SIZE: (u32, u32) = (1000, 600);
const COLORS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

/// The fields of one metrics line that the charts use. Losses are optional too, because
/// `serde_json` writes a non-finite `f64` as `null`.
#[derive(serde::Deserialize)]
struct Point {
    env_steps: u64,
    level: usize,
    formation_error_mean: Option<f64>,
    formation_error_second_half: Option<f64>,
    formation_error_final: Option<f64>,
    episode_return: Option<f64>,
    return_form: Option<f64>,
    return_navi: Option<f64>,
    return_avoid: Option<f64>,
    collision_free_rate: Option<f64>,
    arrival_rate: Option<f64>,
    policy_loss: Option<f64>,
    value_loss: Option<f64>,
    entropy: Option<f64>,
}

/// How a chart picks its y range.
#[derive(Clone, Copy)]
enum YRange {
    /// Exactly this range.
    Fixed(f64, f64),
    /// Whole numbers from 0 to the given top (curriculum levels).
    Levels(u32),
    /// From 0 to 5 % above the data's maximum, but at least up to the given value.
    FromZero(f64),
    /// The data's range plus 5 % on each side.
    Data,
}

struct Chart {
    caption: &'static str,
    x_label: &'static str,
    y_label: &'static str,
    y_range: YRange,
    legend: SeriesLabelPosition,
    series: Vec<(String, Vec<(f64, f64)>)>,
    /// Per series, in its order, the `(x, low, high)` range shaded under its line; empty for
    /// none.
    bands: Vec<Vec<(f64, f64, f64)>>,
}

/// Reads `metrics_path` and writes `formation_error.png`, `rewards.png`, `curriculum.png`,
/// `rates.png` and `losses.png` into `out_dir` (created if missing); returns their paths in
/// that order.
pub fn plot_run(metrics_path: &Path, out_dir: &Path) -> Result<Vec<PathBuf>> {
    let points = read_points(metrics_path)?;
    if points.is_empty() {
        bail!("{}: the run has no metrics yet", metrics_path.display());
    }
    register_embedded_font()?;
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create plot directory {}", out_dir.display()))?;
    let steps: Vec<f64> = points.iter().map(|p| p.env_steps as f64).collect();
    let x_range = padded(
        steps.iter().copied().fold(f64::INFINITY, f64::min),
        steps.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    let series = |label: &str, field: fn(&Point) -> Option<f64>| {
        let values = points.iter().map(|p| field(p).filter(|v| v.is_finite()));
        let points = steps
            .iter()
            .zip(values)
            .filter_map(|(&x, y)| Some((x, y?)))
            .collect();
        (label.to_string(), points)
    };
    let level_steps = points.iter().enumerate().flat_map(|(i, p)| {
        let level = p.level as f64;
        let previous = i.checked_sub(1).map(|j| (steps[i], points[j].level as f64));
        previous.into_iter().chain([(steps[i], level)])
    });
    let charts = [
        (
            "formation_error.png",
            Chart {
                caption: "Normalized formation error",
                x_label: "env steps",
                y_label: "E/G",
                y_range: YRange::FromZero(0.05),
                legend: SeriesLabelPosition::UpperRight,
                bands: Vec::new(),
                series: vec![
                    series("mean", |p| p.formation_error_mean),
                    series("second half", |p| p.formation_error_second_half),
                    series("final", |p| p.formation_error_final),
                ],
            },
        ),
        (
            "rewards.png",
            Chart {
                caption: "Episode return",
                x_label: "env steps",
                y_label: "return",
                y_range: YRange::Data,
                legend: SeriesLabelPosition::LowerRight,
                bands: Vec::new(),
                series: vec![
                    series("total", |p| p.episode_return),
                    series("formation", |p| p.return_form),
                    series("navigation", |p| p.return_navi),
                    series("avoidance", |p| p.return_avoid),
                ],
            },
        ),
        (
            "curriculum.png",
            Chart {
                caption: "Curriculum level",
                x_label: "env steps",
                y_label: "level",
                y_range: YRange::Levels(4),
                legend: SeriesLabelPosition::LowerRight,
                bands: Vec::new(),
                series: vec![("level".into(), level_steps.collect())],
            },
        ),
        (
            "rates.png",
            Chart {
                caption: "Episode outcomes",
                x_label: "env steps",
                y_label: "fraction of episodes",
                y_range: YRange::Fixed(0.0, 1.0),
                legend: SeriesLabelPosition::LowerRight,
                bands: Vec::new(),
                series: vec![
                    series("collision-free", |p| p.collision_free_rate),
                    series("arrived", |p| p.arrival_rate),
                ],
            },
        ),
        (
            "losses.png",
            Chart {
                caption: "PPO losses",
                x_label: "env steps",
                y_label: "loss",
                y_range: YRange::Data,
                legend: SeriesLabelPosition::UpperRight,
                bands: Vec::new(),
                series: vec![
                    series("policy loss", |p| p.policy_loss),
                    series("value loss", |p| p.value_loss),
                    series("entropy", |p| p.entropy),
                ],
            },
        ),
    ];
    charts
        .iter()
        .map(|(file, chart)| {
            let path = out_dir.join(file);
            {
                let root = BitMapBackend::new(&path, SIZE).into_drawing_area();
                draw(&root, chart, x_range, &Marks::default())
                    .and_then(|()| {
                        root.present()
                            .map_err(|e| anyhow!("cannot write the PNG: {e}"))
                    })
                    .with_context(|| format!("cannot draw {}", path.display()))?;
            }
            Ok(path)
        })
        .collect()
}

/// Runs drawn as one curve by [`plot_groups`]: the training seeds of one setting.
#[derive(Debug, Clone)]
pub struct RunGroup {
    pub name: String,
    pub run_dirs: Vec<PathBuf>,
}

/// How many bins [`plot_groups`] divides the env-step axis into.
const GROUP_BINS: u64 = 100;

/// The share of the env-step axis [`plot_groups`] leaves out of its y ranges: the first bins'
/// returns (−400 from a random policy) and errors would squash the rest of the curves, which
/// leave the chart there instead ([`clip_polyline`], [`clip_polygon`]).
const GROUP_WARMUP: f64 = 0.1;

/// `chart`'s y range over its bands from `x_from` on, for the ranges that follow the data;
/// others as they are.
fn late_range(chart: &Chart, x_from: f64) -> YRange {
    let (low, high) = chart
        .bands
        .iter()
        .flatten()
        .filter(|&&(x, _, _)| x >= x_from)
        .fold(
            (f64::INFINITY, f64::NEG_INFINITY),
            |(lo, hi), &(_, low, high)| (lo.min(low), hi.max(high)),
        );
    match chart.y_range {
        _ if low > high => chart.y_range,
        YRange::FromZero(at_least) => YRange::Fixed(0.0, (high * 1.05).max(at_least)),
        YRange::Data => {
            let (low, high) = with_margin(low, high);
            YRange::Fixed(low, high)
        }
        fixed => fixed,
    }
}

/// One bin of a group's curve: the bin's centre, and the mean, lowest and highest of its runs'
/// bin averages.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Band {
    x: f64,
    mean: f64,
    low: f64,
    high: f64,
}

/// One metric over a group of runs, each run's `(env steps, value)` points: every run's values
/// averaged within bins of `width` env steps, then, per bin, the mean and the range over the
/// runs with a value in it. Bins no run has a value in are left out.
fn group_curve(runs: &[Vec<(f64, f64)>], width: f64) -> Vec<Band> {
    let bin_of = |x: f64| (x / width).floor() as usize;
    let bins = runs
        .iter()
        .flatten()
        .map(|&(x, _)| bin_of(x) + 1)
        .max()
        .unwrap_or(0);
    let run_means: Vec<Vec<Option<f64>>> = runs
        .iter()
        .map(|points| {
            let mut sums = vec![(0.0, 0usize); bins];
            for &(x, y) in points {
                let (sum, count) = &mut sums[bin_of(x)];
                *sum += y;
                *count += 1;
            }
            sums.into_iter()
                .map(|(sum, count)| (count > 0).then(|| sum / count as f64))
                .collect()
        })
        .collect();
    (0..bins)
        .filter_map(|bin| {
            let values: Vec<f64> = run_means.iter().filter_map(|means| means[bin]).collect();
            (!values.is_empty()).then(|| Band {
                x: (bin as f64 + 0.5) * width,
                mean: values.iter().sum::<f64>() / values.len() as f64,
                low: values.iter().copied().fold(f64::INFINITY, f64::min),
                high: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            })
        })
        .collect()
}

/// Writes one PNG of four charts — episode return, collision-free rate, second-half E/G and
/// curriculum level against env steps — with one line per group: the mean over its runs of
/// each run's averages in 100 bins of env steps, its runs' range shaded (`relform plot
/// --group`, the paper's Fig. 5b when the groups are the curriculum and level 4 directly).
pub fn plot_groups(groups: &[RunGroup], path: &Path) -> Result<()> {
    prepare_figure(groups.len(), "a group plot", path)?;
    let mut runs = Vec::with_capacity(groups.len());
    for group in groups {
        if group.run_dirs.is_empty() {
            bail!("group {:?} names no run directory", group.name);
        }
        let points = group
            .run_dirs
            .iter()
            .map(|dir| {
                let points = read_points(&dir.join("metrics.jsonl"))?;
                if points.is_empty() {
                    bail!("{}: the run has no metrics yet", dir.display());
                }
                Ok(points)
            })
            .collect::<Result<Vec<_>>>()?;
        runs.push(points);
    }
    let last_step = runs
        .iter()
        .flatten()
        .flatten()
        .map(|p| p.env_steps)
        .max()
        .unwrap_or(0);
    let width = (last_step / GROUP_BINS).max(1) as f64;
    let chart = |caption, y_label, y_range, legend, field: fn(&Point) -> Option<f64>| {
        let curves: Vec<Vec<Band>> = runs
            .iter()
            .map(|group_runs| {
                let values: Vec<Vec<(f64, f64)>> = group_runs
                    .iter()
                    .map(|points| {
                        points
                            .iter()
                            .filter_map(|p| {
                                Some((p.env_steps as f64, field(p).filter(|v| v.is_finite())?))
                            })
                            .collect()
                    })
                    .collect();
                group_curve(&values, width)
            })
            .collect();
        let chart = Chart {
            caption,
            x_label: "env steps",
            y_label,
            y_range,
            legend,
            series: groups
                .iter()
                .zip(&curves)
                .map(|(group, curve)| {
                    let label = match group.run_dirs.len() {
                        1 => format!("{} (1 run)", group.name),
                        runs => format!("{} ({runs} runs)", group.name),
                    };
                    (label, curve.iter().map(|b| (b.x, b.mean)).collect())
                })
                .collect(),
            bands: curves
                .iter()
                .map(|curve| curve.iter().map(|b| (b.x, b.low, b.high)).collect())
                .collect(),
        };
        Chart {
            y_range: late_range(&chart, GROUP_WARMUP * last_step as f64),
            ..chart
        }
    };
    let charts = [
        chart(
            "Episode return",
            "return",
            YRange::Data,
            SeriesLabelPosition::LowerRight,
            |p| p.episode_return,
        ),
        chart(
            "Collision-free episodes",
            "fraction of episodes",
            YRange::Fixed(0.0, 1.0),
            SeriesLabelPosition::LowerRight,
            |p| p.collision_free_rate,
        ),
        chart(
            "Normalized formation error, second half",
            "E/G",
            YRange::FromZero(0.05),
            SeriesLabelPosition::UpperRight,
            |p| p.formation_error_second_half,
        ),
        chart(
            "Curriculum level",
            "level",
            YRange::Levels(4),
            SeriesLabelPosition::LowerRight,
            |p| Some(p.level as f64),
        ),
    ];
    let x_range = padded(0.0, last_step as f64);
    let root = BitMapBackend::new(path, (2 * SIZE.0, 2 * SIZE.1)).into_drawing_area();
    for (area, chart) in root.split_evenly((2, 2)).iter().zip(&charts) {
        draw(area, chart, x_range, &Marks::default())
            .with_context(|| format!("cannot draw {}", path.display()))?;
    }
    root.present()
        .map_err(|e| anyhow!("cannot write the PNG {}: {e}", path.display()))
}

/// One controller's curves for [`plot_comparison`]: the mean over episodes at each step.
pub struct ComparisonCurves {
    pub name: String,
    pub formation_error: Vec<f64>,
    /// Navigation reward, m/s.
    pub progress: Vec<f64>,
}

/// Writes one PNG with two charts side by side: E/G and navigation reward against the episode
/// step, one line per controller.
pub fn plot_comparison(curves: &[ComparisonCurves], path: &Path) -> Result<()> {
    prepare_figure(curves.len(), "a comparison plot", path)?;
    let indexed = |values: &[f64]| -> Vec<(f64, f64)> {
        values
            .iter()
            .enumerate()
            .map(|(t, &y)| (t as f64, y))
            .collect()
    };
    let longest = curves
        .iter()
        .map(|c| c.formation_error.len())
        .max()
        .unwrap_or(1);
    let x_range = padded(0.0, longest.saturating_sub(1) as f64);
    let charts = [
        Chart {
            caption: "Normalized formation error",
            x_label: "step",
            y_label: "E/G",
            y_range: YRange::FromZero(0.05),
            legend: SeriesLabelPosition::UpperRight,
            bands: Vec::new(),
            series: curves
                .iter()
                .map(|c| (c.name.clone(), indexed(&c.formation_error)))
                .collect(),
        },
        Chart {
            caption: "Navigation reward",
            x_label: "step",
            y_label: "progress toward the destination (m/s)",
            y_range: YRange::Data,
            legend: SeriesLabelPosition::LowerRight,
            bands: Vec::new(),
            series: curves
                .iter()
                .map(|c| (c.name.clone(), indexed(&c.progress)))
                .collect(),
        },
    ];
    let root = BitMapBackend::new(path, (2 * SIZE.0, SIZE.1)).into_drawing_area();
    for (area, chart) in root.split_evenly((1, 2)).iter().zip(&charts) {
        draw(area, chart, x_range, &Marks::default())
            .with_context(|| format!("cannot draw {}", path.display()))?;
    }
    root.present()
        .map_err(|e| anyhow!("cannot write the PNG {}: {e}", path.display()))
}

/// Writes one PNG: E/G against the episode step, one line per controller, a dashed vertical
/// line at every disconnection step in `events` and a horizontal one at `threshold`.
pub fn plot_adaptation(
    curves: &[ComparisonCurves],
    events: &[f64],
    threshold: f64,
    path: &Path,
) -> Result<()> {
    prepare_figure(curves.len(), "an adaptation plot", path)?;
    let longest = curves
        .iter()
        .map(|c| c.formation_error.len())
        .max()
        .unwrap_or(1);
    let chart = Chart {
        caption: "Formation adaptation: E/G through disconnections",
        x_label: "step",
        y_label: "E/G (mean over episodes)",
        y_range: YRange::FromZero(2.0 * threshold),
        legend: SeriesLabelPosition::UpperRight,
        bands: Vec::new(),
        series: curves
            .iter()
            .map(|c| {
                let points = c.formation_error.iter().enumerate();
                (
                    c.name.clone(),
                    points.map(|(t, &y)| (t as f64, y)).collect(),
                )
            })
            .collect(),
    };
    let marks = Marks {
        vertical: events.to_vec(),
        horizontal: Some(threshold),
    };
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    draw(
        &root,
        &chart,
        padded(0.0, longest.saturating_sub(1) as f64),
        &marks,
    )
    .with_context(|| format!("cannot draw {}", path.display()))?;
    root.present()
        .map_err(|e| anyhow!("cannot write the PNG {}: {e}", path.display()))
}

/// Checks that `what` can tell `controllers` apart by colour, loads the font and creates
/// `path`'s directory.
fn prepare_figure(controllers: usize, what: &str, path: &Path) -> Result<()> {
    if controllers > COLORS.len() {
        bail!(
            "{what} tells {} controllers apart, not {controllers}",
            COLORS.len()
        );
    }
    register_embedded_font()?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create plot directory {}", dir.display()))?;
    }
    Ok(())
}

/// Dashed reference lines drawn over a chart's series.
#[derive(Default)]
struct Marks {
    /// x positions of vertical lines.
    vertical: Vec<f64>,
    /// y position of a horizontal line.
    horizontal: Option<f64>,
}

fn read_points(path: &Path) -> Result<Vec<Point>> {
    json_lines(path).with_context(|| format!("cannot read metrics file {}", path.display()))
}

/// Registers the embedded font as "sans-serif", the family plotters uses by default.
fn register_embedded_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok =
        *REGISTERED.get_or_init(|| register_font("sans-serif", FontStyle::Normal, FONT).is_ok());
    if !ok {
        bail!("the embedded DejaVu Sans font could not be loaded");
    }
    Ok(())
}

/// `(low, high)` widened when it is empty or a single value, so plotters gets a real range.
fn padded(low: f64, high: f64) -> (f64, f64) {
    if high > low {
        return (low, high);
    }
    let pad = if low == 0.0 { 1.0 } else { low.abs() * 0.05 };
    (low - pad, high + pad)
}

fn y_range(chart: &Chart) -> (f64, f64) {
    let lines = chart
        .series
        .iter()
        .flat_map(|(_, points)| points.iter().map(|&(_, y)| y));
    let bands = chart
        .bands
        .iter()
        .flat_map(|band| band.iter().flat_map(|&(_, low, high)| [low, high]));
    let values = lines.chain(bands);
    let (min, max) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| {
        (lo.min(y), hi.max(y))
    });
    match chart.y_range {
        YRange::Fixed(low, high) => (low, high),
        YRange::Levels(top) => (0.0, f64::from(top)),
        YRange::FromZero(at_least) => (0.0, (max * 1.05).max(at_least)),
        YRange::Data if min > max => (0.0, 1.0),
        YRange::Data => with_margin(min, max),
    }
}

/// `(low, high)` [`padded`], then widened by 5 % on each side.
fn with_margin(low: f64, high: f64) -> (f64, f64) {
    let (low, high) = padded(low, high);
    let margin = (high - low) * 0.05;
    (low - margin, high + margin)
}

/// The parts of the line through `points` whose y lies within `low..=high`, cut where the line
/// crosses either edge. By hand because plotters draws a point outside the chart on its edge
/// (plotters-rs/plotters#429), which would show a value the data does not have.
fn clip_polyline(points: &[(f64, f64)], low: f64, high: f64) -> Vec<Vec<(f64, f64)>> {
    let mut pieces: Vec<Vec<(f64, f64)>> = Vec::new();
    if let Some(&first) = points.first().filter(|&&(_, y)| (low..=high).contains(&y)) {
        pieces.push(vec![first]);
    }
    for pair in points.windows(2) {
        let Some((from, to)) = clip_segment(pair[0], pair[1], low, high) else {
            continue;
        };
        // A segment that starts where the last piece ends goes on with it ([`clip_segment`]
        // returns the endpoints it keeps exactly).
        match pieces.last_mut() {
            Some(piece) if piece.last() == Some(&from) => {
                if to != from {
                    piece.push(to);
                }
            }
            _ if from == to => pieces.push(vec![from]),
            _ => pieces.push(vec![from, to]),
        }
    }
    pieces
}

/// The part of the segment from `a` to `b` whose y lies within `low..=high`, if any.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    low: f64,
    high: f64,
) -> Option<((f64, f64), (f64, f64))> {
    let dy = b.1 - a.1;
    let (t_from, t_to) = if dy == 0.0 {
        if !(low..=high).contains(&a.1) {
            return None;
        }
        (0.0, 1.0)
    } else {
        let (t_low, t_high) = ((low - a.1) / dy, (high - a.1) / dy);
        (t_low.min(t_high).max(0.0), t_low.max(t_high).min(1.0))
    };
    if t_from > t_to {
        return None;
    }
    // The endpoints themselves where kept, so that pieces join exactly (`clip_polyline`).
    let at = |t: f64| match t {
        0.0 => a,
        1.0 => b,
        t => (a.0 + t * (b.0 - a.0), a.1 + t * dy),
    };
    Some((at(t_from), at(t_to)))
}

/// `polygon` cut to the band `low..=high` of y (Sutherland–Hodgman against its two edges); by
/// hand for the reason [`clip_polyline`] gives.
fn clip_polygon(polygon: &[(f64, f64)], low: f64, high: f64) -> Vec<(f64, f64)> {
    let above = clip_to_edge(polygon, low, |y| y >= low);
    clip_to_edge(&above, high, |y| y <= high)
}

/// `polygon` cut by the line y = `edge`, keeping the side where `keeps(y)`.
fn clip_to_edge(polygon: &[(f64, f64)], edge: f64, keeps: impl Fn(f64) -> bool) -> Vec<(f64, f64)> {
    let crossing = |a: (f64, f64), b: (f64, f64)| {
        let t = (edge - a.1) / (b.1 - a.1);
        (a.0 + t * (b.0 - a.0), edge)
    };
    let mut kept = Vec::with_capacity(polygon.len() + 2);
    for (i, &b) in polygon.iter().enumerate() {
        let a = polygon[(i + polygon.len() - 1) % polygon.len()];
        match (keeps(a.1), keeps(b.1)) {
            (true, true) => kept.push(b),
            (true, false) => kept.push(crossing(a, b)),
            (false, true) => kept.extend([crossing(a, b), b]),
            (false, false) => {}
        }
    }
    kept
}

/// An env-step count as "250k" or "1.5M" when the axis reaches `axis_max`, without float noise.
fn step_label(steps: f64, axis_max: f64) -> String {
    let (unit, suffix) = match axis_max {
        m if m >= 1e6 => (1e6, "M"),
        m if m >= 1e4 => (1e3, "k"),
        _ => (1.0, ""),
    };
    match (steps / unit * 1000.0).round() / 1000.0 {
        0.0 => "0".to_string(), // also -0
        rounded => format!("{rounded}{suffix}"),
    }
}

fn draw(
    root: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    chart: &Chart,
    (x_low, x_high): (f64, f64),
    marks: &Marks,
) -> Result<()> {
    root.fill(&WHITE)
        .map_err(|e| anyhow!("cannot fill the background: {e}"))?;
    let (y_low, y_high) = y_range(chart);
    let mut context = ChartBuilder::on(root)
        .caption(chart.caption, ("sans-serif", 28))
        .margin(20)
        .margin_right(40)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(x_low..x_high, y_low..y_high)
        .map_err(|e| anyhow!("cannot lay out the chart: {e}"))?;
    let x_format = |x: &f64| step_label(*x, x_high);
    let whole = |y: &f64| format!("{y:.0}");
    let mut mesh = context.configure_mesh();
    mesh.x_label_formatter(&x_format)
        .x_desc(chart.x_label)
        .y_desc(chart.y_label)
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 18));
    if let YRange::Levels(top) = chart.y_range {
        mesh.y_labels(top as usize + 1).y_label_formatter(&whole);
    }
    mesh.draw()
        .map_err(|e| anyhow!("cannot draw the axes: {e}"))?;
    for (band, color) in chart.bands.iter().zip(COLORS) {
        let upper = band.iter().map(|&(x, _, high)| (x, high));
        let lower = band.iter().rev().map(|&(x, low, _)| (x, low));
        let shaded = clip_polygon(&upper.chain(lower).collect::<Vec<_>>(), y_low, y_high);
        if shaded.len() >= 3 {
            context
                .draw_series(std::iter::once(Polygon::new(
                    shaded,
                    color.mix(0.2).filled(),
                )))
                .map_err(|e| anyhow!("cannot shade a range: {e}"))?;
        }
    }
    let mut labelled = 0;
    for ((label, points), color) in chart.series.iter().zip(COLORS) {
        let pieces = clip_polyline(points, y_low, y_high);
        if pieces.is_empty() {
            continue;
        }
        // A series of one point makes no line; mark it.
        let point_size = if points.len() == 1 { 4 } else { 0 };
        for (i, piece) in pieces.into_iter().enumerate() {
            let drawn = context
                .draw_series(LineSeries::new(piece, color.stroke_width(2)).point_size(point_size))
                .map_err(|e| anyhow!("cannot draw the {label} series: {e}"))?;
            if i == 0 {
                drawn.label(label.as_str()).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2))
                });
            }
        }
        labelled += 1;
    }
    let dashed = |from: (f64, f64), to: (f64, f64)| {
        DashedLineSeries::new([from, to], 6, 4, BLACK.mix(0.6).stroke_width(1))
    };
    for &x in &marks.vertical {
        context
            .draw_series(dashed((x, y_low), (x, y_high)))
            .map_err(|e| anyhow!("cannot draw the mark at x = {x}: {e}"))?;
    }
    if let Some(y) = marks.horizontal {
        context
            .draw_series(dashed((x_low, y), (x_high, y)))
            .map_err(|e| anyhow!("cannot draw the mark at y = {y}: {e}"))?;
    }
    if chart.series.len() > 1 && labelled > 0 {
        context
            .configure_series_labels()
            .position(chart.legend.clone())
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("cannot draw the legend: {e}"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A polygon's area by the shoelace formula.
    fn area(polygon: &[(f64, f64)]) -> f64 {
        let twice: f64 = (0..polygon.len())
            .map(|i| {
                let (a, b) = (polygon[i], polygon[(i + 1) % polygon.len()]);
                a.0 * b.1 - b.0 * a.1
            })
            .sum();
        twice.abs() / 2.0
    }

    #[test]
    fn lines_are_cut_where_they_leave_the_range() {
        // A tent from 0 up to 2 and back, seen through 0..=1: two pieces, cut at y = 1.
        let tent = [(0.0, 0.0), (1.0, 2.0), (2.0, 0.0)];
        assert_eq!(
            clip_polyline(&tent, 0.0, 1.0),
            vec![vec![(0.0, 0.0), (0.5, 1.0)], vec![(1.5, 1.0), (2.0, 0.0)]]
        );
        // Entirely inside: unchanged; entirely outside: nothing.
        assert_eq!(clip_polyline(&tent, -1.0, 3.0), vec![tent.to_vec()]);
        assert!(clip_polyline(&tent, 5.0, 6.0).is_empty());
        // A line from far below (a random policy's return) into the range starts at its edge.
        let rising = [(0.0, -400.0), (1.0, -400.0), (2.0, 0.0), (3.0, 40.0)];
        assert_eq!(
            clip_polyline(&rising, -200.0, 50.0),
            vec![vec![(1.5, -200.0), (2.0, 0.0), (3.0, 40.0)]]
        );
    }

    #[test]
    fn shaded_ranges_are_cut_to_the_chart() {
        // A 2 × 2 square seen through the band 0.5..=1.5 keeps a 2 × 1 rectangle.
        let square = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)];
        let cut = clip_polygon(&square, 0.5, 1.5);
        assert!((area(&cut) - 2.0).abs() < 1e-12, "{cut:?}");
        assert!(
            cut.iter().all(|&(_, y)| (0.5..=1.5).contains(&y)),
            "{cut:?}"
        );
        // A triangle with its apex above the band: the trapezoid under the cut.
        let triangle = [(0.0, 0.0), (2.0, 0.0), (1.0, 2.0)];
        let cut = clip_polygon(&triangle, 0.0, 1.0);
        assert!((area(&cut) - 1.5).abs() < 1e-12, "{cut:?}");
        assert!(clip_polygon(&triangle, 3.0, 4.0).is_empty());
    }

    /// One metrics line; the returns follow the error, both rates are `rate`.
    fn line(steps: u64, level: usize, error: Option<f64>, rate: Option<f64>) -> String {
        let json = |v: Option<f64>| v.map_or("null".to_string(), |v| v.to_string());
        format!(
            r#"{{"iteration":1,"env_steps":{steps},"level":{level},"sps":900.5,
            "formation_error_mean":{e},"formation_error_second_half":{e},"formation_error_final":{e},
            "episode_return":{r},"return_form":{r},"return_navi":{r},"return_avoid":{r},
            "collision_free_rate":{c},"arrival_rate":{c},
            "policy_loss":-0.01,"value_loss":0.5,"entropy":1.2,"approx_kl":0.01}}"#,
            e = json(error),
            r = json(error.map(|e| -10.0 * e)),
            c = json(rate),
        )
        .replace('\n', "")
    }

    /// Checks the PNG signature and the IHDR width and height against [`SIZE`].
    fn assert_png(path: &Path) {
        assert_png_size(path, SIZE);
    }

    /// Checks the PNG signature and the IHDR width and height.
    fn assert_png_size(path: &Path, size: (u32, u32)) {
        let bytes = std::fs::read(path).expect("read png");
        assert!(bytes.len() > 24, "{} is too short", path.display());
        assert_eq!(
            &bytes[..8],
            b"\x89PNG\r\n\x1a\n",
            "{} signature",
            path.display()
        );
        assert_eq!(&bytes[12..16], b"IHDR");
        let width = u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]);
        let height = u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
        assert_eq!((width, height), size, "{} size", path.display());
    }

    /// Writes `lines` as a metrics file in a fresh temp dir and plots it.
    fn plot_lines(name: &str, lines: &[String]) -> Result<Vec<PathBuf>> {
        let dir = std::env::temp_dir().join(format!("relform-plot-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create scratch dir");
        let metrics = dir.join("metrics.jsonl");
        std::fs::write(&metrics, lines.join("\n")).expect("write metrics");
        plot_run(&metrics, &dir.join("plots"))
    }

    #[test]
    fn draws_all_five_charts() {
        let lines = [
            line(0, 0, None, None),
            String::new(),
            line(500_000, 0, Some(0.4), Some(0.2)),
            line(1_000_000, 1, Some(0.25), Some(0.6)),
            line(1_500_000, 2, None, Some(0.9))
                .replace(r#""policy_loss":-0.01"#, r#""policy_loss":null"#),
            line(2_000_000, 3, Some(0.1), Some(1.0)),
        ];
        let paths = plot_lines("full", &lines).expect("plot");
        let names: Vec<_> = paths
            .iter()
            .filter_map(|p| p.file_name()?.to_str())
            .collect();
        let expected = [
            "formation_error.png",
            "rewards.png",
            "curriculum.png",
            "rates.png",
            "losses.png",
        ];
        assert_eq!(names, expected);
        paths.iter().for_each(|path| assert_png(path));
    }

    #[test]
    fn single_point_without_episodes_still_draws() {
        let paths = plot_lines("single", &[line(500, 2, None, None)]).expect("plot");
        assert_eq!(paths.len(), 5);
        paths.iter().for_each(|path| assert_png(path));
    }

    #[test]
    fn bad_line_names_its_number() {
        let lines = [
            line(0, 0, None, None),
            String::new(),
            "{not json".to_string(),
            line(3200, 0, None, None),
        ];
        let message = format!("{:#}", plot_lines("bad", &lines).expect_err("bad line"));
        assert!(message.contains("line 3"), "{message}");
        assert!(message.contains("metrics.jsonl"), "{message}");
    }

    #[test]
    fn a_torn_last_line_is_left_out_of_the_plots() {
        let lines = [
            line(0, 0, Some(0.5), Some(0.5)),
            line(3200, 0, Some(0.4), Some(0.6)),
            r#"{"iteration":3,"env_st"#.to_string(),
        ];
        let paths = plot_lines("torn", &lines).expect("plots without the torn line");
        paths.iter().for_each(|path| assert_png(path));
    }

    #[test]
    fn group_curve_averages_bins_then_runs() {
        // Bins of 10 env steps. Run a: bin 0 holds 1 and 3 (mean 2), bin 2 holds 6. Run b: bin 0
        // holds 4, bin 1 holds 5; nothing from either run falls in bin 3 or later.
        let a = vec![(0.0, 1.0), (9.0, 3.0), (25.0, 6.0)];
        let b = vec![(5.0, 4.0), (10.0, 5.0)];
        let band = |x, mean, low, high| Band { x, mean, low, high };
        assert_eq!(
            group_curve(&[a, b], 10.0),
            [
                band(5.0, 3.0, 2.0, 4.0),
                band(15.0, 5.0, 5.0, 5.0),
                band(25.0, 6.0, 6.0, 6.0),
            ]
        );
        assert_eq!(group_curve(&[vec![], vec![]], 10.0), []);
    }

    #[test]
    fn groups_draw_one_figure_of_four_charts() {
        let dir = std::env::temp_dir().join(format!("relform-plot-{}-groups", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let run = |name: &str, lines: &[String]| {
            let run = dir.join(name);
            std::fs::create_dir_all(&run).expect("create run dir");
            std::fs::write(run.join("metrics.jsonl"), lines.join("\n")).expect("write metrics");
            run
        };
        let curriculum = RunGroup {
            name: "curriculum".into(),
            run_dirs: vec![
                run(
                    "c0",
                    &[
                        line(0, 0, Some(0.4), Some(0.5)),
                        line(2_000_000, 4, Some(0.1), Some(0.9)),
                    ],
                ),
                run(
                    "c1",
                    &[
                        line(0, 0, None, None),
                        line(1_000_000, 2, Some(0.2), Some(0.8)),
                    ],
                ),
            ],
        };
        let direct = RunGroup {
            name: "level 4".into(),
            run_dirs: vec![run(
                "d0",
                &[
                    line(0, 4, Some(0.5), Some(0.1)),
                    line(2_000_000, 4, Some(0.3), Some(0.6)),
                ],
            )],
        };
        let path = dir.join("groups.png");
        plot_groups(&[curriculum, direct], &path).expect("plot groups");
        assert_png_size(&path, (2 * SIZE.0, 2 * SIZE.1));

        let empty = RunGroup {
            name: "none".into(),
            run_dirs: vec![],
        };
        let message = format!(
            "{:#}",
            plot_groups(&[empty], &path).expect_err("empty group")
        );
        assert!(
            message.contains("\"none\" names no run directory"),
            "{message}"
        );
        let missing = RunGroup {
            name: "gone".into(),
            run_dirs: vec![dir.join("absent")],
        };
        let message = format!(
            "{:#}",
            plot_groups(&[missing], &path).expect_err("missing run")
        );
        assert!(message.contains("absent/metrics.jsonl"), "{message}");
    }

    #[test]
    fn empty_file_is_an_error() {
        let message = format!(
            "{:#}",
            plot_lines("empty", &["".to_string()]).expect_err("empty")
        );
        assert!(message.contains("no metrics yet"), "{message}");
    }
}
