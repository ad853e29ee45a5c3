//! Plots drawn by plotters, each twice by the same drawing code: as SVG for the page (its text
//! is SVG `<text>`, laid out by the browser) and as PNG for the file beside it (its text
//! rasterised by ab_glyph from Noto Sans, embedded in the binary by `ttf-noto-sans`, so no
//! system font or font library is needed). Colours of value maps follow the calibration
//! report's ramp ([`parallax_calib::report::ramp_rgb`]), so a map here and its PNG in
//! `report/` read the same.

use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::ReportError;

/// Font family of every label: the browser picks its own sans-serif for the SVG; the PNG
/// uses the embedded font registered under this name ([`ensure_font`]).
const FONT: &str = "sans-serif";

/// One plot in both formats.
#[derive(Clone, Debug)]
pub struct Plot {
    pub title: String,
    /// An `<svg>` element (with its `xmlns`, so it is also a standalone `.svg` file).
    pub svg: String,
    /// The same plot as an 8-bit RGB PNG of `size`.
    pub png: Vec<u8>,
    /// Width and height, px.
    pub size: (u32, u32),
}

/// A plot's drawing code, run once per backend by [`render`].
trait Draw {
    fn title(&self) -> &str;
    fn size(&self) -> (u32, u32);
    /// Draws on `root` (already white); `present` is [`render`]'s.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError>;
}

/// Registers the embedded font under [`FONT`] once. Plotters' ab_glyph text layer looks fonts
/// up by family name for both backends (the SVG's label areas are sized from its metrics), so
/// every plot needs it.
fn ensure_font() -> Result<(), ReportError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, ttf_noto_sans::REGULAR).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(ReportError::Plot {
            title: String::new(),
            what: "the embedded Noto Sans font does not parse".into(),
        })
    }
}

/// Draws `d` as SVG and as PNG.
fn render(d: &impl Draw) -> Result<Plot, ReportError> {
    ensure_font()?;
    let size = d.size();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(perr(d.title()))?;
        d.draw(&root)?;
        root.present().map_err(perr(d.title()))?;
    }
    let mut rgb = vec![255u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(perr(d.title()))?;
        d.draw(&root)?;
        root.present().map_err(perr(d.title()))?;
    }
    let png = crate::img::Rgb {
        width: size.0,
        height: size.1,
        data: rgb,
    }
    .to_png()?;
    Ok(Plot {
        title: d.title().to_string(),
        svg,
        png,
        size,
    })
}

pub const BLUE_C: RGBColor = RGBColor(31, 111, 235);
pub const ORANGE_C: RGBColor = RGBColor(230, 126, 34);
pub const GREEN_C: RGBColor = RGBColor(46, 160, 67);
pub const RED_C: RGBColor = RGBColor(207, 34, 46);
pub const GREY_C: RGBColor = RGBColor(130, 138, 148);
pub const PURPLE_C: RGBColor = RGBColor(130, 80, 223);
/// Series colours in order.
pub const PALETTE: [RGBColor; 8] = [
    BLUE_C,
    ORANGE_C,
    GREEN_C,
    RED_C,
    PURPLE_C,
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    GREY_C,
];

fn perr<E: std::fmt::Display>(title: &str) -> impl Fn(E) -> ReportError + '_ {
    move |e| ReportError::Plot {
        title: title.to_string(),
        what: e.to_string(),
    }
}

fn ramp(t: f64) -> RGBColor {
    let c = parallax_calib::report::ramp_rgb(t);
    RGBColor(c[0], c[1], c[2])
}

/// Finite (min, max) of `v`, widened when flat; `None` when nothing is finite.
pub fn extent(v: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v.into_iter().filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if lo > hi {
        return None;
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        let pad = if hi == 0.0 { 1.0 } else { hi.abs() * 0.1 };
        return Some((lo - pad, hi + pad));
    }
    Some((lo, hi))
}

fn padded(r: (f64, f64), frac: f64) -> std::ops::Range<f64> {
    let p = (r.1 - r.0) * frac;
    (r.0 - p)..(r.1 + p)
}

/// One line of a [`line_chart`].
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    pub markers: bool,
}

/// A line chart.
#[derive(Clone, Debug)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Logarithmic y axis (non-positive values are left out).
    pub log_y: bool,
    /// Horizontal reference lines: (value, label).
    pub hlines: Vec<(f64, String)>,
    pub size: (u32, u32),
}

/// Draws a [`LineChart`].
pub fn line_chart(c: &LineChart) -> Result<Plot, ReportError> {
    render(c)
}

impl Draw for LineChart {
    fn title(&self) -> &str {
        &self.title
    }

    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let c = self;
        let e = perr(&c.title);
        let keep = |y: f64| y.is_finite() && (!c.log_y || y > 0.0);
        let xs = extent(c.series.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
        let ys = extent(
            c.series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.1))
                .chain(c.hlines.iter().map(|h| h.0))
                .filter(|&y| keep(y)),
        );
        let (Some(xr), Some(yr)) = (xs, ys) else {
            return Err(ReportError::Plot {
                title: c.title.clone(),
                what: "no finite points".into(),
            });
        };
        let mut b = ChartBuilder::on(root);
        b.caption(&c.title, (FONT, 16))
            .margin(10)
            .x_label_area_size(38)
            .y_label_area_size(62);
        let x_range = padded(xr, 0.02);
        if c.log_y {
            let y_range = (yr.0 / 1.5)..(yr.1 * 1.5);
            let mut ch = b
                .build_cartesian_2d(x_range.clone(), y_range.log_scale())
                .map_err(&e)?;
            ch.configure_mesh()
                .label_style((FONT, LABEL_PX))
                .axis_desc_style((FONT, LABEL_PX))
                .x_desc(&c.x_label)
                .y_desc(&c.y_label)
                .y_label_formatter(&|v| format!("{v:.3}"))
                .light_line_style(RGBColor(235, 238, 242))
                .draw()
                .map_err(&e)?;
            draw_lines(&mut ch, c, &keep, &e, x_range)?;
        } else {
            let mut ch = b
                .build_cartesian_2d(x_range.clone(), padded(yr, 0.06))
                .map_err(&e)?;
            ch.configure_mesh()
                .label_style((FONT, LABEL_PX))
                .axis_desc_style((FONT, LABEL_PX))
                .x_desc(&c.x_label)
                .y_desc(&c.y_label)
                .light_line_style(RGBColor(235, 238, 242))
                .draw()
                .map_err(&e)?;
            draw_lines(&mut ch, c, &keep, &e, x_range)?;
        }
        Ok(())
    }
}

