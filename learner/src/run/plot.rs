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
    let values = chart
        .series
        .iter()
        .flat_map(|(_, points)| points.iter().map(|&(_, y)| y));
    let (min, max) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| {
        (lo.min(y), hi.max(y))
    });
    match chart.y_range {
        YRange::Fixed(low, high) => (low, high),
        YRange::Levels(top) => (0.0, f64::from(top)),
        YRange::FromZero(at_least) => (0.0, (max * 1.05).max(at_least)),
        YRange::Data if min > max => (0.0, 1.0),
        YRange::Data => {
            let (low, high) = padded(min, max);
            let margin = (high - low) * 0.05;
            (low - margin, high + margin)
        }
    }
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
    let drawn = chart
        .series
        .iter()
        .zip(COLORS)
        .filter(|((_, points), _)| !points.is_empty());
    let mut labelled = 0;
    for ((label, points), color) in drawn {
        context
            .draw_series(
                LineSeries::new(points.iter().copied(), color.stroke_width(2))
                    // A lone point makes no line; mark it.
                    .point_size(if points.len() == 1 { 4 } else { 0 }),
            )
            .map_err(|e| anyhow!("cannot draw the {label} series: {e}"))?
            .label(label.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2)));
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

    /// Checks the PNG signature and the IHDR width and height.
    fn assert_png(path: &Path) {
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
        assert_eq!((width, height), SIZE, "{} size", path.display());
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
    fn empty_file_is_an_error() {
        let message = format!(
            "{:#}",
            plot_lines("empty", &["".to_string()]).expect_err("empty")
        );
        assert!(message.contains("no metrics yet"), "{message}");
    }
}
