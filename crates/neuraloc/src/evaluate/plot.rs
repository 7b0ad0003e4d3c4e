//! The report's figures as SVG, drawn with the `plotters` crate's SVG backend: text is SVG text
//! (no font files needed), so every figure has a title, axis labels with units and a legend,
//! and the browser renders it sharp at any size.
//!
//! Two figures: the cumulative error distributions (translation and rotation side by side, one
//! curve per variant) and the trajectory's top view (truth, estimates, large errors and
//! failures, each in its own colour and marker).

use plotters::prelude::*;

/// Distinct colours for one curve per variant; the html table repeats them.
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(30, 80, 220),
    RGBColor(220, 30, 30),
    RGBColor(20, 150, 60),
    RGBColor(230, 140, 0),
    RGBColor(140, 50, 180),
    RGBColor(0, 160, 170),
    RGBColor(120, 80, 30),
    RGBColor(230, 60, 160),
];

const TRUTH: RGBColor = RGBColor(20, 150, 60);
const ESTIMATE: RGBColor = RGBColor(30, 80, 220);
const WRONG: RGBColor = RGBColor(220, 30, 30);
const PATH: RGBColor = RGBColor(150, 150, 150);

/// CSS form of a colour, for the html table.
pub fn css(c: RGBColor) -> String {
    format!("#{:02x}{:02x}{:02x}", c.0, c.1, c.2)
}

/// A cumulative distribution as a polyline staircase over `sorted` values out of `n` in all
/// (failures never reach the curve): flat until each value, then a step of `1/n`, flat again
/// to `x_end`.
pub fn staircase(sorted: &[f64], n: f64, x_end: f64) -> Vec<(f64, f64)> {
    let mut pts = Vec::with_capacity(2 * sorted.len() + 2);
    pts.push((0.0, 0.0));
    for (i, v) in sorted.iter().take_while(|v| **v <= x_end).enumerate() {
        pts.push((*v, i as f64 / n));
        pts.push((*v, (i + 1) as f64 / n));
    }
    let reached = sorted.iter().filter(|v| **v <= x_end).count();
    pts.push((x_end, reached as f64 / n));
    pts
}

/// The legend of a chart's labelled series, boxed, at `position`.
fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(plot_error)
}

/// One curve of an error CDF: the errors of the frames that have one, out of `frames` (the
/// others are failures, which never reach the curve).
pub struct CdfSeries<'a> {
    pub label: &'a str,
    pub colour: RGBColor,
    pub t_cm: Vec<f64>,
    pub r_deg: Vec<f64>,
    pub frames: usize,
}

fn plot_error<E: std::fmt::Debug>(e: E) -> String {
    format!("drawing the figure: {e:?}")
}

/// The cumulative distributions of translation (0-10 cm) and rotation (0-5 deg) errors.
pub fn error_cdf_svg(title: &str, series: &[CdfSeries]) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1100, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        let root = root.titled(title, ("sans-serif", 22)).map_err(plot_error)?;
        let (left, right) = root.split_horizontally(550);
        let panels = [
            (&left, "Translation", "translation error (cm)", 10.0),
            (&right, "Rotation", "rotation error (deg)", 5.0),
        ];
        for (k, (area, caption, x_desc, x_end)) in panels.into_iter().enumerate() {
            let mut chart = ChartBuilder::on(area)
                .caption(caption, ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(45)
                .y_label_area_size(60)
                .build_cartesian_2d(0.0..x_end, 0.0..1.0)
                .map_err(plot_error)?;
            chart
                .configure_mesh()
                .axis_desc_style(("sans-serif", 15))
                .label_style(("sans-serif", 13))
                .x_desc(x_desc)
                .y_desc("fraction of queries")
                .y_label_formatter(&|v| format!("{:.0} %", 100.0 * v))
                .draw()
                .map_err(plot_error)?;
            for s in series {
                let mut e = if k == 0 {
                    s.t_cm.clone()
                } else {
                    s.r_deg.clone()
                };
                e.sort_by(f64::total_cmp);
                let colour = s.colour;
                chart
                    .draw_series(LineSeries::new(
                        staircase(&e, s.frames.max(1) as f64, x_end),
                        colour.stroke_width(2),
                    ))
                    .map_err(plot_error)?
                    .label(s.label)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3))
                    });
            }
            draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        }
        root.present().map_err(plot_error)?;
    }
    Ok(svg)
}

/// A query in the top view: its true and estimated centres (in the view's plane) and whether
/// its error is over the figure's threshold.
pub struct TopViewQuery {
    pub truth: (f64, f64),
    pub estimate: Option<(f64, f64)>,
    pub off: bool,
}