fn draw_lines<'a, DB, Y>(
    ch: &mut ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, Y>>,
    c: &LineChart,
    keep: &dyn Fn(f64) -> bool,
    e: &dyn Fn(DrawingAreaErrorKind<DB::ErrorType>) -> ReportError,
    x_range: std::ops::Range<f64>,
) -> Result<(), ReportError>
where
    DB: DrawingBackend + 'a,
    Y: Ranged<ValueType = f64>,
{
    for (v, label) in &c.hlines {
        let col = GREY_C;
        ch.draw_series(LineSeries::new(
            vec![(x_range.start, *v), (x_range.end, *v)],
            col.stroke_width(1),
        ))
        .map_err(e)?
        .label(label.clone())
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(1)));
    }
    for s in &c.series {
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|p| p.0.is_finite() && keep(p.1))
            .collect();
        let col = s.color;
        ch.draw_series(LineSeries::new(pts.clone(), col.stroke_width(2)))
            .map_err(e)?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(2)));
        if s.markers {
            ch.draw_series(pts.iter().map(|&p| Circle::new(p, 3, col.filled())))
                .map_err(e)?;
        }
    }
    ch.configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(200, 205, 210))
        .label_font((FONT, 12))
        .draw()
        .map_err(e)?;
    Ok(())
}

/// A histogram of `values` over `bins` equal bins.
pub fn histogram(
    title: &str,
    x_label: &str,
    values: &[f64],
    bins: usize,
    color: RGBColor,
    size: (u32, u32),
) -> Result<Plot, ReportError> {
    render(&Histogram {
        title,
        x_label,
        values,
        bins,
        color,
        size,
    })
}

struct Histogram<'a> {
    title: &'a str,
    x_label: &'a str,
    values: &'a [f64],
    bins: usize,
    color: RGBColor,
    size: (u32, u32),
}

impl Draw for Histogram<'_> {
    fn title(&self) -> &str {
        self.title
    }

    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let Histogram {
            title,
            x_label,
            values,
            bins,
            color,
            ..
        } = *self;
        let e = perr(title);
        let Some((lo, hi)) = extent(values.iter().copied()) else {
            return Err(ReportError::Plot {
                title: title.into(),
                what: "no finite values".into(),
            });
        };
        let bins = bins.max(1);
        let w = (hi - lo) / bins as f64;
        let mut counts = vec![0usize; bins];
        for &v in values.iter().filter(|v| v.is_finite()) {
            counts[(((v - lo) / w) as usize).min(bins - 1)] += 1;
        }
        let top = counts.iter().copied().max().unwrap_or(1) as f64;
        let mut ch = ChartBuilder::on(root)
            .caption(title, (FONT, 16))
            .margin(10)
            .x_label_area_size(38)
            .y_label_area_size(50)
            .build_cartesian_2d(lo..hi, 0.0..top * 1.08)
            .map_err(&e)?;
        ch.configure_mesh()
            .label_style((FONT, LABEL_PX))
            .axis_desc_style((FONT, LABEL_PX))
            .x_desc(x_label)
            .y_desc("count")
            .light_line_style(RGBColor(235, 238, 242))
            .draw()
            .map_err(&e)?;
        ch.draw_series(counts.iter().enumerate().map(|(i, &n)| {
            let x0 = lo + i as f64 * w;
            Rectangle::new([(x0, 0.0), (x0 + w, n as f64)], color.mix(0.85).filled())
        }))
        .map_err(&e)?;
        Ok(())
    }
}

/// A value map over an image (grid cells centred on `linspace(0, W−1)` × `linspace(0, H−1)`,
/// as the calibration maps are), with its colour scale and unit. `None` cells are grey.
pub struct HeatMap<'a> {
    pub title: &'a str,
    pub grid: &'a [Vec<Option<f64>>],
    pub image_w: f64,
    pub image_h: f64,
    pub min: f64,
    pub max: f64,
    pub unit: &'a str,
    pub width_px: u32,
}

/// Size of tick labels and axis descriptions where plotters' area-relative default would be
/// too small to read, px.
const LABEL_PX: u32 = 11;

/// Width of the colour bar beside a map, px.
const COLOUR_BAR_W: u32 = 96;

/// Size of a map of an image `image_w × image_h` with its colour bar, `width_px` wide in all
/// (the map's axes keep the image's aspect).
fn map_size(width_px: u32, image_w: f64, image_h: f64) -> (u32, u32) {
    let plot_w = width_px.saturating_sub(COLOUR_BAR_W).max(120);
    let plot_h = ((plot_w - 60) as f64 * image_h / image_w) as u32 + 70;
    (plot_w + COLOUR_BAR_W, plot_h)
}

