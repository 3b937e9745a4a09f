//! The paper's figures as SVG, drawn on the server with plotters' SVG backend.
//!
//! Text in an SVG is a `<text>` element the browser draws with its own fonts;
//! plotters only needs a font to measure labels for the layout. It gets one
//! from the system (Debian's fonts-dejavu-core, or `TETHER_FONT`): nothing is
//! downloaded, and without a font the figures fail with that message instead
//! of drawing with wrong sizes.
//!
//! Every method keeps its colour ([`method_color`]) in every figure, and
//! every series has a legend entry, so a figure has one labelled series per
//! method (what the tests check).

use crate::run_source::{Ci, CompareRow, TrainingView, TransferView};
use plotters::prelude::*;
use std::sync::OnceLock;

pub const WIDTH: u32 = 900;
pub const HEIGHT: u32 = 380;

/// Where fonts are looked for (Debian and Fedora paths), after `TETHER_FONT`.
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Registers a system font as plotters' "sans-serif" once per process.
pub fn ensure_font() -> Result<(), FigureError> {
    static FONT: OnceLock<Result<(), FigureError>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<String> = std::env::var("TETHER_FONT")
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| s.to_string()))
            .collect();
        for path in &candidates {
            if let Ok(bytes) = std::fs::read(path) {
                // plotters keeps the font for the process's lifetime.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err(FigureError(format!(
            "no TrueType font to lay out the figures' labels: install fonts-dejavu-core or set \
             TETHER_FONT (looked at {})",
            candidates.join(", ")
        )))
    })
    .clone()
}

/// The colour of the i-th method (Tableau 10), as plotters draws it.
pub fn method_color(i: usize) -> RGBColor {
    const PALETTE: [(u8, u8, u8); 10] = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

/// `#rrggbb` of a method's colour, as it appears in the SVG.
pub fn method_color_hex(i: usize) -> String {
    let c = method_color(i);
    format!("#{:02X}{:02X}{:02X}", c.0, c.1, c.2)
}

type DrawResult = Result<(), FigureError>;

/// One bar: label, height, optional 95% CI (low, high).
type Bar = (String, f64, Option<(f64, f64)>);

/// A figure that could not be drawn (plotters' errors are generic over the
/// backend: only their text is kept).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct FigureError(pub String);

fn err<E: std::fmt::Display>(e: E) -> FigureError {
    FigureError(format!("drawing the figure: {e}"))
}

/// A bar panel's caption size, margin and x and y label areas (px).
const CAPTION: u32 = 16;
const MARGIN: u32 = 10;
const X_LABELS: u32 = 30;
const Y_LABELS: u32 = 55;
/// A legend line's height and the legend's padding (px), as plotters draws
/// the series labels at their default font (15 and 14 measured), with room
/// to spare.
const LEGEND_LINE: f64 = 17.0;
const LEGEND_PAD: f64 = 20.0;
/// The width of one character of an x label (px) at the default label font.
const LABEL_CHAR: f64 = 6.5;

/// One panel of bars (one per method) with optional 95% CI error bars.
fn bar_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    y_desc: &str,
    bars: &[Bar],
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let n = bars.len().max(1);
    let highest = bars
        .iter()
        .map(|(_, m, ci)| ci.map_or(*m, |c| c.1.max(*m)))
        .fold(0.0f64, f64::max);
    // The legend sits in the plot's top right corner, a line per bar: the
    // y range leaves it that much room above the highest bar, so that it
    // hides none of them.
    let (w, h) = area.dim_in_pixel();
    let plot_height = (h as f64 - (CAPTION + 2 * MARGIN + X_LABELS) as f64).max(1.0);
    let legend = ((n as f64 * LEGEND_LINE + LEGEND_PAD) / plot_height).min(0.7);
    let top = if highest > 0.0 {
        highest * 1.05 / (1.0 - legend)
    } else {
        1.0
    };
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", CAPTION))
        .margin(MARGIN)
        .x_label_area_size(X_LABELS)
        .y_label_area_size(Y_LABELS)
        .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..top)
        .map_err(err)?;
    // A method's name under its bar where the names fit side by side; else
    // the legend alone names them, in the bars' order and colours.
    let plot_width = w as f64 - (2 * MARGIN + Y_LABELS) as f64;
    let fit = bars
        .iter()
        .all(|b| b.0.chars().count() as f64 * LABEL_CHAR + 8.0 <= plot_width / n as f64);
    let labels: Vec<String> = if fit {
        bars.iter().map(|b| b.0.clone()).collect()
    } else {
        Vec::new()
    };
    let fmt = move |x: &f64| {
        let i = x.round();
        if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() {
            labels[i as usize].clone()
        } else {
            String::new()
        }
    };
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&fmt)
        .y_desc(y_desc)
        .draw()
        .map_err(err)?;
    for (i, (label, mean, ci)) in bars.iter().enumerate() {
        let c = method_color(i);
        let x = i as f64;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x - 0.35, 0.0), (x + 0.35, *mean)],
                c.filled(),
            )))
            .map_err(err)?
            .label(label.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], c.filled()));
        if let Some((lo, hi)) = ci {
            chart
                .draw_series(std::iter::once(ErrorBar::new_vertical(
                    x,
                    *lo,
                    *mean,
                    *hi,
                    BLACK.stroke_width(1),
                    12,
                )))
                .map_err(err)?;
        }
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    Ok(())
}

