//! Pictures a person reads, drawn with `plotters` into PNGs: axes with units, titles and legends in DejaVu Sans
//! (compiled in from the `dejavu` crate, so no system font is assumed). Every picture is drawn into memory and
//! written through a temporary file and a rename ([`draw_png`]), so a failed run leaves no half-written PNG.

use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{Context, Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;

/// Font sizes [px] shared by every picture, so they read alike.
pub const TITLE: u32 = 26;
pub const AXIS: u32 = 20;
pub const TICKS: u32 = 17;
pub const LEGEND: u32 = 18;

/// Registers the font plotters' text uses, once per process.
pub fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Registering a valid embedded font cannot fail but for a plotters bug; text would then be missing, not wrong.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold());
    });
}

/// plotters' errors carry the backend's error; they are reported, not matched on.
pub fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing: {e:?}")
}

/// Survival (0..1) to a colour: red (none) through yellow to green (all); grey for no data.
pub fn survival_colour(s: f64) -> RGBColor {
    if !s.is_finite() {
        return RGBColor(200, 200, 200);
    }
    let s = s.clamp(0.0, 1.0);
    let (r, g) = if s < 0.5 { (230.0, 60.0 + 340.0 * s) } else { (230.0 - 400.0 * (s - 0.5), 230.0) };
    RGBColor(r.clamp(0.0, 255.0) as u8, g.clamp(0.0, 255.0) as u8, 60)
}

/// One heat map cell: `(x, y, value)` with x and y the cell's centre.
pub struct HeatMap<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub xs: &'a [f64],
    pub ys: &'a [f64],
    /// `value(x, y)`: survival 0..1 (NaN: no data).
    pub cells: &'a [(f64, f64, f64)],
}

/// One curve of a line chart.
pub struct Curve<'a> {
    pub label: &'a str,
    pub points: &'a [(f64, f64)],
    pub colour: RGBColor,
}

/// A heat map (left) and, when `curves` has any, a line chart of them (right), in one PNG.
pub fn heat_map_and_curves(
    path: &Path,
    map: &HeatMap,
    curves: &[Curve],
    curve_title: &str,
    curve_axes: (&str, &str),
) -> Result<()> {
    let width = if curves.is_empty() { 800 } else { 1600 };
    draw_png(path, (width, 700), |root| {
        let (left, right) = if curves.is_empty() {
            (root.clone(), None)
        } else {
            let (l, r) = root.split_horizontally(800);
            (l, Some(r))
        };
        draw_heat_map(&left, map)?;
        if let Some(r) = right {
            draw_curves(&r, curves, curve_title, curve_axes)?;
        }
        Ok(())
    })
}

fn draw_heat_map<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, m: &HeatMap) -> Result<()>
where
    DB::ErrorType: 'static,
{
    // One column per distinct x and one row per distinct y, evenly spaced whatever the values' spacing, each axis
    // labelled with the values themselves.
    let distinct = |v: &[f64]| {
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        s.sort_by(f64::total_cmp);
        s.dedup();
        s
    };
    let (xs, ys) = (distinct(m.xs), distinct(m.ys));
    let index = |v: &[f64], x: f64| v.iter().position(|u| *u == x).map_or(-10.0, |i| i as f64);
    let label = |v: &[f64], at: f64| {
        let i = at.round();
        if (at - i).abs() < 0.01 && i >= 0.0 && (i as usize) < v.len() {
            format!("{}", v[i as usize])
        } else {
            String::new()
        }
    };
    let area = area.margin(10, 10, 10, 90);
    let (body, legend) = area.split_horizontally(660);
    let (nx, ny) = (xs.len().max(1), ys.len().max(1));
    let mut chart = ChartBuilder::on(&body)
        .caption(m.title, ("sans-serif", 24))
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(-0.5..nx as f64 - 0.5, -0.5..ny as f64 - 0.5)
        .map_err(err)?;
    let x_fmt = |v: &f64| label(&xs, *v);
    let y_fmt = |v: &f64| label(&ys, *v);
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(nx * 2 + 1)
        .y_labels(ny * 2 + 1)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .x_desc(m.x_label)
        .y_desc(m.y_label)
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(err)?;
    let cells: Vec<(f64, f64, f64)> = m.cells.iter().map(|&(x, y, v)| (index(&xs, x), index(&ys, y), v)).collect();
    chart
        .draw_series(cells.iter().map(|&(x, y, v)| {
            Rectangle::new([(x - 0.48, y - 0.48), (x + 0.48, y + 0.48)], survival_colour(v).filled())
        }))
        .map_err(err)?;
    chart
        .draw_series(cells.iter().map(|&(x, y, v)| {
            let text = if v.is_finite() { format!("{:.0}%", v * 100.0) } else { "n/a".into() };
            Text::new(text, (x - 0.15, y), ("sans-serif", 16).into_font().color(&BLACK))
        }))
        .map_err(err)?;
    // The colour scale.
    let legend = legend.margin(60, 60, 20, 10);
    let (w, h) = legend.dim_in_pixel();
    let bar_h = h.saturating_sub(40).max(10) as i32;
    for i in 0..bar_h {
        let s = 1.0 - i as f64 / bar_h as f64;
        legend
            .draw(&Rectangle::new([(0, 20 + i), (24.min(w as i32), 21 + i)], survival_colour(s).filled()))
            .map_err(err)?;
    }
    for (s, label) in [(1.0, "100 %"), (0.5, "50 %"), (0.0, "0 %")] {
        let y = 20 + ((1.0 - s) * bar_h as f64) as i32;
        legend.draw(&Text::new(label, (30, y - 8), ("sans-serif", 15))).map_err(err)?;
    }
    legend.draw(&Text::new("survival", (0, 0), ("sans-serif", 15))).map_err(err)?;
    Ok(())
}