/// The trajectory's top view: the true path as a grey line, true centres green, estimates blue
/// (clipped to the frame), a red segment from an estimate more than `off_cm` away to its
/// truth, failures as red crosses at the truth. `axes` names the view's two directions.
pub fn trajectory_svg(
    title: &str,
    queries: &[TopViewQuery],
    axes: (&str, &str),
    off_cm: f64,
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 800)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        // The range covers the truth with a margin, square so that the plan is not distorted.
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for q in queries {
            x0 = x0.min(q.truth.0);
            x1 = x1.max(q.truth.0);
            y0 = y0.min(q.truth.1);
            y1 = y1.max(q.truth.1);
        }
        if queries.is_empty() {
            (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
        }
        let half = 0.5 * (x1 - x0).max(y1 - y0).max(0.1) * 1.15;
        let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
        let (xr, yr) = (cx - half..cx + half, cy - half..cy + half);
        let clip = |(x, y): (f64, f64)| (x.clamp(xr.start, xr.end), y.clamp(yr.start, yr.end));
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(xr.clone(), yr.clone())
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .axis_desc_style(("sans-serif", 15))
            .label_style(("sans-serif", 13))
            .x_desc(axes.0)
            .y_desc(axes.1)
            .draw()
            .map_err(plot_error)?;
        chart
            .draw_series(LineSeries::new(
                queries.iter().map(|q| q.truth),
                PATH.stroke_width(1),
            ))
            .map_err(plot_error)?
            .label("ground-truth path")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], PATH.stroke_width(2)));
        chart
            .draw_series(
                queries
                    .iter()
                    .filter(|q| q.off && q.estimate.is_some())
                    .map(|q| {
                        PathElement::new(
                            vec![q.truth, clip(q.estimate.expect("filtered"))],
                            WRONG.stroke_width(1),
                        )
                    }),
            )
            .map_err(plot_error)?
            .label(format!("estimate more than {off_cm} cm off"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], WRONG.stroke_width(2)));
        chart
            .draw_series(
                queries
                    .iter()
                    .map(|q| Circle::new(q.truth, 3, TRUTH.filled())),
            )
            .map_err(plot_error)?
            .label("true camera centre")
            .legend(|(x, y)| Circle::new((x + 12, y), 4, TRUTH.filled()));
        chart
            .draw_series(
                queries
                    .iter()
                    .filter_map(|q| q.estimate)
                    .map(|e| TriangleMarker::new(clip(e), 4, ESTIMATE.filled())),
            )
            .map_err(plot_error)?
            .label("estimated camera centre")
            .legend(|(x, y)| TriangleMarker::new((x + 12, y), 5, ESTIMATE.filled()));
        chart
            .draw_series(
                queries
                    .iter()
                    .filter(|q| q.estimate.is_none())
                    .map(|q| Cross::new(q.truth, 6, WRONG.stroke_width(2))),
            )
            .map_err(plot_error)?
            .label("failed query (at its truth)")
            .legend(|(x, y)| Cross::new((x + 12, y), 5, WRONG.stroke_width(2)));
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        root.present().map_err(plot_error)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cdf_staircase_steps_once_per_frame_and_stops_at_the_axis_end() {
        let pts = staircase(&[1.0, 2.0, 20.0], 4.0, 10.0);
        assert_eq!(
            pts,
            vec![
                (0.0, 0.0),
                (1.0, 0.0),
                (1.0, 0.25),
                (2.0, 0.25),
                (2.0, 0.5),
                (10.0, 0.5)
            ]
        );
    }

    #[test]
    fn figures_carry_titles_axis_labels_and_legends_as_svg_text() {
        let s = CdfSeries {
            label: "neural/full",
            colour: PALETTE[0],
            t_cm: vec![0.5, 1.0, 3.0],
            r_deg: vec![0.1, 0.2, 0.3],
            frames: 4,
        };
        let svg = error_cdf_svg("Error CDF", &[s]).unwrap();
        for text in [
            "Error CDF",
            "translation error (cm)",
            "rotation error (deg)",
            "fraction of queries",
            "neural/full",
        ] {
            assert!(svg.contains(text), "{text} missing");
        }
        assert!(svg.contains("<text"), "text is SVG text");
        let q = |t, e, off| TopViewQuery {
            truth: t,
            estimate: e,
            off,
        };
        let svg = trajectory_svg(
            "Trajectory",
            &[
                q((0.0, 0.0), Some((0.01, 0.0)), false),
                q((1.0, 0.5), Some((3.0, 0.5)), true),
                q((2.0, 1.0), None, true),
            ],
            ("x (m)", "y (m)"),
            5.0,
        )
        .unwrap();
        for text in [
            "Trajectory",
            "x (m)",
            "true camera centre",
            "estimated camera centre",
            "failed query",
        ] {
            assert!(svg.contains(text), "{text} missing");
        }
    }
}