/// The chart's legend at `position`: one entry per labelled series.
fn draw_legend<'a, DB, CT>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> DrawResult
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    CT: plotters::coord::CoordTranslate,
{
    chart
        .configure_series_labels()
        .position(position)
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(err)
}

fn ci_of(s: &Option<Ci>) -> (f64, Option<(f64, f64)>) {
    match s {
        Some(c) if c.n > 1 => (c.mean, Some((c.low, c.high))),
        Some(c) => (c.mean, None),
        None => (0.0, None),
    }
}

fn two_panels(
    title_a: &str,
    desc_a: &str,
    a: Vec<Bar>,
    title_b: &str,
    desc_b: &str,
    b: Vec<Bar>,
) -> Result<String, FigureError> {
    ensure_font()?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (left, right) = root.split_horizontally(WIDTH / 2);
        bar_panel(&left, title_a, desc_a, &a)?;
        bar_panel(&right, title_b, desc_b, &b)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Fig. 4: steps to the goal and proximity risk per method, mean and 95% CI.
pub fn fig4_steps_proximity(rows: &[CompareRow]) -> Result<String, FigureError> {
    let bars = |f: fn(&CompareRow) -> &Option<Ci>| -> Vec<Bar> {
        rows.iter()
            .map(|r| {
                let (m, ci) = ci_of(f(r));
                (r.label.clone(), m, ci)
            })
            .collect()
    };
    two_panels(
        "Steps to the goal (reached episodes)",
        "steps",
        bars(|r| &r.steps),
        "Proximity risk",
        "% of steps near an obstacle (< 0.5 m)",
        bars(|r| &r.proximity),
    )
}

/// Fig. 7: stuck % (pooled over steps) and aborted episodes per method.
pub fn fig7_stuck_aborted(rows: &[CompareRow]) -> Result<String, FigureError> {
    let stuck = rows
        .iter()
        .map(|r| (r.label.clone(), r.stuck_pct, None))
        .collect();
    let aborted = rows
        .iter()
        .map(|r| (r.label.clone(), r.aborted as f64, None))
        .collect();
    two_panels(
        "Stuck",
        "% of steps",
        stuck,
        "Aborted episodes",
        "episodes",
        aborted,
    )
}

/// Fig. 8 (Tether's, beside the paper's): contacts with people per 100
/// episodes and at-fault contacts per km driven, per method (rows whose
/// episodes do not record contacts are drawn at 0 and labelled so).
pub fn fig8_contacts(rows: &[CompareRow]) -> Result<String, FigureError> {
    let label = |r: &CompareRow| match r.contacts {
        Some(_) => r.label.clone(),
        None => format!("{} (not recorded)", r.label),
    };
    let people = rows
        .iter()
        .map(|r| {
            let per100 = r
                .contacts
                .map_or(0.0, |c| 100.0 * c.people as f64 / r.episodes.max(1) as f64);
            (label(r), per100, None)
        })
        .collect();
    let fault = rows
        .iter()
        .map(|r| {
            let per_km = r.contacts.and_then(|c| c.at_fault_per_km).unwrap_or(0.0);
            (label(r), per_km, None)
        })
        .collect();
    two_panels(
        "Contacts with people",
        "per 100 episodes",
        people,
        "At-fault contacts",
        "per km",
        fault,
    )
}

/// Fractions of `values` in `bins` equal bins over `[lo, hi]` (values outside
/// are counted in the end bins).
pub fn histogram_fractions(values: &[f64], lo: f64, hi: f64, bins: usize) -> Vec<f64> {
    let mut counts = vec![0usize; bins];
    let width = (hi - lo) / bins as f64;
    for v in values.iter().filter(|v| v.is_finite()) {
        let b = (((v - lo) / width).floor().max(0.0) as usize).min(bins - 1);
        counts[b] += 1;
    }
    let n = values.iter().filter(|v| v.is_finite()).count().max(1) as f64;
    counts.into_iter().map(|c| c as f64 / n).collect()
}

/// One panel of per-method histograms drawn as lines (bin centres).
fn histogram_lines(
    title: &str,
    x_desc: &str,
    series: &[(String, Vec<f64>)],
    lo: f64,
    hi: f64,
    bins: usize,
) -> Result<String, FigureError> {
    let hists: Vec<Vec<f64>> = series
        .iter()
        .map(|(_, v)| histogram_fractions(v, lo, hi, bins))
        .collect();
    let top = hists.iter().flatten().fold(0.0f64, |a, b| a.max(*b));
    let top = if top > 0.0 { top * 1.1 } else { 1.0 };
    let width = (hi - lo) / bins as f64;
    let lines: Vec<(String, Vec<(f64, f64)>)> = series
        .iter()
        .zip(&hists)
        .map(|((label, _), h)| {
            let pts = h
                .iter()
                .enumerate()
                .map(|(b, f)| (lo + (b as f64 + 0.5) * width, *f))
                .collect();
            (label.clone(), pts)
        })
        .collect();
    line_chart(title, x_desc, "fraction", (lo, hi), (0.0, top), &lines)
}

/// Lines (one labelled series each, in the method colours) on one chart.
fn line_chart(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<String, FigureError> {
    ensure_font()?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .draw()
            .map_err(err)?;
        for (i, (label, pts)) in series.iter().enumerate() {
            let c = method_color(i);
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                });
        }
        draw_legend(&mut chart, SeriesLabelPosition::MiddleRight)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// A suite's degradation in metric `k` of [`TransferView::metrics`]: per
/// method (a line each, in the methods' colours), its change from the
/// reference condition under each other condition (x: the conditions in the
/// suite's order, 1 = the first after the reference).
pub fn degradation(view: &TransferView, k: usize) -> Result<String, FigureError> {
    let (_, label) = &view.metrics[k];
    let others: Vec<_> = view.conditions.iter().filter(|c| !c.is_reference).collect();
    let series: Vec<(String, Vec<(f64, f64)>)> = view
        .methods
        .iter()
        .map(|m| {
            let pts = others
                .iter()
                .enumerate()
                .filter_map(|(i, c)| {
                    let row = c.rows.iter().find(|r| &r.method == m)?;
                    Some(((i + 1) as f64, row.cells.get(k)?.delta?))
                })
                .collect();
            (m.clone(), pts)
        })
        .collect();
    let (lo, hi) = series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|(_, y)| *y))
        .fold((0.0f64, 0.0f64), |(l, h), y| (l.min(y), h.max(y)));
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let names = others
        .iter()
        .enumerate()
        .map(|(i, c)| format!("{} {}", i + 1, c.name))
        .collect::<Vec<_>>()
        .join(", ");
    line_chart(
        &format!("change in {label} from {}", view.reference),
        &names,
        &format!("Δ {label}"),
        (0.5, others.len() as f64 + 0.5),
        (lo - pad, hi + pad),
        &series,
    )
}