fn draw_curves<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    curves: &[Curve],
    title: &str,
    axes: (&str, &str),
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let xs = curves.iter().flat_map(|c| c.points.iter().map(|p| p.0));
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    let (x0, x1) = if x1 > x0 { (x0, x1) } else { (x0 - 0.5, x0 + 0.5) };
    let area = area.margin(10, 10, 10, 20);
    let mut chart = ChartBuilder::on(&area)
        .caption(title, ("sans-serif", 24))
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, 0.0..105.0)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(axes.0)
        .y_desc(axes.1)
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(LineSeries::new(
            [(x0, 95.0), (x1, 95.0)],
            ShapeStyle::from(&RGBColor(150, 150, 150)).stroke_width(1),
        ))
        .map_err(err)?
        .label("95 %")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RGBColor(150, 150, 150)));
    for c in curves {
        let colour = c.colour;
        let pts: Vec<(f64, f64)> = c.points.iter().map(|&(x, y)| (x, y * 100.0)).collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), ShapeStyle::from(&colour).stroke_width(3)))
            .map_err(err)?
            .label(c.label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], ShapeStyle::from(&colour).stroke_width(3)));
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 5, colour.filled()))).map_err(err)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()
        .map_err(err)?;
    Ok(())
}

/// The drawing area every picture is drawn on (an RGB buffer in memory).
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// The temporary file a picture is written to before it is renamed onto `path`.
fn tmp_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(format!(".tmp{}", std::process::id()));
    PathBuf::from(s)
}

/// Fails early, naming the path, when a picture could not be written there (a missing folder, no permission):
/// checked before a run, so a long walk or a bench is not spent on a picture that cannot be saved.
pub fn check_writable(path: &Path) -> Result<()> {
    let tmp = tmp_path(path);
    std::fs::File::create(&tmp).with_context(|| format!("cannot write the picture {}", path.display()))?;
    // Created just now by this process: removing it cannot hurt anything else.
    let _ = std::fs::remove_file(&tmp);
    Ok(())
}

/// Writes `img` as PNG to `path` through a temporary file and a rename; the error names `path`.
pub fn write_png(path: &Path, img: &image::RgbImage) -> Result<()> {
    let tmp = tmp_path(path);
    let write = || -> Result<()> {
        img.save_with_format(&tmp, image::ImageFormat::Png)?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        e.context(format!("writing the picture {}", path.display()))
    })
}

/// Draws a `size` picture (white background) with `draw` and writes it to `path` ([`write_png`]).
pub fn draw_png<F>(path: &Path, size: (u32, u32), draw: F) -> Result<()>
where
    F: for<'a> FnOnce(&Area<'a>) -> Result<()>,
{
    fonts();
    let (w, h) = size;
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        draw(&root)?;
        root.present().map_err(err)?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).context("picture buffer size")?;
    write_png(path, &img)
}

