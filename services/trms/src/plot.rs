//! PNG plots of a run, in the layout of the paper's Fig. 2-4: one panel per axis, the
//! reference dashed, the response solid. The font is bundled (no system fonts needed).

use anyhow::{anyhow, Context};
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;
use trms_core::sim::TrajectoryRow;

static FONT: Once = Once::new();

fn ensure_font() {
    FONT.call_once(|| {
        // The bytes are a valid TrueType font shipped by the crate; failure would be a build bug.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

/// A named line of (x, y) points.
pub type Curve = (String, Vec<(f64, f64)>);

pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    pub dashed: bool,
}

pub struct Panel {
    pub y_label: String,
    pub series: Vec<Series>,
}

/// Keeps at most about `n` points (plots of 50,000 ticks look the same with 2,500).
pub fn decimate<T: Copy>(rows: &[T], n: usize) -> impl Iterator<Item = T> + '_ {
    let step = (rows.len() / n.max(1)).max(1);
    rows.iter().step_by(step).copied()
}

pub fn panels(path: &Path, title: &str, x_label: &str, panels: &[Panel]) -> anyhow::Result<()> {
    ensure_font();
    let root = BitMapBackend::new(path, (1000, 380 * panels.len() as u32)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("plot {}: {e}", path.display());
    root.fill(&WHITE).map_err(e)?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(e)?;
    let areas = root.split_evenly((panels.len(), 1));
    for (area, p) in areas.iter().zip(panels) {
        let all = p.series.iter().flat_map(|s| s.points.iter());
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in all {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
        if x0 > x1 {
            (x0, x1, y0, y1) = (0.0, 1.0, -1.0, 1.0);
        }
        let pad = ((y1 - y0) * 0.08).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1.max(x0 + 1e-9), (y0 - pad)..(y1 + pad))
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(p.y_label.as_str())
            .label_style(("sans-serif", 16))
            .draw()
            .map_err(e)?;
        for s in &p.series {
            let style = s.color.stroke_width(2);
            let pts = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite());
            let anno = if s.dashed {
                chart
                    .draw_series(DashedLineSeries::new(pts, 8, 6, style))
                    .map_err(e)?
            } else {
                chart.draw_series(LineSeries::new(pts, style)).map_err(e)?
            };
            let c = s.color;
            anno.label(s.name.as_str()).legend(legend_line(c));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.6))
            .border_style(BLACK)
            .label_font(("sans-serif", 16))
            .position(SeriesLabelPosition::LowerRight)
            .draw()
            .map_err(e)?;
    }
    root.present()
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// The legend's sample of a line series: a short stroke in its colour.
fn legend_line(c: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
}

const REF: RGBColor = RGBColor(20, 20, 20);
const ACT: RGBColor = RGBColor(31, 119, 180);
const SMOOTH: RGBColor = RGBColor(150, 150, 150);

/// Yaw and pitch: raw reference dashed, smoothed reference (what the controller tracks) grey,
/// true angle solid.
pub fn angles(path: &Path, title: &str, rows: &[TrajectoryRow]) -> anyhow::Result<()> {
    let pts = |f: fn(&TrajectoryRow) -> f64| {
        decimate(rows, 2500)
            .map(|r| (r.t, f(&r)))
            .collect::<Vec<_>>()
    };
    let panel = |name: &str,
                 raw: fn(&TrajectoryRow) -> f64,
                 smooth: fn(&TrajectoryRow) -> f64,
                 act: fn(&TrajectoryRow) -> f64| Panel {
        y_label: format!("{name} [rad]"),
        series: vec![
            Series {
                name: "reference".into(),
                points: pts(raw),
                color: REF,
                dashed: true,
            },
            Series {
                name: "prefiltered reference".into(),
                points: pts(smooth),
                color: SMOOTH,
                dashed: false,
            },
            Series {
                name: "actual".into(),
                points: pts(act),
                color: ACT,
                dashed: false,
            },
        ],
    };
    panels(
        path,
        title,
        "t [s]",
        &[
            panel(
                "yaw a_h",
                |r| r.ref_raw_h,
                |r| r.ref_h,
                |r| {
                    if r.a_h_true.is_finite() {
                        r.a_h_true
                    } else {
                        r.a_h
                    }
                },
            ),
            panel(
                "pitch a_v",
                |r| r.ref_raw_v,
                |r| r.ref_v,
                |r| {
                    if r.a_v_true.is_finite() {
                        r.a_v_true
                    } else {
                        r.a_v
                    }
                },
            ),
        ],
    )
}

/// Tail and main rotor inputs in duty percent, as the paper plots them.
pub fn controls(path: &Path, title: &str, rows: &[TrajectoryRow]) -> anyhow::Result<()> {
    let pts = |f: fn(&TrajectoryRow) -> f64| {
        decimate(rows, 5000)
            .map(|r| (r.t, 100.0 * f(&r)))
            .collect::<Vec<_>>()
    };
    let panel = |name: &str, f: fn(&TrajectoryRow) -> f64| Panel {
        y_label: format!("{name} [%]"),
        series: vec![Series {
            name: name.into(),
            points: pts(f),
            color: ACT,
            dashed: false,
        }],
    };
    panels(
        path,
        title,
        "t [s]",
        &[
            panel("tail rotor U_h", |r| r.u_h),
            panel("main rotor U_v", |r| r.u_v),
        ],
    )
}

/// Reads the percentile distribution of an `.hgrm` file: (1/(1-percentile), value us).
pub fn read_hgrm(path: &Path) -> Vec<(f64, f64)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            match f.as_slice() {
                [v, p, _, ..] => {
                    let (v, p) = (v.parse::<f64>().ok()?, p.parse::<f64>().ok()?);
                    (p < 1.0).then(|| (1.0 / (1.0 - p), v.max(0.01)))
                }
                _ => None,
            }
        })
        .collect()
}