/// Fig. 5: the distribution of per-episode similarity RMSE per method.
pub fn fig5_rmse(rows: &[CompareRow]) -> Result<String, FigureError> {
    let series: Vec<(String, Vec<f64>)> = rows
        .iter()
        .map(|r| (r.label.clone(), r.rmse_values.clone()))
        .collect();
    let hi = series
        .iter()
        .flat_map(|s| s.1.iter())
        .fold(0.0f64, |a, b| a.max(*b))
        .max(0.1);
    histogram_lines(
        "Similarity RMSE to the reference planner, per episode",
        "RMSE of (v, w)",
        &series,
        0.0,
        (hi * 1.05 * 10.0).ceil() / 10.0,
        20,
    )
}

/// Fig. 6: the distance from the LiDAR to the nearest obstacle, over every
/// 0.5 s step of every episode.
pub fn fig6_obstacle_distance(rows: &[CompareRow]) -> Result<String, FigureError> {
    let series: Vec<(String, Vec<f64>)> = rows
        .iter()
        .map(|r| (r.label.clone(), r.min_ranges.clone()))
        .collect();
    histogram_lines(
        "Distance to the nearest obstacle",
        "metres",
        &series,
        0.0,
        3.5,
        35,
    )
}

/// The training curves one can ask for.
pub const CURVES: &[(&str, &str)] = &[
    ("return", "Episode return"),
    ("length", "Episode length"),
    ("lambda", "lambda and lambda_t"),
    ("deviation", "||pi(s) - a_e|| against eps_max"),
    ("gradq", "||grad_a Q|| against g_max"),
];