/// Light fills and strong strokes that stay apart on white and in a legend.
pub mod colours {
    use plotters::style::RGBColor;
    pub const LEFT: RGBColor = RGBColor(30, 100, 210);
    pub const RIGHT: RGBColor = RGBColor(225, 110, 0);
    pub const LEFT_LIGHT: RGBColor = RGBColor(208, 226, 255);
    pub const RIGHT_LIGHT: RGBColor = RGBColor(255, 225, 196);
    pub const DOUBLE_LIGHT: RGBColor = RGBColor(226, 226, 226);
    pub const GREEN: RGBColor = RGBColor(0, 150, 60);
    pub const RED: RGBColor = RGBColor(215, 25, 28);
    pub const PURPLE: RGBColor = RGBColor(125, 40, 190);
    pub const DARK: RGBColor = RGBColor(40, 40, 40);
    pub const GREY: RGBColor = RGBColor(150, 150, 150);
}

/// One legend entry's symbol.
#[derive(Debug, Clone, Copy)]
pub enum Mark {
    /// A line of this colour and width.
    Line(RGBColor, u32),
    /// A filled patch (shaded regions).
    Patch(RGBColor),
    /// An outlined rectangle (footprints).
    Outline(RGBColor),
    /// A filled dot (samples).
    Dot(RGBColor),
    /// A cross (events).
    Cross(RGBColor),
}

/// Draws `mark` with its left edge at `(x, y)` (the text line's vertical centre), 26 px wide.
fn draw_mark(area: &Area, mark: Mark, x: i32, y: i32) -> Result<()> {
    match mark {
        Mark::Line(c, w) => {
            area.draw(&PathElement::new([(x, y), (x + 26, y)], ShapeStyle::from(&c).stroke_width(w))).map_err(err)?
        }
        Mark::Patch(c) => area.draw(&Rectangle::new([(x, y - 8), (x + 26, y + 8)], c.filled())).map_err(err)?,
        Mark::Outline(c) => area
            .draw(&Rectangle::new([(x + 2, y - 7), (x + 24, y + 7)], ShapeStyle::from(&c).stroke_width(2)))
            .map_err(err)?,
        Mark::Dot(c) => area.draw(&Circle::new((x + 13, y), 5, c.filled())).map_err(err)?,
        Mark::Cross(c) => area.draw(&Cross::new((x + 13, y), 7, ShapeStyle::from(&c).stroke_width(3))).map_err(err)?,
    }
    Ok(())
}

/// A legend laid out left to right, wrapping onto new lines at the area's width; kept outside the plots so it never
/// hides data. Returns the height it used [px].
pub fn legend(area: &Area, entries: &[(Mark, &str)]) -> Result<u32> {
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    let font = TextStyle::from(("sans-serif", LEGEND).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    let (w, _) = area.dim_in_pixel();
    let line_h = LEGEND as i32 + 10;
    let (mut x, mut y) = (10i32, line_h / 2 + 2);
    for (mark, label) in entries {
        let text_w = area.estimate_text_size(label, &font).map_err(err)?.0 as i32;
        let need = 26 + 8 + text_w + 28;
        if x > 10 && x + need > w as i32 {
            x = 10;
            y += line_h;
        }
        draw_mark(area, *mark, x, y)?;
        area.draw(&Text::new(label.to_string(), (x + 34, y), font.clone())).map_err(err)?;
        x += need;
    }
    Ok((y + line_h / 2) as u32)
}

/// A title line across the top of `area` (its font shrunk until it fits the width); returns the area below it.
pub fn title<'a>(area: &Area<'a>, text: &str) -> Result<Area<'a>> {
    let width = area.dim_in_pixel().0.saturating_sub(20);
    let mut size = TITLE;
    while size > 14 {
        let style = TextStyle::from(("sans-serif", size).into_font());
        if area.estimate_text_size(text, &style).map_err(err)?.0 <= width {
            break;
        }
        size -= 1;
    }
    area.titled(text, ("sans-serif", size)).map_err(err)
}

/// Widens the narrower of two data ranges so that one metre is as many pixels along x as along y on a plot of
/// `px` pixels (a top view's equal aspect).
pub fn equal_aspect(x: (f64, f64), y: (f64, f64), px: (u32, u32)) -> ((f64, f64), (f64, f64)) {
    let (pw, ph) = (px.0.max(1) as f64, px.1.max(1) as f64);
    let (sx, sy) = ((x.1 - x.0).max(1e-9) / pw, (y.1 - y.0).max(1e-9) / ph);
    let widen = |r: (f64, f64), span: f64| {
        let c = 0.5 * (r.0 + r.1);
        (c - 0.5 * span, c + 0.5 * span)
    };
    if sx > sy { (x, widen(y, sx * ph)) } else { (widen(x, sy * pw), y) }
}