/// Enough distinct colours for the benchmark matrix's 12 variants plus one (the raw timer
/// is always drawn black, as the floor under everything else).
const PALETTE: [RGBColor; 13] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(227, 119, 194),
    RGBColor(140, 86, 75),
    RGBColor(188, 189, 34),
    RGBColor(127, 127, 127),
    RGBColor(174, 199, 232),
    RGBColor(255, 152, 150),
    RGBColor(152, 223, 138),
];

/// How many episodes a recovery plot overlays (more is a tangle, and the legend one colour
/// per episode).
pub const RECOVERY_CURVES: usize = 8;

/// Error minus its pre-fault band around each safe-state episode, against time since the
/// safe state ended: below the dashed zero line is back inside the band, so one glance shows
/// how deep and how long every recovery went.
pub fn recoveries(path: &Path, title: &str, curves: &[Curve]) -> anyhow::Result<()> {
    let mut series: Vec<Series> = curves
        .iter()
        .enumerate()
        .map(|(i, (name, points))| Series {
            name: name.clone(),
            points: points.clone(),
            color: PALETTE[i % PALETTE.len()],
            dashed: false,
        })
        .collect();
    let (x0, x1) = curves
        .iter()
        .flat_map(|c| c.1.iter().map(|p| p.0))
        .fold((0.0, 0.0), |(a, b): (f64, f64), x| (a.min(x), b.max(x)));
    series.push(Series {
        name: "band".into(),
        points: vec![(x0, 0.0), (x1, 0.0)],
        color: REF,
        dashed: true,
    });
    panels(
        path,
        title,
        "time since the safe state ended [s]",
        &[Panel {
            y_label: "error - band [rad]".into(),
            series,
        }],
    )
}

/// Latency percentile distributions (log-log), the usual HdrHistogram view.
pub fn latency(path: &Path, title: &str, series: &[Curve]) -> anyhow::Result<()> {
    ensure_font();
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("plot {}: {e}", path.display());
    root.fill(&WHITE).map_err(e)?;
    let ymax = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.1))
        .fold(1.0, f64::max)
        * 2.0;
    let xmax = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.0))
        .fold(10.0, f64::max)
        * 1.5;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((1.0..xmax).log_scale(), (0.1..ymax).log_scale())
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("1/(1-percentile)  (10 = p90, 100 = p99, 1000 = p99.9)")
        .y_desc("latency [us]")
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(e)?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let c = if name.starts_with("raw timer") {
            BLACK
        } else {
            PALETTE[i % PALETTE.len()]
        };
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
            .map_err(e)?
            .label(name.as_str())
            .legend(legend_line(c));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        // Low latencies at high percentiles never occur: the lower right is always free.
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(e)?;
    root.present()
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// A replay's commands beside the recorded ones: duty per axis, recorded dashed.
pub fn replay(path: &Path, title: &str, rows: &[crate::replay::ReplayRow]) -> anyhow::Result<()> {
    type Get = fn(&crate::replay::ReplayRow) -> f64;
    let pts = |f: Get| {
        decimate(rows, 5000)
            .map(|r| (r.t, 100.0 * f(&r)))
            .collect::<Vec<_>>()
    };
    let panel = |name: &str, rec: Get, rep: Get| Panel {
        y_label: format!("{name} [%]"),
        series: vec![
            Series {
                name: "recorded".into(),
                points: pts(rec),
                color: REF,
                dashed: true,
            },
            Series {
                name: "replayed".into(),
                points: pts(rep),
                color: ACT,
                dashed: false,
            },
        ],
    };
    panels(
        path,
        &format!("{title}: replayed commands beside the recorded ones"),
        "t [s]",
        &[
            panel("tail rotor U_h", |r| r.recorded_u_h, |r| r.replayed_u_h),
            panel("main rotor U_v", |r| r.recorded_u_v, |r| r.replayed_u_v),
        ],
    )
}
