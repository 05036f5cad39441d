//! The paper's figures as PNGs: Figure 3 (the high-level return against env steps, mean ± std
//! band per arm, a panel per domain), Figure 5 (per-task returns, bars with std per arm) and
//! Figure 4 (value heatmaps over agent cells). Drawn with plotters into an RGB buffer and
//! encoded with `png`; the font is DejaVu Sans, inside the binary.

use std::sync::Once;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const SANS: &str = "sans-serif";

/// An arm's colour, by its place in the figure: red, blue, green, then grey.
const COLORS: [RGBColor; 4] = [
    RGBColor(215, 48, 39),
    RGBColor(33, 102, 172),
    RGBColor(26, 152, 80),
    RGBColor(110, 110, 110),
];

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("drawing {figure}: {message}")]
    Draw {
        figure: &'static str,
        message: String,
    },
    #[error("encoding {figure}: {0}", figure = .1)]
    Encode(png::EncodingError, &'static str),
    #[error("{0}: nothing to draw")]
    Empty(&'static str),
}

fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(SANS, FontStyle::Normal, FONT).is_err() {
            panic!("the bundled font does not parse");
        }
    });
}

fn color(i: usize) -> RGBColor {
    COLORS[i.min(COLORS.len() - 1)]
}

/// Draws into a `w`×`h` RGB buffer with `draw` and returns the PNG.
fn render(
    figure: &'static str,
    w: u32,
    h: u32,
    draw: impl FnOnce(DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<(), String>,
) -> Result<Vec<u8>, PlotError> {
    fonts();
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| PlotError::Draw {
            figure,
            message: e.to_string(),
        })?;
        draw(root.clone()).map_err(|message| PlotError::Draw { figure, message })?;
        root.present().map_err(|e| PlotError::Draw {
            figure,
            message: e.to_string(),
        })?;
    }
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc
        .write_header()
        .map_err(|e| PlotError::Encode(e, figure))?;
    writer
        .write_image_data(&buf)
        .map_err(|e| PlotError::Encode(e, figure))?;
    writer.finish().map_err(|e| PlotError::Encode(e, figure))?;
    Ok(out)
}

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// The series' legend, boxed, at `at`.
fn legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>, at: SeriesLabelPosition) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(at)
        .label_font((SANS, 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

/// One arm's curve over seeds: each seed's (env steps, value) points in order.
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    pub label: String,
    pub seeds: Vec<Vec<(f64, f64)>>,
}

impl Curve {
    /// The k-th point of every seed that has one, as (mean x, mean y, std y): seeds check at the
    /// same thresholds, so their k-th checks line up.
    pub fn band(&self) -> Vec<(f64, f64, f64)> {
        let longest = self.seeds.iter().map(Vec::len).max().unwrap_or(0);
        (0..longest)
            .map(|k| {
                let pts: Vec<(f64, f64)> = self
                    .seeds
                    .iter()
                    .filter_map(|s| s.get(k).copied())
                    .collect();
                let n = pts.len() as f64;
                let x = pts.iter().map(|p| p.0).sum::<f64>() / n;
                let y = pts.iter().map(|p| p.1).sum::<f64>() / n;
                let sd = (pts.iter().map(|p| (p.1 - y).powi(2)).sum::<f64>() / n).sqrt();
                (x, y, sd)
            })
            .collect()
    }
}

/// A panel of Figure 3: a domain's curves.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    pub title: String,
    pub curves: Vec<Curve>,
}

/// Figure 3: the high-level return against the high-level stage's env steps, the mean over
/// seeds with a ± std band, one panel per domain.
pub fn fig3(panels: &[Panel]) -> Result<Vec<u8>, PlotError> {
    curves(
        "Figure 3",
        "high-level env steps (thousands)",
        "high-level return",
        panels,
    )
}

/// The skills' composed checks during pre-training (the sketch follower at the arm's own
/// order), the mean over seeds with a ± std band, one panel per experiment entry.
pub fn skill_checks(panels: &[Panel]) -> Result<Vec<u8>, PlotError> {
    curves(
        "Composed skills",
        "skill pre-training env steps (thousands)",
        "composed success",
        panels,
    )
}