/// Lowest and highest finite value, padded by `pad` on each side (a unit range around 0 without data).
pub fn span(values: impl IntoIterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (lo, hi) = values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return (-0.5, 0.5);
    }
    if hi - lo < 1e-9 { (lo - pad.max(1e-3), hi + pad.max(1e-3)) } else { (lo - pad, hi + pad) }
}

fn lerp_colour(stops: &[(f64, [u8; 3])], t: f64) -> RGBColor {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let k = stops.iter().position(|s| s.0 >= t).unwrap_or(stops.len() - 1).max(1);
    let ((t0, a), (t1, b)) = (stops[k - 1], stops[k]);
    let s = if t1 > t0 { (t - t0) / (t1 - t0) } else { 0.0 };
    let c = |i: usize| (f64::from(a[i]) + s * (f64::from(b[i]) - f64::from(a[i]))).round() as u8;
    RGBColor(c(0), c(1), c(2))
}

/// Good (0) to bad (1): green through yellow to red, for residuals.
pub fn residual_colour(t: f64) -> RGBColor {
    lerp_colour(&[(0.0, [0, 200, 70]), (0.5, [255, 230, 0]), (1.0, [240, 20, 20])], t)
}

/// Small (0) to large (1), dark to bright (an inferno-like ramp), for error images.
pub fn magnitude_colour(t: f64) -> RGBColor {
    lerp_colour(
        &[(0.0, [0, 0, 4]), (0.25, [87, 16, 110]), (0.5, [188, 55, 84]), (0.75, [249, 142, 9]), (1.0, [252, 255, 164])],
        t,
    )
}

/// A vertical colour bar for `colour(0..1)` over `lo..hi`, with its axis and `label`, filling `area`.
pub fn colour_bar(area: &Area, label: &str, (lo, hi): (f64, f64), colour: &dyn Fn(f64) -> RGBColor) -> Result<()> {
    // The label goes above the bar, level: a rotated one beside it needs more width than a bar has.
    let area = area.titled(label, ("sans-serif", TICKS + 1)).map_err(err)?;
    let mut chart = ChartBuilder::on(&area)
        .margin_top(14)
        .margin_bottom(20)
        .margin_left(5)
        .y_label_area_size(0)
        .right_y_label_area_size(50)
        .build_cartesian_2d(0.0..1.0, lo..hi)
        .map_err(err)?;
    chart.configure_mesh().disable_mesh().disable_x_axis().label_style(("sans-serif", TICKS)).draw().map_err(err)?;
    let n = 100;
    chart
        .draw_series((0..n).map(|i| {
            let (a, b) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
            let (ya, yb) = (lo + a * (hi - lo), lo + b * (hi - lo));
            Rectangle::new([(0.0, ya), (1.0, yb)], colour(0.5 * (a + b)).filled())
        }))
        .map_err(err)?;
    chart.draw_series([Rectangle::new([(0.0, lo), (1.0, hi)], ShapeStyle::from(&BLACK))]).map_err(err)?;
    Ok(())
}

/// An RGB image as a chart in its pixel coordinates (u right, v down, origin top left): the image is resampled to
/// the plot area, so the axes read the image's own pixels. The returned chart takes further marks in `(u, v)`.
/// The x–y chart the pictures share: its ranges, a light grid, the axes named in their units, the shared fonts;
/// `labels` are the pixels kept for the x and y tick labels.
pub fn xy_chart<'b>(
    area: &Area<'b>,
    caption: Option<&str>,
    (x_desc, x): (&str, (f64, f64)),
    (y_desc, y): (&str, (f64, f64)),
    margin: u32,
    labels: (u32, u32),
) -> Result<
    ChartContext<
        'b,
        BitMapBackend<'b>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
> {
    let mut b = ChartBuilder::on(area);
    if let Some(c) = caption {
        b.caption(c, ("sans-serif", AXIS + 2));
    }
    let mut chart = b
        .margin(margin)
        .x_label_area_size(labels.0)
        .y_label_area_size(labels.1)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .light_line_style(RGBColor(246, 246, 246))
        .x_desc(x_desc)
        .y_desc(y_desc)
        .axis_desc_style(("sans-serif", AXIS))
        .label_style(("sans-serif", TICKS))
        .draw()
        .map_err(err)?;
    Ok(chart)
}