/// The series of one curve: (label, metrics.jsonl field).
fn curve_fields(metric: &str) -> Option<Vec<(&'static str, &'static str)>> {
    Some(match metric {
        "return" => vec![("episode return", "episode_return")],
        "length" => vec![("episode length", "episode_length")],
        "lambda" => vec![("lambda", "lambda"), ("lambda_t", "lambda_tilde")],
        "deviation" => vec![
            ("mean deviation", "deviation_mean"),
            ("max deviation", "deviation_max"),
            ("eps_max", "eps_max"),
        ],
        "gradq" => vec![
            ("mean ||grad_a Q||", "action_grad_mean"),
            ("max ||grad_a Q||", "action_grad_max"),
            ("g_max", "g_max"),
        ],
        _ => return None,
    })
}

/// A training curve against environment steps (None for an unknown metric).
pub fn training_curve(view: &TrainingView, metric: &str) -> Option<Result<String, FigureError>> {
    let fields = curve_fields(metric)?;
    let title = CURVES
        .iter()
        .find(|c| c.0 == metric)
        .map_or(metric, |c| c.1);
    Some(draw_curve(view, title, &fields))
}

fn draw_curve(
    view: &TrainingView,
    title: &str,
    fields: &[(&str, &str)],
) -> Result<String, FigureError> {
    let series: Vec<(String, Vec<(f64, f64)>)> = fields
        .iter()
        .map(|(label, key)| {
            let pts = view
                .records
                .iter()
                .filter_map(|r| {
                    Some((
                        r.get("env_steps")?.as_f64()?,
                        r.get(*key)?.as_f64().filter(|v| v.is_finite())?,
                    ))
                })
                .collect();
            (label.to_string(), pts)
        })
        .collect();
    let pts = || series.iter().flat_map(|s| s.1.iter());
    let (x0, x1) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
        (a.min(p.0), b.max(p.0))
    });
    let (y0, y1) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
        (a.min(p.1), b.max(p.1))
    });
    let (x0, x1) = if x0.is_finite() && x1 > x0 {
        (x0, x1)
    } else {
        (0.0, 1.0)
    };
    let (y0, y1) = if y0.is_finite() && y1 > y0 {
        let pad = 0.05 * (y1 - y0);
        (y0 - pad, y1 + pad)
    } else if y0.is_finite() {
        (y0 - 1.0, y0 + 1.0)
    } else {
        (0.0, 1.0)
    };
    line_chart(title, "environment steps", "", (x0, x1), (y0, y1), &series)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (x, y, width, height, fill, stroke) of every `<rect>` of an SVG.
    fn rects(svg: &str) -> Vec<(f64, f64, f64, f64, String, String)> {
        let attr = |r: &str, k: &str| -> String {
            let at = r.find(&format!(" {k}=\"")).expect("the attribute") + k.len() + 3;
            r[at..].split('"').next().unwrap().to_string()
        };
        svg.split("<rect")
            .skip(1)
            .map(|r| {
                let r = &r[..r.find("/>").unwrap()];
                let n = |k| attr(r, k).parse::<f64>().unwrap();
                (
                    n("x"),
                    n("y"),
                    n("width"),
                    n("height"),
                    attr(r, "fill"),
                    attr(r, "stroke"),
                )
            })
            .collect()
    }

    fn bars(names: &[&str]) -> Vec<Bar> {
        names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                (
                    n.to_string(),
                    100.0 + 10.0 * i as f64,
                    Some((90.0, 130.0 + 10.0 * i as f64)),
                )
            })
            .collect()
    }

    /// Each panel's legend box, and the bars (method colours, outside it).
    fn check_legend_clear(svg: &str, n: usize) {
        let rs = rects(svg);
        let boxes: Vec<_> = rs
            .iter()
            .filter(|r| r.5 == "#000000" && r.4 == "none")
            .collect();
        assert_eq!(boxes.len(), 2, "a legend per panel: {rs:?}");
        let colours: Vec<String> = (0..n).map(method_color_hex).collect();
        let mut bars = 0;
        for r in rs.iter().filter(|r| colours.contains(&r.4)) {
            let inside = boxes.iter().any(|b| {
                r.0 >= b.0 && r.1 >= b.1 && r.0 + r.2 <= b.0 + b.2 && r.1 + r.3 <= b.1 + b.3
            });
            if inside {
                continue; // a legend's colour swatch
            }
            bars += 1;
            for b in &boxes {
                let apart =
                    r.0 + r.2 <= b.0 || b.0 + b.2 <= r.0 || r.1 + r.3 <= b.1 || b.1 + b.3 <= r.1;
                assert!(apart, "the bar {r:?} is under the legend {b:?}");
            }
        }
        assert_eq!(bars, 2 * n, "every bar drawn");
    }

    #[test]
    fn a_bar_legend_hides_no_bar_and_long_names_are_not_overlapped() {
        let long = [
            "dwa",
            "td3oe_dwa_seed1",
            "td3oe_dwa_seed2",
            "td3oe_dwa_seed3",
            "td3oe_dwa_gmax2_seed1",
            "td3oe_dwa_gmax2_seed2",
            "td3oe_dwa_gmax2_seed3",
        ];
        let svg = two_panels("a", "y", bars(&long), "b", "y", bars(&long)).unwrap();
        check_legend_clear(&svg, long.len());
        // Seven long names do not fit under their bars: the legend alone
        // names each, once a panel.
        for name in &long[1..] {
            assert_eq!(svg.matches(&format!("\n{name}\n")).count(), 2, "{name}");
        }
        // Three short ones do, and are written under the bars as well.
        let short = ["dwa", "rl_oe", "applr"];
        let svg = two_panels("a", "y", bars(&short), "b", "y", bars(&short)).unwrap();
        check_legend_clear(&svg, short.len());
        for name in &short {
            assert_eq!(svg.matches(&format!("\n{name}\n")).count(), 4, "{name}");
        }
    }
}