/// Draws a [`HeatMap`] with a colour bar.
pub fn heat_map(h: &HeatMap) -> Result<Plot, ReportError> {
    render(h)
}

impl Draw for HeatMap<'_> {
    fn title(&self) -> &str {
        self.title
    }

    fn size(&self) -> (u32, u32) {
        map_size(self.width_px, self.image_w, self.image_h)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let h = self;
        let e = perr(h.title);
        let gh = h.grid.len();
        let gw = h.grid.first().map_or(0, |r| r.len());
        if gw < 2 || gh < 2 {
            return Err(ReportError::Plot {
                title: h.title.into(),
                what: format!("grid {gw}x{gh} is smaller than 2x2"),
            });
        }
        let (left, right) = root.split_horizontally(self.size().0 - COLOUR_BAR_W);
        let mut ch = ChartBuilder::on(&left)
            .caption(h.title, (FONT, 15))
            .margin(6)
            .x_label_area_size(24)
            .y_label_area_size(44)
            .build_cartesian_2d(0.0..h.image_w, h.image_h..0.0)
            .map_err(&e)?;
        ch.configure_mesh()
            .label_style((FONT, LABEL_PX))
            .axis_desc_style((FONT, LABEL_PX))
            .disable_mesh()
            .x_labels(5)
            .y_labels(5)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()
            .map_err(&e)?;
        let du = (h.image_w - 1.0) / (gw - 1) as f64;
        let dv = (h.image_h - 1.0) / (gh - 1) as f64;
        let span = if h.max > h.min { h.max - h.min } else { 1.0 };
        let mut rects = Vec::with_capacity(gw * gh);
        for (j, row) in h.grid.iter().enumerate() {
            for (i, v) in row.iter().enumerate() {
                let x0 = ((i as f64 - 0.5) * du).max(0.0);
                let x1 = ((i as f64 + 0.5) * du).min(h.image_w);
                let y0 = ((j as f64 - 0.5) * dv).max(0.0);
                let y1 = ((j as f64 + 0.5) * dv).min(h.image_h);
                let col = match v {
                    Some(v) if v.is_finite() => ramp((v - h.min) / span),
                    _ => RGBColor(96, 96, 96),
                };
                rects.push(Rectangle::new([(x0, y0), (x1, y1)], col.filled()));
            }
        }
        ch.draw_series(rects).map_err(&e)?;
        colour_bar(&right, h.min, h.max, h.unit, &e)?;
        Ok(())
    }
}

fn colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    min: f64,
    max: f64,
    unit: &str,
    e: &dyn Fn(DrawingAreaErrorKind<DB::ErrorType>) -> ReportError,
) -> Result<(), ReportError> {
    let hi = if max > min { max } else { min + 1.0 };
    let mut ch = ChartBuilder::on(area)
        .margin_top(30)
        .margin_bottom(30)
        .margin_right(4)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..1.0, min..hi)
        .map_err(e)?;
    ch.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_label_formatter(&|v| format_sig(*v))
        // Explicit sizes: plotters' defaults scale with the area, and this one is narrow
        // (its tick labels came out 3 px high).
        .y_label_style((FONT, LABEL_PX))
        .y_desc(unit)
        .axis_desc_style((FONT, LABEL_PX))
        .draw()
        .map_err(e)?;
    const STEPS: usize = 64;
    let d = (hi - min) / STEPS as f64;
    ch.draw_series((0..STEPS).map(|k| {
        let y0 = min + k as f64 * d;
        Rectangle::new(
            [(0.0, y0), (1.0, y0 + d)],
            ramp((k as f64 + 0.5) / STEPS as f64).filled(),
        )
    }))
    .map_err(e)?;
    Ok(())
}

/// A number with 3 significant digits, scientific when tiny or huge.
pub fn format_sig(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// One residual arrow: image position (px) and residual (px).
#[derive(Clone, Copy, Debug)]
pub struct Arrow {
    pub u: f64,
    pub v: f64,
    pub du: f64,
    pub dv: f64,
}

#[allow(clippy::too_many_arguments)] // one figure's parameters, each named at the call
/// Residual vectors over the image, each drawn `scale` times its length and coloured by its
/// length on [0, `max_px`]; `outliers` (rejected corners) as red crosses.
pub fn vector_field(
    title: &str,
    image_w: f64,
    image_h: f64,
    arrows: &[Arrow],
    outliers: &[(f64, f64)],
    scale: f64,
    max_px: f64,
    width_px: u32,
) -> Result<Plot, ReportError> {
    render(&VectorField {
        title,
        image_w,
        image_h,
        arrows,
        outliers,
        scale,
        max_px,
        width_px,
    })
}

struct VectorField<'a> {
    title: &'a str,
    image_w: f64,
    image_h: f64,
    arrows: &'a [Arrow],
    outliers: &'a [(f64, f64)],
    scale: f64,
    max_px: f64,
    width_px: u32,
}