pub fn image_chart<'a>(
    area: &Area<'a>,
    caption: &str,
    rgb: &image::RgbImage,
) -> Result<
    ChartContext<
        'a,
        BitMapBackend<'a>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
> {
    let (w, h) = (f64::from(rgb.width()), f64::from(rgb.height()));
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", AXIS + 2))
        .margin(8)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..w, h..0.0)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("u [px]")
        .y_desc("v [px]")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .axis_desc_style(("sans-serif", TICKS))
        .label_style(("sans-serif", TICKS - 2))
        .draw()
        .map_err(err)?;
    let (pw, ph) = chart.plotting_area().dim_in_pixel();
    let scaled = image::imageops::resize(rgb, pw.max(1), ph.max(1), image::imageops::FilterType::Triangle);
    let elem =
        plotters::element::BitMapElement::with_owned_buffer((0.0, 0.0), (pw.max(1), ph.max(1)), scaled.into_raw())
            .context("image buffer size")?;
    chart.draw_series(std::iter::once(elem)).map_err(err)?;
    Ok(chart)
}

/// The runs of `points` inside the box `x × y`: a curve drawn clipped instead of along the plot's edge.
pub fn runs_inside(points: &[(f64, f64)], x: (f64, f64), y: (f64, f64)) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
    for &(a, b) in points {
        if (x.0..=x.1).contains(&a) && (y.0..=y.1).contains(&b) {
            if let Some(r) = runs.last_mut() {
                r.push((a, b));
            }
        } else if runs.last().is_some_and(|r| !r.is_empty()) {
            runs.push(Vec::new());
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

/// `calib lidar-camera --overlay`: the LiDAR edges over the image before (left) and after (right) calibration,
/// coloured by residual, with the colour scale.
pub fn calib_overlay(path: &Path, o: &calib::overlay::Overlay) -> Result<()> {
    use calib::overlay::Score;
    // Residuals beyond this are all "far": the scale resolves the near ones.
    const MAX_PX: f64 = 10.0;
    let (iw, ih) = o.background.dimensions();
    // Each half shows the image at up to 760 px wide (small images are enlarged to 560).
    let scale = (760.0 / f64::from(iw)).min(1.5).max(560.0 / f64::from(iw));
    let (pw, ph) = ((f64::from(iw) * scale) as u32 + 80, (f64::from(ih) * scale) as u32 + 95);
    let (bar_w, legend_h) = (150u32, 44u32);
    let size = (2 * pw + bar_w, ph + legend_h + 50);
    let dot = if iw * ih > 1_000_000 { 2 } else { 3 };
    draw_png(path, size, |root| {
        let body = title(&root.margin(8, 0, 0, 0), "LiDAR edges on the camera image, before and after calibration")?;
        let (legend_area, body) = body.split_vertically(legend_h);
        let entries = [
            (Mark::Line(RGBColor(40, 90, 255), 2), "image edges"),
            (
                Mark::Dot(residual_colour(0.0)),
                "LiDAR edge point, coloured by its distance to the nearest image edge (red: 10 px or more)",
            ),
        ];
        legend(&legend_area, &entries)?;
        let (left, rest) = body.split_horizontally(pw);
        let (right, bar) = rest.split_horizontally(pw);
        for (area, name, pts) in [(&left, "before", &o.before), (&right, "after", &o.after)] {
            let s = Score::of(pts);
            let caption = format!(
                "{name}: median {:.1} px, {:.0} % within {} px ({} points)",
                s.median_px,
                s.near * 100.0,
                Score::NEAR_PX,
                s.points
            );
            let mut chart = image_chart(area, &caption, &o.background)?;
            chart
                .draw_series(pts.iter().map(|p| {
                    let c = residual_colour(f64::from(p.residual_px) / MAX_PX);
                    Circle::new((f64::from(p.uv[0]), f64::from(p.uv[1])), dot, c.filled())
                }))
                .map_err(err)?;
        }
        let bar = bar.margin(40, 40, 10, 10);
        colour_bar(&bar, "residual [px]", (0.0, MAX_PX), &|t| residual_colour(t))?;
        Ok(())
    })
}