/// Curves over env steps, mean ± std over seeds per arm, a panel each, titled `figure: panel`.
fn curves(
    figure: &'static str,
    x_desc: &str,
    y_desc: &str,
    panels: &[Panel],
) -> Result<Vec<u8>, PlotError> {
    if panels.is_empty()
        || panels
            .iter()
            .all(|p| p.curves.iter().all(|c| c.seeds.iter().all(Vec::is_empty)))
    {
        return Err(PlotError::Empty(figure));
    }
    let (pw, h) = (560u32, 440u32);
    render(figure, pw * panels.len() as u32, h, |root| {
        let areas = root.split_evenly((1, panels.len()));
        for (panel, area) in panels.iter().zip(areas) {
            let bands: Vec<Vec<(f64, f64, f64)>> = panel.curves.iter().map(Curve::band).collect();
            let x_max = bands.iter().flatten().map(|b| b.0).fold(1.0, f64::max) / 1000.0;
            // Headroom above the highest band, so that its top stays in view.
            let y_max = bands
                .iter()
                .flatten()
                .map(|b| b.1 + b.2)
                .fold(1.0, f64::max)
                * 1.05;
            let mut chart = ChartBuilder::on(&area)
                .caption(format!("{figure}: {}", panel.title), (SANS, 20))
                .margin(12)
                .x_label_area_size(44)
                .y_label_area_size(56)
                .build_cartesian_2d(0.0..x_max * 1.02, 0.0..y_max)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc(x_desc)
                .y_desc(y_desc)
                .label_style((SANS, 14))
                .axis_desc_style((SANS, 15))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(err)?;
            for (i, (curve, band)) in panel.curves.iter().zip(&bands).enumerate() {
                if band.is_empty() {
                    continue;
                }
                let c = color(i);
                let mut outline: Vec<(f64, f64)> = band
                    .iter()
                    .map(|b| (b.0 / 1000.0, (b.1 + b.2).min(y_max)))
                    .collect();
                outline.extend(
                    band.iter()
                        .rev()
                        .map(|b| (b.0 / 1000.0, (b.1 - b.2).max(0.0))),
                );
                chart
                    .draw_series(std::iter::once(Polygon::new(outline, c.mix(0.18).filled())))
                    .map_err(err)?;
                let seeds = curve.seeds.iter().filter(|s| !s.is_empty()).count();
                chart
                    .draw_series(
                        band.iter()
                            .map(|b| Circle::new((b.0 / 1000.0, b.1), 3, c.filled())),
                    )
                    .map_err(err)?;
                chart
                    .draw_series(LineSeries::new(
                        band.iter().map(|b| (b.0 / 1000.0, b.1)),
                        c.stroke_width(3),
                    ))
                    .map_err(err)?
                    .label(format!(
                        "{} ({seeds} seed{})",
                        curve.label,
                        if seeds == 1 { "" } else { "s" }
                    ))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(3))
                    });
            }
            legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        }
        Ok(())
    })
}