impl Draw for VectorField<'_> {
    fn title(&self) -> &str {
        self.title
    }

    fn size(&self) -> (u32, u32) {
        map_size(self.width_px, self.image_w, self.image_h)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let VectorField {
            title,
            image_w,
            image_h,
            arrows,
            outliers,
            scale,
            max_px,
            ..
        } = *self;
        let e = perr(title);
        let (left, right) = root.split_horizontally(self.size().0 - COLOUR_BAR_W);
        let mut ch = ChartBuilder::on(&left)
            .caption(title, (FONT, 15))
            .margin(6)
            .x_label_area_size(24)
            .y_label_area_size(44)
            .build_cartesian_2d(0.0..image_w, image_h..0.0)
            .map_err(&e)?;
        ch.configure_mesh()
            .label_style((FONT, LABEL_PX))
            .axis_desc_style((FONT, LABEL_PX))
            .light_line_style(RGBColor(240, 242, 245))
            .x_labels(5)
            .y_labels(5)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()
            .map_err(&e)?;
        let mx = if max_px > 0.0 { max_px } else { 1.0 };
        ch.draw_series(arrows.iter().map(|a| {
            let len = a.du.hypot(a.dv);
            let col = ramp(len / mx);
            PathElement::new(
                vec![(a.u, a.v), (a.u + scale * a.du, a.v + scale * a.dv)],
                col.stroke_width(1),
            )
        }))
        .map_err(&e)?;
        ch.draw_series(
            arrows
                .iter()
                .map(|a| Circle::new((a.u, a.v), 1, ramp(a.du.hypot(a.dv) / mx).filled())),
        )
        .map_err(&e)?;
        ch.draw_series(
            outliers
                .iter()
                .map(|&(u, v)| Cross::new((u, v), 4, RED_C.stroke_width(2))),
        )
        .map_err(&e)?;
        colour_bar(&right, 0.0, mx, "|residual| px", &e)?;
        Ok(())
    }
}

/// Frame status in a [`timeline`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum FrameStatus {
    Ok = 0,
    /// Stored but flagged (corrupt, error, incomplete).
    Flagged = 1,
    /// Not in the frameset (dropped).
    Missing = 2,
}

/// Height of a [`timeline`] of `cameras` rows, px.
fn timeline_height(cameras: usize) -> u32 {
    70 + 22 * cameras as u32 + 40
}

/// Framesets over time per camera: one cell per (time bin, camera), coloured by the worst
/// status in it.
pub fn timeline(
    title: &str,
    cameras: &[String],
    times_s: &[f64],
    status: &[Vec<FrameStatus>],
    width_px: u32,
) -> Result<Plot, ReportError> {
    render(&Timeline {
        title,
        cameras,
        times_s,
        status,
        width_px,
    })
}

struct Timeline<'a> {
    title: &'a str,
    cameras: &'a [String],
    times_s: &'a [f64],
    status: &'a [Vec<FrameStatus>],
    width_px: u32,
}

impl Draw for Timeline<'_> {
    fn title(&self) -> &str {
        self.title
    }

    fn size(&self) -> (u32, u32) {
        (self.width_px, timeline_height(self.cameras.len()))
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let Timeline {
            title,
            cameras,
            times_s,
            status,
            ..
        } = *self;
        let e = perr(title);
        let Some((t0, t1)) = extent(times_s.iter().copied()) else {
            return Err(ReportError::Plot {
                title: title.into(),
                what: "no framesets".into(),
            });
        };
        // At most this many cells per camera: beyond, a cell is a time bin of several framesets.
        const MAX_BINS: usize = 400;
        let n = times_s.len();
        let bins = n.clamp(1, MAX_BINS);
        let dt = (t1 - t0) / bins as f64;
        let mut cell = vec![vec![None::<FrameStatus>; bins]; cameras.len()];
        for (k, &t) in times_s.iter().enumerate() {
            let b = (((t - t0) / dt) as usize).min(bins - 1);
            for (c, s) in status[k].iter().enumerate().take(cameras.len()) {
                let old = cell[c][b];
                cell[c][b] = Some(old.map_or(*s, |o| o.max(*s)));
            }
        }
        let names = cameras.to_vec();
        let mut ch = ChartBuilder::on(root)
            .caption(title, (FONT, 16))
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(70)
            .build_cartesian_2d(t0..t1 + dt, -0.5..cameras.len() as f64 - 0.5)
            .map_err(&e)?;
        ch.configure_mesh()
            .label_style((FONT, LABEL_PX))
            .axis_desc_style((FONT, LABEL_PX))
            .disable_y_mesh()
            .y_labels(cameras.len().max(1))
            .y_label_formatter(&|v| {
                let i = v.round();
                if (v - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .x_desc("time since the first frameset, s")
            .light_line_style(RGBColor(240, 242, 245))
            .draw()
            .map_err(&e)?;
        let mut rects = Vec::new();
        for (c, row) in cell.iter().enumerate() {
            for (b, s) in row.iter().enumerate() {
                let Some(s) = s else { continue };
                let col = match s {
                    FrameStatus::Ok => GREEN_C,
                    FrameStatus::Flagged => ORANGE_C,
                    FrameStatus::Missing => RED_C,
                };
                let x0 = t0 + b as f64 * dt;
                rects.push(Rectangle::new(
                    [(x0, c as f64 - 0.38), (x0 + dt * 0.92, c as f64 + 0.38)],
                    col.filled(),
                ));
            }
        }
        ch.draw_series(rects).map_err(&e)?;
        for (k, (label, col)) in [
            ("complete", GREEN_C),
            ("stored, flagged", ORANGE_C),
            ("dropped (missing)", RED_C),
        ]
        .into_iter()
        .enumerate()
        {
            ch.draw_series(std::iter::once(Rectangle::new(
                [(t0, -10.0), (t0, -10.0)],
                col.filled(),
            )))
            .map_err(&e)?
            .label(label)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], col.filled()));
            let _ = k;
        }
        ch.configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(200, 205, 210))
            .label_font((FONT, 11))
            .draw()
            .map_err(&e)?;
        Ok(())
    }
}

/// A camera in the rig frame for [`poses_3d`].
#[derive(Clone, Debug)]
pub struct CameraGlyph {
    pub label: String,
    /// Centre and the four far corners of its frustum, rig frame, metres.
    pub centre: [f64; 3],
    pub corners: [[f64; 3]; 4],
    /// The nominal centre (rig file), when known.
    pub nominal: Option<[f64; 3]>,
    pub within_tolerance: Option<bool>,
}

/// Camera frusta in 3-D (a fixed oblique projection; rig frame, y down as in the cameras),
/// nominal centres as grey crosses, cameras outside tolerance in red.
pub fn poses_3d(title: &str, cams: &[CameraGlyph], size: (u32, u32)) -> Result<Plot, ReportError> {
    render(&Poses3d { title, cams, size })
}

struct Poses3d<'a> {
    title: &'a str,
    cams: &'a [CameraGlyph],
    size: (u32, u32),
}

impl Draw for Poses3d<'_> {
    fn title(&self) -> &str {
        self.title
    }

    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let Poses3d { title, cams, .. } = *self;
        let e = perr(title);
        let all = || {
            cams.iter()
                .flat_map(|c| std::iter::once(c.centre).chain(c.corners).chain(c.nominal))
        };
        let r = |k: usize| extent(all().map(|p| p[k])).unwrap_or((-1.0, 1.0));
        let (xr, yr, zr) = (r(0), r(1), r(2));
        let half = [xr, yr, zr]
            .iter()
            .map(|r| 0.5 * (r.1 - r.0))
            .fold(0.0, f64::max)
            * 1.1;
        let mid = |r: (f64, f64)| 0.5 * (r.0 + r.1);
        let (mx, my, mz) = (mid(xr), mid(yr), mid(zr));
        // Plotters' 3-D y axis points up; the rig's y points down: plot (x, z, −y).
        let mut ch = ChartBuilder::on(root)
            .caption(title, (FONT, 16))
            .margin(10)
            .build_cartesian_3d(
                (mx - half)..(mx + half),
                (-my - half)..(-my + half),
                (mz - half)..(mz + half),
            )
            .map_err(&e)?;
        ch.with_projection(|mut pb| {
            pb.yaw = 0.55;
            pb.pitch = 0.35;
            pb.scale = 0.85;
            pb.into_matrix()
        });
        ch.configure_axes()
            .light_grid_style(RGBColor(235, 238, 242))
            .max_light_lines(3)
            .label_style((FONT, 10))
            .x_formatter(&|v| format!("x {v:.2}"))
            .y_formatter(&|v| format!("−y {v:.2}"))
            .z_formatter(&|v| format!("z {v:.2}"))
            .draw()
            .map_err(&e)?;
        let p = |q: [f64; 3]| (q[0], -q[1], q[2]);
        for c in cams {
            let col = match c.within_tolerance {
                Some(false) => RED_C,
                _ => BLUE_C,
            };
            let mut lines = Vec::new();
            for k in 0..4 {
                lines.push(vec![p(c.centre), p(c.corners[k])]);
                lines.push(vec![p(c.corners[k]), p(c.corners[(k + 1) % 4])]);
            }
            ch.draw_series(
                lines
                    .into_iter()
                    .map(|l| PathElement::new(l, col.stroke_width(1))),
            )
            .map_err(&e)?;
            // Image top edge (corners 0→1) thicker: which way is up.
            ch.draw_series(std::iter::once(PathElement::new(
                vec![p(c.corners[0]), p(c.corners[1])],
                col.stroke_width(3),
            )))
            .map_err(&e)?;
            if let Some(n) = c.nominal {
                ch.draw_series(std::iter::once(Cross::new(p(n), 5, GREY_C.stroke_width(2))))
                    .map_err(&e)?;
            }
            ch.draw_series(std::iter::once(Text::new(
                c.label.clone(),
                p(c.centre),
                (FONT, 12).into_font().color(&col),
            )))
            .map_err(&e)?;
        }
        Ok(())
    }
}

/// Grouped bars per category, with an optional horizontal limit line (e.g. tolerance = 1).
pub fn bars(
    title: &str,
    y_label: &str,
    categories: &[String],
    groups: &[(String, Vec<f64>, RGBColor)],
    limit: Option<(f64, &str)>,
    size: (u32, u32),
) -> Result<Plot, ReportError> {
    render(&Bars {
        title,
        y_label,
        categories,
        groups,
        limit,
        size,
    })
}

struct Bars<'a> {
    title: &'a str,
    y_label: &'a str,
    categories: &'a [String],
    groups: &'a [(String, Vec<f64>, RGBColor)],
    limit: Option<(f64, &'a str)>,
    size: (u32, u32),
}

impl Draw for Bars<'_> {
    fn title(&self) -> &str {
        self.title
    }

    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let Bars {
            title,
            y_label,
            categories,
            groups,
            limit,
            ..
        } = *self;
        let e = perr(title);
        let top = groups
            .iter()
            .flat_map(|g| g.1.iter().copied())
            .chain(limit.map(|l| l.0))
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
            .max(f64::MIN_POSITIVE)
            * 1.12;
        let n = categories.len().max(1);
        let cats = categories.to_vec();
        let mut ch = ChartBuilder::on(root)
            .caption(title, (FONT, 16))
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(56)
            .build_cartesian_2d(-0.5..n as f64 - 0.5, 0.0..top)
            .map_err(&e)?;
        ch.configure_mesh()
            .label_style((FONT, LABEL_PX))
            .axis_desc_style((FONT, LABEL_PX))
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&|v| {
                let i = v.round();
                if (v - i).abs() < 1e-6 && i >= 0.0 {
                    cats.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(y_label)
            .light_line_style(RGBColor(235, 238, 242))
            .draw()
            .map_err(&e)?;
        let gw = 0.8 / groups.len().max(1) as f64;
        for (g, (label, vals, col)) in groups.iter().enumerate() {
            let col = *col;
            ch.draw_series(vals.iter().enumerate().filter(|(_, v)| v.is_finite()).map(
                |(i, &v)| {
                    let x0 = i as f64 - 0.4 + g as f64 * gw;
                    Rectangle::new([(x0, 0.0), (x0 + gw * 0.92, v)], col.filled())
                },
            ))
            .map_err(&e)?
            .label(label.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], col.filled()));
        }
        if let Some((v, label)) = limit {
            ch.draw_series(LineSeries::new(
                vec![(-0.5, v), (n as f64 - 0.5, v)],
                RED_C.stroke_width(1),
            ))
            .map_err(&e)?
            .label(label)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], RED_C.stroke_width(1)));
        }
        ch.configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(200, 205, 210))
            .label_font((FONT, 11))
            .draw()
            .map_err(&e)?;
        Ok(())
    }
}