/// Figure 5: per-task returns, one bar per arm and task, the std over seeds as a whisker.
/// `arms`: (label, per task (mean, std)), in the order of `tasks`.
pub fn fig5(
    title: &str,
    tasks: &[String],
    arms: &[(String, Vec<(f64, f64)>)],
) -> Result<Vec<u8>, PlotError> {
    if tasks.is_empty() || arms.is_empty() {
        return Err(PlotError::Empty("Figure 5"));
    }
    let n = tasks.len();
    // Headroom above the highest bar and its interval, so that both stay in view.
    let y_max = arms
        .iter()
        .flat_map(|a| a.1.iter())
        .map(|(m, s)| m + s)
        .fold(1.0, f64::max)
        * 1.05;
    render("Figure 5", (110 * n as u32).max(560) + 80, 460, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("Figure 5: {title}"), (SANS, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..n as f64, 0.0..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_desc("high-level return")
            .label_style((SANS, 14))
            .axis_desc_style((SANS, 15))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(err)?;
        let width = 0.8 / arms.len() as f64;
        for (k, (label, values)) in arms.iter().enumerate() {
            let c = color(k);
            let left = |i: usize| i as f64 + 0.1 + k as f64 * width;
            chart
                .draw_series(values.iter().enumerate().map(|(i, &(m, _))| {
                    Rectangle::new([(left(i), 0.0), (left(i) + width * 0.92, m)], c.filled())
                }))
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled()));
            chart
                .draw_series(values.iter().enumerate().map(|(i, &(m, s))| {
                    let x = left(i) + width * 0.46;
                    PathElement::new(
                        vec![(x, (m - s).max(0.0)), (x, m + s)],
                        BLACK.stroke_width(2),
                    )
                }))
                .map_err(err)?;
        }
        // The task names under their bars (the axis's own labels fall on round numbers).
        let below = Pos::new(HPos::Center, VPos::Top);
        for (i, t) in tasks.iter().enumerate() {
            let (x, y) = chart.backend_coord(&(i as f64 + 0.5, 0.0));
            root.draw(&Text::new(
                t.clone(),
                (x, y + 8),
                (SANS, 15).into_font().color(&BLACK).pos(below),
            ))
            .map_err(err)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

/// A value map over a grid's cells (row-major, None: a wall or an object cell), with labels
/// drawn on chosen cells (α1, α2, β).
#[derive(Clone, Debug, PartialEq)]
pub struct Heatmap {
    pub title: String,
    pub width: usize,
    pub height: usize,
    pub values: Vec<Option<f64>>,
    pub labels: Vec<(usize, usize, String)>,
}

/// Viridis-like: dark blue (0) through green to yellow (1).
fn heat(t: f64) -> RGBColor {
    const STOPS: [(f64, [f64; 3]); 5] = [
        (0.0, [68.0, 1.0, 84.0]),
        (0.25, [59.0, 82.0, 139.0]),
        (0.5, [33.0, 145.0, 140.0]),
        (0.75, [94.0, 201.0, 98.0]),
        (1.0, [253.0, 231.0, 37.0]),
    ];
    let t = t.clamp(0.0, 1.0);
    let k = STOPS.iter().position(|s| s.0 >= t).unwrap_or(4).max(1);
    let (a, b) = (STOPS[k - 1], STOPS[k]);
    let u = (t - a.0) / (b.0 - a.0);
    let mix = |i: usize| (a.1[i] + (b.1[i] - a.1[i]) * u).round() as u8;
    RGBColor(mix(0), mix(1), mix(2))
}

/// Figure 4: rows of heatmaps (e.g. the oracle's optimal values, then the learned network's),
/// each row titled, each map coloured over its own range with the value printed in each cell.
pub fn fig4(title: &str, rows: &[(String, Vec<Heatmap>)]) -> Result<Vec<u8>, PlotError> {
    let cols = rows.iter().map(|r| r.1.len()).max().unwrap_or(0);
    if rows.is_empty() || cols == 0 {
        return Err(PlotError::Empty("Figure 4"));
    }
    let (cw, ch) = (330u32, 360u32);
    let header = 44u32;
    render(
        "Figure 4",
        cw * cols as u32,
        header + (ch + 30) * rows.len() as u32,
        |root| {
            let (top, body) = root.split_vertically(header);
            top.draw(&Text::new(
                format!("Figure 4: {title}"),
                (12, 12),
                (SANS, 20).into_font(),
            ))
            .map_err(err)?;
            let bands = body.split_evenly((rows.len(), 1));
            for ((row_title, maps), band) in rows.iter().zip(bands) {
                let (label, grid) = band.split_vertically(30);
                label
                    .draw(&Text::new(
                        row_title.clone(),
                        (12, 6),
                        (SANS, 16).into_font(),
                    ))
                    .map_err(err)?;
                for (map, area) in maps.iter().zip(grid.split_evenly((1, cols))) {
                    let known: Vec<f64> = map.values.iter().flatten().copied().collect();
                    let lo = known.iter().copied().fold(f64::INFINITY, f64::min);
                    let hi = known.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let span = if hi > lo { hi - lo } else { 1.0 };
                    let mut chart = ChartBuilder::on(&area)
                        .caption(&map.title, (SANS, 16))
                        .margin(8)
                        .build_cartesian_2d(0.0..map.width as f64, map.height as f64..0.0)
                        .map_err(err)?;
                    let cells = (0..map.height).flat_map(|y| (0..map.width).map(move |x| (x, y)));
                    chart
                        .draw_series(cells.clone().map(|(x, y)| {
                            let fill = match map.values[y * map.width + x] {
                                Some(v) => heat((v - lo) / span),
                                None => RGBColor(150, 150, 150),
                            };
                            Rectangle::new(
                                [(x as f64, y as f64), (x as f64 + 1.0, y as f64 + 1.0)],
                                fill.filled(),
                            )
                        }))
                        .map_err(err)?;
                    let centre = Pos::new(HPos::Center, VPos::Center);
                    chart
                        .draw_series(cells.filter_map(|(x, y)| {
                            if map.labels.iter().any(|l| (l.0, l.1) == (x, y)) {
                                return None;
                            }
                            let v = map.values[y * map.width + x]?;
                            let ink = if (v - lo) / span > 0.6 { BLACK } else { WHITE };
                            Some(Text::new(
                                format!("{v:.2}"),
                                (x as f64 + 0.5, y as f64 + 0.5),
                                (SANS, 11).into_font().color(&ink).pos(centre),
                            ))
                        }))
                        .map_err(err)?;
                    chart
                        .draw_series(map.labels.iter().map(|(x, y, l)| {
                            Text::new(
                                l.clone(),
                                (*x as f64 + 0.5, *y as f64 + 0.5),
                                (SANS, 16).into_font().color(&RED).pos(centre),
                            )
                        }))
                        .map_err(err)?;
                }
            }
            Ok(())
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decodes a PNG: its size and how many distinct colours it has.
    fn decode(bytes: &[u8]) -> (u32, u32, usize) {
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .expect("a PNG");
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        let mut colours: Vec<[u8; 3]> = buf[..info.buffer_size()]
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        colours.sort_unstable();
        colours.dedup();
        (info.width, info.height, colours.len())
    }

    /// How many pixels of the PNG are close to `c`.
    fn pixels_near(bytes: &[u8], c: RGBColor) -> usize {
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf[..info.buffer_size()]
            .chunks_exact(3)
            .filter(|p| {
                (p[0] as i32 - c.0 as i32).abs()
                    + (p[1] as i32 - c.1 as i32).abs()
                    + (p[2] as i32 - c.2 as i32).abs()
                    < 12
            })
            .count()
    }

    #[test]
    fn figure_3_decodes_at_its_size_and_draws_both_arms() {
        let fo = Curve {
            label: "DQN 1st-order".into(),
            seeds: vec![
                vec![(10e3, 0.1), (20e3, 0.2)],
                vec![(10e3, 0.3), (20e3, 0.4)],
            ],
        };
        let sos = Curve {
            label: "DQN 2nd-order".into(),
            seeds: vec![
                vec![(10e3, 0.5), (20e3, 0.9)],
                vec![(11e3, 0.7), (21e3, 1.0)],
            ],
        };
        assert_eq!(fo.band()[1], (20e3, 0.30000000000000004, 0.1));
        let panels = [
            Panel {
                title: "Placement".into(),
                curves: vec![fo.clone(), sos.clone()],
            },
            Panel {
                title: "Crafting".into(),
                curves: vec![fo, sos],
            },
        ];
        let png = fig3(&panels).unwrap();
        let (w, h, colours) = decode(&png);
        assert_eq!((w, h), (1120, 440));
        assert!(
            colours > 20,
            "text, axes, lines and bands, not a blank page: {colours} colours"
        );
        assert!(
            pixels_near(&png, color(0)) > 200 && pixels_near(&png, color(1)) > 200,
            "both arms' lines are drawn"
        );
        assert!(matches!(fig3(&[]), Err(PlotError::Empty(_))));
    }

    #[test]
    fn figure_5_and_figure_4_decode_and_are_not_blank() {
        let tasks: Vec<String> = ["plank", "stick", "cloth"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let arms = vec![
            (
                "DQN 1st-order".to_string(),
                vec![(0.9, 0.05), (0.6, 0.1), (0.3, 0.2)],
            ),
            (
                "DQN 2nd-order".to_string(),
                vec![(0.95, 0.02), (0.8, 0.05), (0.7, 0.1)],
            ),
        ];
        let png = fig5("per-task return", &tasks, &arms).unwrap();
        let (w, h, colours) = decode(&png);
        assert_eq!((w, h), (640, 460));
        assert!(
            colours > 10 && pixels_near(&png, color(1)) > 1000,
            "the bars are drawn"
        );
        let map = |t: &str| Heatmap {
            title: t.into(),
            width: 8,
            height: 8,
            values: (0..64)
                .map(|i| {
                    if i % 9 == 0 {
                        None
                    } else {
                        Some(i as f64 / 64.0)
                    }
                })
                .collect(),
            labels: vec![(2, 3, "α1".into())],
        };
        let png = fig4(
            "values",
            &[
                ("oracle".into(), vec![map("V_α"), map("V_β"), map("V_α→β")]),
                ("learned".into(), vec![map("a"), map("b"), map("c")]),
            ],
        )
        .unwrap();
        let (w, h, colours) = decode(&png);
        assert_eq!((w, h), (990, 44 + 2 * 390));
        assert!(
            colours > 30 && pixels_near(&png, heat(1.0)) > 500,
            "coloured cells: {colours}"
        );
    }
}