/// One series of a [`curve_chart`].
#[derive(Clone, Debug)]
pub struct CurveSeries {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    /// A reference run: drawn dashed with hollow square markers, so it reads apart.
    pub reference: bool,
}

/// A speed/accuracy chart: series of (cost, accuracy) points, either axis logarithmic,
/// joined or as a scatter, reference series dashed.
#[derive(Clone, Debug)]
pub struct CurveChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<CurveSeries>,
    pub log_x: bool,
    pub log_y: bool,
    /// Points only (no lines joining them).
    pub scatter: bool,
    /// Horizontal lines: (value, label).
    pub hlines: Vec<(f64, String)>,
    pub size: (u32, u32),
}

/// Range of a log axis over `r` (positive), widened by half a decade-ish on each side.
fn log_range(r: (f64, f64)) -> std::ops::Range<f64> {
    (r.0 / 1.5)..(r.1 * 1.5)
}

/// Draws a [`CurveChart`]. Non-positive values on a log axis are left out; a chart with no
/// point left is an error.
pub fn curve_chart(c: &CurveChart) -> Result<Plot, ReportError> {
    render(c)
}

impl Draw for CurveChart {
    fn title(&self) -> &str {
        &self.title
    }

    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), ReportError> {
        let c = self;
        let e = perr(&c.title);
        let keep_x = |x: f64| x.is_finite() && (!c.log_x || x > 0.0);
        let keep_y = |y: f64| y.is_finite() && (!c.log_y || y > 0.0);
        let pts = || {
            c.series
                .iter()
                .flat_map(|s| s.points.iter().copied())
                .filter(|p| keep_x(p.0) && keep_y(p.1))
        };
        let xs = extent(pts().map(|p| p.0));
        let ys = extent(
            pts()
                .map(|p| p.1)
                .chain(c.hlines.iter().map(|h| h.0).filter(|&y| keep_y(y))),
        );
        let (Some(xr), Some(yr)) = (xs, ys) else {
            return Err(ReportError::Plot {
                title: c.title.clone(),
                what: "no finite points".into(),
            });
        };
        let mut b = ChartBuilder::on(root);
        b.caption(&c.title, (FONT, 15))
            .margin(10)
            .x_label_area_size(38)
            .y_label_area_size(62);
        let (xl, xh) = if c.log_x {
            let r = log_range(xr);
            (r.start, r.end)
        } else {
            let r = padded(xr, 0.05);
            (r.start, r.end)
        };
        let (yl, yh) = if c.log_y {
            let r = log_range(yr);
            (r.start, r.end)
        } else {
            let r = padded(yr, 0.08);
            (r.start, r.end)
        };
        macro_rules! draw {
            ($xr:expr, $yr:expr) => {{
                let mut ch = b.build_cartesian_2d($xr, $yr).map_err(&e)?;
                ch.configure_mesh()
                    .label_style((FONT, LABEL_PX))
                    .axis_desc_style((FONT, LABEL_PX))
                    .x_desc(&c.x_label)
                    .y_desc(&c.y_label)
                    .x_label_formatter(&|v| format_sig(*v))
                    .y_label_formatter(&|v| format_sig(*v))
                    .light_line_style(RGBColor(235, 238, 242))
                    .draw()
                    .map_err(&e)?;
                for (v, label) in c.hlines.iter().filter(|h| keep_y(h.0)) {
                    ch.draw_series(LineSeries::new(
                        vec![(xl, *v), (xh, *v)],
                        GREY_C.stroke_width(1),
                    ))
                    .map_err(&e)?
                    .label(label.clone())
                    .legend(|(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], GREY_C.stroke_width(1))
                    });
                }
                for s in &c.series {
                    let p: Vec<(f64, f64)> = s
                        .points
                        .iter()
                        .copied()
                        .filter(|p| keep_x(p.0) && keep_y(p.1))
                        .collect();
                    let col = s.color;
                    if s.reference {
                        if !c.scatter && p.len() > 1 {
                            ch.draw_series(DashedLineSeries::new(
                                p.clone(),
                                6,
                                4,
                                col.stroke_width(2),
                            ))
                            .map_err(&e)?;
                        }
                        ch.draw_series(p.iter().map(|&q| {
                            EmptyElement::at(q)
                                + Rectangle::new([(-5, -5), (5, 5)], col.stroke_width(2))
                        }))
                        .map_err(&e)?
                        .label(s.label.clone())
                        .legend(move |(x, y)| {
                            Rectangle::new([(x + 4, y - 5), (x + 14, y + 5)], col.stroke_width(2))
                        });
                    } else {
                        if !c.scatter && p.len() > 1 {
                            ch.draw_series(LineSeries::new(p.clone(), col.stroke_width(2)))
                                .map_err(&e)?;
                        }
                        ch.draw_series(p.iter().map(|&q| Circle::new(q, 4, col.filled())))
                            .map_err(&e)?
                            .label(s.label.clone())
                            .legend(move |(x, y)| Circle::new((x + 9, y), 4, col.filled()));
                    }
                }
                ch.configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .background_style(WHITE.mix(0.85))
                    .border_style(RGBColor(200, 205, 210))
                    .label_font((FONT, 11))
                    .draw()
                    .map_err(&e)?;
            }};
        }
        match (c.log_x, c.log_y) {
            (false, false) => draw!(xl..xh, yl..yh),
            (true, false) => draw!((xl..xh).log_scale(), yl..yh),
            (false, true) => draw!(xl..xh, (yl..yh).log_scale()),
            (true, true) => draw!((xl..xh).log_scale(), (yl..yh).log_scale()),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_are_svg_with_their_titles_and_reject_empty_data() {
        let s = line_chart(&LineChart {
            title: "PSNR & time".into(),
            x_label: "s".into(),
            y_label: "dB".into(),
            series: vec![Series {
                label: "held-out".into(),
                points: vec![(0.0, 10.0), (1.0, 20.0), (2.0, f64::NAN)],
                color: BLUE_C,
                markers: true,
            }],
            log_y: true,
            hlines: vec![(15.0, "goal".into())],
            size: (400, 300),
        })
        .unwrap()
        .svg;
        assert!(
            s.starts_with("<svg") && s.contains("PSNR &amp; time"),
            "{}",
            &s[..200]
        );
        let empty = line_chart(&LineChart {
            title: "e".into(),
            x_label: String::new(),
            y_label: String::new(),
            series: vec![],
            log_y: false,
            hlines: vec![],
            size: (100, 100),
        });
        assert!(empty.unwrap_err().to_string().contains("no finite points"));
        let g = vec![vec![Some(0.0), Some(1.0)], vec![None, Some(0.5)]];
        let h = heat_map(&HeatMap {
            title: "σ",
            grid: &g,
            image_w: 640.0,
            image_h: 480.0,
            min: 0.0,
            max: 1.0,
            unit: "px",
            width_px: 400,
        })
        .unwrap()
        .svg;
        // The lowest cell is the ramp's low end, the grey one has no value.
        let lo = parallax_calib::report::ramp_rgb(0.0);
        assert!(
            h.contains(&format!("#{:02X}{:02X}{:02X}", lo[0], lo[1], lo[2])),
            "low colour"
        );
        assert!(h.contains("#606060"), "no-value grey");
        assert!(histogram("h", "x", &[f64::NAN], 4, BLUE_C, (100, 100)).is_err());
    }

    #[test]
    fn curve_chart_draws_log_axes_and_reference_and_drops_non_positive() {
        let chart = |log_x, log_y, pts: Vec<(f64, f64)>| CurveChart {
            title: "trade".into(),
            x_label: "s".into(),
            y_label: "px".into(),
            series: vec![
                CurveSeries {
                    label: "ours".into(),
                    points: pts,
                    color: BLUE_C,
                    reference: false,
                },
                CurveSeries {
                    label: "mrcal (reference)".into(),
                    points: vec![(0.5, 0.2), (0.8, 0.1)],
                    color: GREY_C,
                    reference: true,
                },
            ],
            log_x,
            log_y,
            scatter: false,
            hlines: vec![(0.15, "goal".into())],
            size: (400, 300),
        };
        for (lx, ly) in [(false, false), (true, false), (false, true), (true, true)] {
            let s = curve_chart(&chart(lx, ly, vec![(0.1, 0.3), (1.0, 0.05), (0.0, -1.0)]))
                .unwrap()
                .svg;
            assert!(
                s.starts_with("<svg") && s.contains("mrcal (reference)"),
                "log {lx} {ly}"
            );
            // The reference is dashed: plotters draws a dashed path as one short line per
            // dash, many more than the one line of the plain series and the goal line.
            let lines = s.matches("<polyline").count() + s.matches("<line").count();
            assert!(
                lines > 6,
                "log {lx} {ly}: {lines} lines: no dashed reference?"
            );
        }
        // Only non-positive points on a log axis and a log line out of range: nothing to draw
        // for the series, the reference still is.
        let s = curve_chart(&chart(true, true, vec![(0.0, 1.0), (-1.0, 2.0)]))
            .unwrap()
            .svg;
        assert!(s.contains("ours"));
        let empty = CurveChart {
            series: vec![],
            hlines: vec![],
            ..chart(false, false, vec![])
        };
        assert!(curve_chart(&empty).is_err());
    }

    fn decode(png: &[u8]) -> (u32, u32, Vec<u8>) {
        let mut r = png::Decoder::new(std::io::Cursor::new(png))
            .read_info()
            .unwrap();
        let mut buf = vec![0u8; r.output_buffer_size()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    /// A pixel of text: the labels are black on white, antialiased.
    const DARK: u8 = 96;
    /// Rows from the top that hold only the caption (margin 10 + 16 px font).
    const CAPTION_ROWS: usize = 28;
    /// A 16-px caption of ten characters covers far more than this many dark pixels.
    const MIN_CAPTION_DARK_PX: usize = 40;

    #[test]
    fn png_is_the_same_plot_with_its_text_rasterised() {
        let chart = |title: &str| LineChart {
            title: title.into(),
            x_label: "training time, s".into(),
            y_label: "PSNR dB".into(),
            series: vec![Series {
                label: "held-out".into(),
                points: vec![(0.0, 10.0), (1.0, 20.0), (2.0, 24.0)],
                color: BLUE_C,
                markers: true,
            }],
            log_y: false,
            hlines: vec![],
            size: (420, 300),
        };
        let a = line_chart(&chart("PSNR σ µs −y")).unwrap();
        let b = line_chart(&chart("Other title")).unwrap();
        let (w, h, pa) = decode(&a.png);
        assert_eq!((w, h), a.size);
        assert_eq!(a.size, (420, 300));
        assert!(
            a.svg.contains("width=\"420\"") && a.svg.contains("height=\"300\""),
            "the SVG has the PNG's size"
        );
        let (_, _, pb) = decode(&b.png);
        let row = 3 * w as usize;
        let dark = |px: &[u8]| {
            px.chunks_exact(3)
                .filter(|p| p.iter().all(|&c| c < DARK))
                .count()
        };
        let caption_a = &pa[..CAPTION_ROWS * row];
        let caption_b = &pb[..CAPTION_ROWS * row];
        let n = dark(caption_a);
        assert!(
            n >= MIN_CAPTION_DARK_PX,
            "caption band has {n} dark pixels (< {MIN_CAPTION_DARK_PX}): no text in the PNG?"
        );
        // Only the caption differs: the two titles are drawn, the rest is the same plot.
        assert_ne!(caption_a, caption_b, "two titles rasterise the same");
        // Axis labels and tick numbers are text too.
        assert!(
            dark(&pa[CAPTION_ROWS * row..]) > MIN_CAPTION_DARK_PX,
            "no axis text in the PNG"
        );
        // The series is drawn in its colour in the PNG as in the SVG.
        assert!(pa
            .chunks_exact(3)
            .any(|p| p == [BLUE_C.0, BLUE_C.1, BLUE_C.2]));
        assert!(a.svg.contains("#1F6FEB"));
    }

    #[test]
    fn the_embedded_font_has_every_character_the_plots_use() {
        use ab_glyph::Font as _;
        let font = ab_glyph::FontRef::try_from_slice(ttf_noto_sans::REGULAR).unwrap();
        // Every non-ASCII character of the report's plot labels and titles and of the bench
        // curves' labels (src/cli/bench*.rs), and what numbers use (a missing glyph would
        // rasterise as an empty box).
        for c in "σµ×−–—…→≤≥°±²·ΔχabcXYZ0123456789%()|/.,:;-+".chars() {
            assert_ne!(
                font.glyph_id(c).0,
                0,
                "no glyph for {c:?} (U+{:04X})",
                c as u32
            );
        }
    }

    /// Smallest readable label, px: plotters sizes unstyled labels by the area, which in a
    /// narrow area (a colour bar) gives unreadable text.
    const MIN_TEXT_PX: f64 = 8.0;

    #[test]
    fn every_chart_kind_draws_readable_text_in_both_formats() {
        let grid = vec![vec![Some(0.0), Some(0.5), Some(1.0)]; 3];
        let heat = HeatMap {
            title: "σ map",
            grid: &grid,
            image_w: 640.0,
            image_h: 480.0,
            min: 0.0,
            max: 0.03,
            unit: "σ px",
            width_px: 380,
        };
        let arrows = [Arrow {
            u: 100.0,
            v: 100.0,
            du: 0.1,
            dv: -0.2,
        }];
        let glyph = CameraGlyph {
            label: "0".into(),
            centre: [0.0; 3],
            corners: [
                [-0.1, -0.1, 0.2],
                [0.1, -0.1, 0.2],
                [0.1, 0.1, 0.2],
                [-0.1, 0.1, 0.2],
            ],
            nominal: Some([0.001, 0.0, 0.0]),
            within_tolerance: Some(true),
        };
        let cams = ["c0".to_string(), "c1".to_string()];
        let status = vec![vec![FrameStatus::Ok, FrameStatus::Missing]; 3];
        let plots = [
            histogram("skew", "ms", &[0.1, 0.2, 0.2, 0.4], 4, BLUE_C, (400, 300)).unwrap(),
            heat_map(&heat).unwrap(),
            vector_field(
                "vectors",
                640.0,
                480.0,
                &arrows,
                &[(5.0, 5.0)],
                100.0,
                0.3,
                380,
            )
            .unwrap(),
            timeline("framesets", &cams, &[0.0, 0.1, 0.2], &status, 600).unwrap(),
            poses_3d("poses", &[glyph], (500, 400)).unwrap(),
            bars(
                "pose / tol",
                "fraction",
                &cams,
                &[("rotation".into(), vec![0.2, 1.3], BLUE_C)],
                Some((1.0, "tolerance")),
                (400, 300),
            )
            .unwrap(),
        ];
        for p in &plots {
            let (w, h, px) = decode(&p.png);
            assert_eq!((w, h), p.size, "{}: PNG size", p.title);
            assert!(
                p.svg.contains(&format!("width=\"{w}\"")),
                "{}: SVG size",
                p.title
            );
            assert!(
                px.chunks_exact(3).any(|q| q.iter().all(|&c| c < DARK)),
                "{}: no text in the PNG",
                p.title
            );
            let sizes: Vec<f64> = p
                .svg
                .split("font-size=\"")
                .skip(1)
                .filter_map(|t| t.split('"').next()?.parse().ok())
                .collect();
            assert!(!sizes.is_empty(), "{}: no text in the SVG", p.title);
            let min = sizes.iter().copied().fold(f64::INFINITY, f64::min);
            assert!(
                min >= MIN_TEXT_PX,
                "{}: a label {min} px high (< {MIN_TEXT_PX} px)",
                p.title
            );
        }
        // The colour bar's numbers are there, at a readable size.
        assert!(plots[1].svg.contains(">0.030<") || plots[1].svg.contains("0.030"));
    }
}
