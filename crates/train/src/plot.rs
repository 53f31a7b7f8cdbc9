//! Loss curves as PNG line plots, drawn in pure Rust: plotters on an in-memory RGB bitmap, text in
//! the embedded DejaVu Sans (no system font libraries), encoded by `png` and written atomically.
//!
//! Two defects of plotters 0.3.7's bitmap drawing are worked around by `Canvas`, a thin wrapper of
//! `BitMapBackend`: its ab_glyph text drops each glyph's side bearing (uneven letter spacing, "acti on"),
//! and a line wider than 1 px is filled as one polygon, which leaves holes wherever a noisy curve
//! crosses itself.

use std::error::Error;
use std::fs::{self, File};
use std::io::{self, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, ScaleFont};
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters_backend::{BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind};

/// Width of the image in pixels.
pub const PLOT_WIDTH: u32 = 900;
/// Height of the image in pixels.
pub const PLOT_HEIGHT: u32 = 540;

/// The family name the embedded font is registered under; plotters' default text family.
const FONT: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");

/// Tableau-10 colours; series past the tenth get golden-ratio hues.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// One named curve: (step, value) points.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series named `name`.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self { name: name.into(), points }
    }
}

/// Why a plot could not be written; each names the target path.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Drawing into the in-memory bitmap failed (the embedded font included).
    #[error("{path}: cannot draw plot: {message}")]
    Render { path: PathBuf, message: String },
    /// PNG encoding failed.
    #[error("{path}: cannot encode PNG: {error}")]
    Encode { path: PathBuf, error: png::EncodingError },
    /// Writing the temporary file or renaming it over `path` failed.
    #[error("{path}: cannot write plot: {error}")]
    Io { path: PathBuf, error: io::Error },
}

/// Writes a line plot of `series` as a 900x540 PNG at `path`, atomically (`<path>.tmp`, then rename).
///
/// x is the training step; y is log-scaled when every value is > 0 and they span more than 10x,
/// linear otherwise. Non-finite points (and any coordinate beyond 1e300 in size) and empty series are
/// skipped; with no points at all the image shows the title and "no data yet".
pub fn write_loss_plot(path: &Path, title: &str, y_label: &str, series: &[Series]) -> Result<(), PlotError> {
    write_line_plot(path, title, "step", y_label, series)
}

/// [`write_loss_plot`] with another quantity than the training step on x (seconds, say).
pub fn write_line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), PlotError> {
    let rgb = render(title, x_label, y_label, series)
        .map_err(|e| PlotError::Render { path: path.to_path_buf(), message: e.to_string() })?;
    let png = encode_png(&rgb).map_err(|error| PlotError::Encode { path: path.to_path_buf(), error })?;
    write_atomically(path, &png).map_err(|error| PlotError::Io { path: path.to_path_buf(), error })
}

type DrawResult<T> = Result<T, Box<dyn Error>>;

/// A series' plottable points with its colour, fixed by its position in the input.
struct Curve<'a> {
    name: &'a str,
    colour: RGBColor,
    points: Vec<(f64, f64)>,
}

/// The embedded font, parsed once; also registered once with plotters, whose text layout uses it.
fn font() -> Option<&'static FontRef<'static>> {
    static PARSED: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    PARSED
        .get_or_init(|| {
            let registered = plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok();
            FontRef::try_from_slice(FONT_BYTES).ok().filter(|_| registered)
        })
        .as_ref()
}

/// Draws the plot into an RGB buffer of `PLOT_WIDTH` x `PLOT_HEIGHT`.
fn render(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> DrawResult<Vec<u8>> {
    let font = font().ok_or("the embedded font DejaVuSans.ttf could not be parsed")?;
    let curves: Vec<Curve> = series
        .iter()
        .enumerate()
        .map(|(i, s)| Curve {
            name: &s.name,
            colour: colour(i),
            points: s.points.iter().copied().filter(|&(x, y)| plottable(x) && plottable(y)).collect(),
        })
        .filter(|c| !c.points.is_empty())
        .collect();

    let mut rgb = vec![255u8; PLOT_WIDTH as usize * PLOT_HEIGHT as usize * 3];
    {
        let bitmap = BitMapBackend::with_buffer(&mut rgb, (PLOT_WIDTH, PLOT_HEIGHT));
        let root = Canvas { inner: bitmap, font }.into_drawing_area();
        root.fill(&WHITE)?;
        match bounds(&curves) {
            None => draw_empty(&root, title)?,
            // All positive (and not absurdly small, which would overflow the decade count): log scale.
            Some((x, (lo, hi))) if lo >= 1e-300 && hi / lo > 10.0 => {
                let (lo, hi) = (lo / 1.15, hi * 1.15);
                let (bold, light) = log_ticks(lo, hi);
                let y = (lo..hi).log_scale().with_key_points(bold).with_light_points(light);
                let y_frac = |v: f64| (v / lo).ln() / (hi / lo).ln();
                let plot = Plot { title, x_label, y_label, curves: &curves, x };
                plot.draw(&root, y, &|v| fmt_log_tick(*v), &y_frac)?;
            }
            Some((x, (lo, hi))) => {
                let y = pad_linear(lo, hi);
                let axis = y.clone();
                let y_frac = |v: f64| (v - axis.start) / (axis.end - axis.start);
                let plot = Plot { title, x_label, y_label, curves: &curves, x };
                plot.draw(&root, y, &|v| fmt_linear_tick(*v, &axis), &y_frac)?;
            }
        }
        root.present()?;
    }
    Ok(rgb)
}

/// The plot corner with the fewest points under where a legend would go; upper right on ties.
/// `y_frac` maps a value to its height on the y axis, 0 at the bottom and 1 at the top.
fn legend_corner(curves: &[Curve], x: &Range<f64>, y_frac: &dyn Fn(f64) -> f64) -> SeriesLabelPosition {
    // The legend box covers about this fraction of the plot's width and height from its corner.
    let (w, h) = (0.25, 0.06 + 0.04 * curves.len() as f64);
    let corners = [
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::UpperLeft, false, true),
        (SeriesLabelPosition::LowerLeft, false, false),
    ];
    let covered = |right: bool, top: bool| {
        let points = curves.iter().flat_map(|c| c.points.iter());
        points
            .filter(|&&(px, py)| {
                let fx = (px - x.start) / (x.end - x.start);
                let fy = y_frac(py);
                (if right { fx >= 1.0 - w } else { fx <= w }) && (if top { fy >= 1.0 - h } else { fy <= h })
            })
            .count()
    };
    corners
        .into_iter()
        .min_by_key(|&(_, right, top)| covered(right, top))
        .map_or(SeriesLabelPosition::UpperRight, |c| c.0)
}

/// Finite and at most 1e300 in size: plotters' tick arithmetic overflows (and loops) on spans near f64::MAX.
fn plottable(v: f64) -> bool {
    v.abs() <= 1e300
}

/// The x range and the (min, max) of y over all curves; None when there are no points.
fn bounds(curves: &[Curve]) -> Option<(Range<f64>, (f64, f64))> {
    let mut points = curves.iter().flat_map(|c| c.points.iter().copied());
    let (x0, y0) = points.next()?;
    let (mut xs, mut ys) = ((x0, x0), (y0, y0));
    for (x, y) in points {
        xs = (xs.0.min(x), xs.1.max(x));
        ys = (ys.0.min(y), ys.1.max(y));
    }
    let x = if xs.1 - xs.0 > 0.0 { xs.0..xs.1 } else { pad_linear(xs.0, xs.1) };
    Some((x, ys))
}

/// `lo..hi` widened by 5% of the span, or around a single value by 10% of it (1 at zero).
fn pad_linear(lo: f64, hi: f64) -> Range<f64> {
    let span = hi - lo;
    let pad = if span > 0.0 {
        span * 0.05
    } else if lo != 0.0 {
        lo.abs() * 0.1
    } else {
        1.0
    };
    (lo - pad)..(hi + pad)
}

/// Buckets of x per image, for `decimate`.
const BUCKETS: usize = 2 * PLOT_WIDTH as usize;

/// A long x-sorted curve reduced to the first, lowest, highest and last point of each of `BUCKETS`
/// x buckets (in their order): the same line on screen at a fraction of the drawing cost.
fn decimate(points: &[(f64, f64)], x: &Range<f64>) -> Vec<(f64, f64)> {
    if points.len() <= 4 * BUCKETS || !points.is_sorted_by(|a, b| a.0 <= b.0) {
        return points.to_vec();
    }
    let scale = BUCKETS as f64 / (x.end - x.start);
    let bucket = |p: &(f64, f64)| (((p.0 - x.start) * scale) as usize).min(BUCKETS - 1);
    let mut out = Vec::with_capacity(4 * BUCKETS);
    for group in points.chunk_by(|a, b| bucket(a) == bucket(b)) {
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in group.iter().enumerate() {
            if p.1 < group[lo].1 {
                lo = i;
            }
            if p.1 > group[hi].1 {
                hi = i;
            }
        }
        let keep = [0, lo.min(hi), lo.max(hi), group.len() - 1];
        let mut last = None;
        for i in keep {
            if last != Some(i) {
                out.push(group[i]);
                last = Some(i);
            }
        }
    }
    out
}

/// Labelled and grid-only y ticks for a log axis over `lo..hi` (0 < lo < hi).
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let (first, last) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    let decades = hi.log10() - lo.log10();
    let mantissas: &[f64] = match decades {
        d if d <= 1.6 => &[1.0, 2.0, 3.0, 5.0],
        d if d <= 3.5 => &[1.0, 2.0, 5.0],
        _ => &[1.0],
    };
    // Label every `every`-th decade so that at most ~8 labels appear.
    let every = ((last - first) as f64 / 8.0).ceil().max(1.0) as i32;
    let in_range = |v: &f64| *v >= lo && *v <= hi;
    let mut bold = Vec::new();
    let mut light = Vec::new();
    for e in first..=last {
        let decade = 10f64.powi(e);
        if (e - first) % every == 0 {
            bold.extend(mantissas.iter().map(|m| m * decade).filter(in_range));
        }
        if decades <= 6.0 {
            light.extend((1..10).map(|m| f64::from(m) * decade).filter(in_range));
        }
    }
    (bold, light)
}

/// A log-axis tick (one significant digit): "0.002", "30", "1e-5".
fn fmt_log_tick(v: f64) -> String {
    if !(1e-4..1e5).contains(&v.abs()) {
        format!("{v:.0e}")
    } else {
        let decimals = (-v.abs().log10().floor()).max(0.0) as usize;
        format!("{v:.decimals$}")
    }
}

/// A linear-axis tick on `axis`: enough decimals for its span, scientific on huge or tiny axes.
fn fmt_linear_tick(v: f64, axis: &Range<f64>) -> String {
    let span = axis.end - axis.start;
    let scale = axis.start.abs().max(axis.end.abs());
    if !(1e-4..1e6).contains(&scale) {
        let digits = ((scale / span).log10().ceil() + 1.0).clamp(1.0, 6.0) as usize;
        let s = format!("{v:.digits$e}");
        let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
        return format!("{}e{exp}", trim_zeros(mantissa));
    }
    let decimals = (2.0 - span.log10().floor()).clamp(0.0, 8.0) as usize;
    match trim_zeros(&format!("{v:.decimals$}")) {
        "-0" => "0".to_string(),
        s => s.to_string(),
    }
}

/// `s` without trailing zeros after a decimal point (and without a bare trailing point).
fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

/// A step tick: a whole number where the axis spans 10 or more steps, else as a linear tick.
fn fmt_step_tick(v: f64, axis: &Range<f64>) -> String {
    if axis.end - axis.start >= 10.0 && axis.end.abs().max(axis.start.abs()) < 1e15 {
        format!("{v:.0}")
    } else {
        fmt_linear_tick(v, axis)
    }
}

/// A chart to draw: everything but its y axis.
struct Plot<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    curves: &'a [Curve<'a>],
    x: Range<f64>,
}

impl Plot<'_> {
    /// Draws axes, grid, curves and legend on `root` with the y axis `y`, whose ticks read `y_fmt`
    /// and which places a value at the height `y_frac` (0 at the bottom, 1 at the top).
    fn draw<Y>(
        &self,
        root: &DrawingArea<Canvas, Shift>,
        y: Y,
        y_fmt: &dyn Fn(&f64) -> String,
        y_frac: &dyn Fn(f64) -> f64,
    ) -> DrawResult<()>
    where
        Y: AsRangedCoord<Value = f64>,
        Y::CoordDescType: ValueFormatter<f64>,
    {
        let legend = legend_corner(self.curves, &self.x, y_frac);
        let x_fmt = |v: &f64| fmt_step_tick(*v, &self.x);
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, (FONT, 22))
            .margin(14)
            .margin_right(32)
            .x_label_area_size(48)
            .y_label_area_size(76)
            .build_cartesian_2d(self.x.clone(), y)?;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .x_labels(10)
            .y_labels(8)
            .x_label_formatter(&x_fmt)
            .y_label_formatter(y_fmt)
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 16))
            .bold_line_style(RGBColor(215, 215, 215))
            .light_line_style(RGBColor(240, 240, 240))
            .max_light_lines(4)
            .draw()?;
        for curve in self.curves {
            let style = ShapeStyle::from(curve.colour).stroke_width(2);
            let drawn = match curve.points[..] {
                // A lone point draws no line: mark it.
                [p] => chart.draw_series(std::iter::once(Circle::new(p, 3, style.filled())))?,
                _ => chart.draw_series(LineSeries::new(decimate(&curve.points, &self.x), style))?,
            };
            drawn.label(curve.name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
        }
        chart
            .configure_series_labels()
            .position(legend)
            .label_font((FONT, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .margin(10)
            .draw()?;
        Ok(())
    }
}

/// The image for no points at all: the title and "no data yet" in a frame.
fn draw_empty(root: &DrawingArea<Canvas, Shift>, title: &str) -> DrawResult<()> {
    let area = root.titled(title, (FONT, 22))?;
    let (w, h) = area.dim_in_pixel();
    let (w, h) = (w as i32, h as i32);
    area.draw(&Rectangle::new([(14, 14), (w - 14, h - 14)], RGBColor(200, 200, 200)))?;
    let style =
        TextStyle::from((FONT, 20)).color(&RGBColor(110, 110, 110)).pos(Pos::new(HPos::Center, VPos::Center));
    area.draw(&Text::new("no data yet", (w / 2, h / 2), style))?;
    Ok(())
}

/// `BitMapBackend` with its own text and wide-line drawing (see the module docs); all else is delegated.
struct Canvas<'a> {
    inner: BitMapBackend<'a>,
    font: &'static FontRef<'static>,
}

type CanvasResult = Result<(), DrawingErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

impl DrawingBackend for Canvas<'_> {
    type ErrorType = <BitMapBackend<'static> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }

    fn ensure_prepared(&mut self) -> CanvasResult {
        self.inner.ensure_prepared()
    }

    fn present(&mut self) -> CanvasResult {
        self.inner.present()
    }

    fn draw_pixel(&mut self, point: BackendCoord, color: BackendColor) -> CanvasResult {
        self.inner.draw_pixel(point, color)
    }

    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> CanvasResult {
        self.inner.draw_line(from, to, style)
    }

    fn draw_rect<S: BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> CanvasResult {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }

    /// Wide paths as one filled quad per segment, so that self-crossings leave no holes.
    fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> CanvasResult {
        let width = style.stroke_width();
        if width <= 1 {
            return self.inner.draw_path(path, style);
        }
        let color = style.color();
        let half = f64::from(width) / 2.0;
        let mut points = path.into_iter();
        let Some(mut from) = points.next() else { return Ok(()) };
        for to in points {
            if to == from {
                continue;
            }
            let (dx, dy) = (f64::from(to.0 - from.0), f64::from(to.1 - from.1));
            let len = dx.hypot(dy);
            let (nx, ny) = (-dy / len * half, dx / len * half);
            let corner = |(x, y): BackendCoord, s: f64| {
                ((f64::from(x) + s * nx).round() as i32, (f64::from(y) + s * ny).round() as i32)
            };
            let quad = [corner(from, 1.0), corner(to, 1.0), corner(to, -1.0), corner(from, -1.0)];
            self.inner.fill_polygon(quad, &color)?;
            from = to;
        }
        Ok(())
    }

    fn draw_circle<S: BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> CanvasResult {
        self.inner.draw_circle(center, radius, style, fill)
    }

    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> CanvasResult {
        self.inner.fill_polygon(vert, style)
    }

    fn blit_bitmap(&mut self, pos: BackendCoord, size: (u32, u32), src: &[u8]) -> CanvasResult {
        self.inner.blit_bitmap(pos, size, src)
    }

    /// Text with glyphs at their sub-pixel positions, anchored and rotated as plotters' own text; the box
    /// is plotters' layout estimate, with capitals centred in it vertically.
    fn draw_text<S: BackendTextStyle>(&mut self, text: &str, style: &S, pos: BackendCoord) -> CanvasResult {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let ((x0, y0), (x1, y1)) =
            style.layout_box(text).map_err(|e| DrawingErrorKind::FontError(Box::new(e)))?;
        let (w, h) = (x1 - x0, y1 - y0);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0,
            HPos::Center => -w / 2,
            HPos::Right => -w,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0,
            VPos::Center => -h / 2,
            VPos::Bottom => -h,
        };
        let font = self.font.as_scaled(style.size() as f32);
        // Outline bounds are in font units with y up; ab_glyph keeps the top edge in `min.y`.
        let cap_height =
            self.font.outline(font.glyph_id('H')).map_or(0.0, |o| o.bounds.min.y) * font.v_scale_factor();
        let baseline = (h as f32 + cap_height) / 2.0;
        let trans = style.transform();
        let mut pixels = Vec::new();
        let (mut caret, mut prev) = (0f32, None);
        for c in text.chars() {
            let id = font.glyph_id(c);
            if let Some(p) = prev {
                caret += font.kern(p, id);
            }
            let glyph = id.with_scale_and_position(font.scale(), ab_glyph::point(caret, baseline));
            if let Some(outline) = font.outline_glyph(glyph) {
                let b = outline.px_bounds();
                let (gx, gy) = (b.min.x as i32 + dx, b.min.y as i32 + dy);
                outline.draw(|x, y, coverage| pixels.push((gx + x as i32, gy + y as i32, coverage.min(1.0))));
            }
            caret += font.h_advance(id);
            prev = Some(id);
        }
        for (x, y, coverage) in pixels {
            let (x, y) = trans.transform(x, y);
            let pixel = BackendColor { alpha: color.alpha * f64::from(coverage), rgb: color.rgb };
            self.inner.draw_pixel((pos.0 + x, pos.1 + y), pixel)?;
        }
        Ok(())
    }
}

/// The colour of the `i`-th input series.
fn colour(i: usize) -> RGBColor {
    match PALETTE.get(i) {
        Some(c) => *c,
        None => {
            let hue = (i as f64 * 0.618_033_988_75).fract();
            let (r, g, b) = HSLColor(hue, 0.65, 0.45).to_backend_color().rgb;
            RGBColor(r, g, b)
        }
    }
}

/// Encodes a `PLOT_WIDTH` x `PLOT_HEIGHT` RGB buffer as PNG.
fn encode_png(rgb: &[u8]) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::with_capacity(64 * 1024);
    let mut encoder = png::Encoder::new(&mut out, PLOT_WIDTH, PLOT_HEIGHT);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(out)
}

/// Writes `bytes` to `<path>.tmp` in the same directory, syncs it, then renames it over `path`.
fn write_atomically(path: &Path, bytes: &[u8]) -> io::Result<()> {
    if path.file_name().is_none() {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, "not a file path"));
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let result = File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|()| f.sync_all()))
        .and_then(|()| fs::rename(&tmp, path));
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];

    /// A fresh directory under the system temp dir.
    fn temp_dir(tag: &str) -> PathBuf {
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or_default();
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir =
            std::env::temp_dir().join(format!("gaussvla-plot-{tag}-{}-{nanos}-{n}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn read_png(path: &Path) -> Vec<u8> {
        let bytes = fs::read(path).unwrap();
        assert_eq!(bytes[..8], PNG_SIGNATURE, "{} is not a PNG", path.display());
        let mut decoder = png::Decoder::new(io::Cursor::new(bytes.clone())).read_info().unwrap();
        let info = decoder.info();
        assert_eq!((info.width, info.height), (PLOT_WIDTH, PLOT_HEIGHT));
        let mut buf = vec![0; decoder.output_buffer_size().unwrap()];
        decoder.next_frame(&mut buf).unwrap();
        assert!(!Path::new(&format!("{}.tmp", path.display())).exists(), "temporary file left behind");
        bytes
    }

    fn decaying(name: &str, scale: f64, n: usize) -> Series {
        Series::new(
            name,
            (0..n).map(|i| (i as f64 * 10.0, scale * (-(i as f64) / 40.0).exp() + 0.01)).collect(),
        )
    }

    #[test]
    fn two_series_with_a_nan_point() {
        let dir = temp_dir("two");
        let path = dir.join("loss.png");
        let mut train = decaying("train", 3.0, 200);
        train.points[17].1 = f64::NAN;
        train.points[30] = (f64::INFINITY, 1.0);
        let val = decaying("val", 3.5, 40);
        write_loss_plot(&path, "loss", "loss", &[train, val]).unwrap();
        let bytes = read_png(&path);
        assert!(bytes.len() > 5 * 1024, "only {} bytes", bytes.len());
        // Overwriting an existing plot works too.
        write_loss_plot(&path, "loss", "loss", &[decaying("train", 1.0, 5)]).unwrap();
        read_png(&path);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn empty_series_give_a_valid_png() {
        let dir = temp_dir("empty");
        let path = dir.join("empty.png");
        let nan_only = Series::new("nan", vec![(1.0, f64::NAN), (f64::NAN, 2.0)]);
        write_loss_plot(&path, "no curves", "loss", &[Series::default(), nan_only]).unwrap();
        read_png(&path);
        write_loss_plot(&path, "nothing", "loss", &[]).unwrap();
        read_png(&path);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn awkward_ranges_do_not_panic() {
        let dir = temp_dir("ranges");
        let path = dir.join("r.png");
        let cases = [
            vec![(5.0, 2.0)],
            vec![(0.0, 0.0), (0.0, 0.0)],
            vec![(0.0, -1.0), (1.0, 3.0)],
            vec![(0.0, 1e-300), (1.0, 1e300)],
            vec![(-f64::MAX, f64::MAX), (f64::MAX, -f64::MAX)],
            vec![(0.0, 1.0), (1.0, 1.0 + 1e-12)],
        ];
        for points in cases {
            write_loss_plot(&path, "edge", "loss", &[Series::new("s", points)]).unwrap();
            read_png(&path);
        }
        let many: Vec<Series> = (0..25).map(|i| decaying(&format!("s{i}"), 1.0 + i as f64, 30)).collect();
        write_loss_plot(&path, "many", "loss", &many).unwrap();
        read_png(&path);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn unwritable_path_is_an_error_naming_it() {
        let dir = temp_dir("missing");
        let path = dir.join("no-such-dir").join("loss.png");
        let err = write_loss_plot(&path, "loss", "loss", &[decaying("train", 1.0, 10)]).unwrap_err();
        assert!(matches!(err, PlotError::Io { .. }), "{err:?}");
        assert!(err.to_string().contains(&path.display().to_string()), "{err}");
        fn send_sync_static<T: Send + Sync + 'static>(_: &T) {}
        send_sync_static(&err);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn tick_labels() {
        assert_eq!(fmt_log_tick(0.3 * 1.0000000000000002), "0.3");
        assert_eq!(fmt_log_tick(0.002), "0.002");
        assert_eq!(fmt_log_tick(200.0), "200");
        assert_eq!(fmt_log_tick(1e-5), "1e-5");
        assert_eq!(fmt_linear_tick(2.35, &(2.0..2.5)), "2.35");
        assert_eq!(fmt_linear_tick(-0.0, &(-0.5..0.5)), "0");
        assert_eq!(fmt_linear_tick(1.5e-5, &(1e-5..3e-5)), "1.5e-5");
        assert_eq!(fmt_linear_tick(2e6, &(0.0..4e6)), "2e6");
        assert_eq!(fmt_step_tick(1500.0, &(0.0..2000.0)), "1500");
        assert_eq!(fmt_step_tick(2.5, &(1.0..3.0)), "2.5");
        let (bold, light) = log_ticks(0.15, 2.5);
        assert_eq!(bold.len(), 5, "{bold:?}");
        assert!(light.len() > bold.len());
    }

    #[test]
    fn text_is_centred_on_its_anchor() {
        let font = font().unwrap();
        let mut rgb = vec![255u8; 200 * 200 * 3];
        {
            let root =
                Canvas { inner: BitMapBackend::with_buffer(&mut rgb, (200, 200)), font }.into_drawing_area();
            let style = TextStyle::from((FONT, 20)).pos(Pos::new(HPos::Center, VPos::Center));
            root.draw(&Text::new("H", (100, 100), style)).unwrap();
        }
        let ink = |y: usize, x: usize| rgb[(y * 200 + x) * 3] < 128;
        let rows: Vec<usize> = (0..200).filter(|&y| (0..200).any(|x| ink(y, x))).collect();
        let cols: Vec<usize> = (0..200).filter(|&x| (0..200).any(|y| ink(y, x))).collect();
        let mid = |v: &[usize]| (v[0] + v[v.len() - 1]) as f64 / 2.0;
        assert!((mid(&rows) - 100.0).abs() <= 1.5, "rows {rows:?}");
        assert!((mid(&cols) - 100.0).abs() <= 1.5, "cols {cols:?}");
    }

    #[test]
    fn decimation_keeps_ends_and_extremes() {
        let points: Vec<(f64, f64)> = (0..100_000).map(|i| (i as f64, (i as f64 * 0.1).sin())).collect();
        let x = 0.0..99_999.0;
        let kept = decimate(&points, &x);
        assert!(kept.len() <= 4 * BUCKETS && kept.len() >= BUCKETS, "{}", kept.len());
        assert_eq!((kept[0], kept[kept.len() - 1]), (points[0], points[points.len() - 1]));
        assert!(kept.windows(2).all(|w| w[0].0 < w[1].0), "order kept");
        let max = |v: &[(f64, f64)]| v.iter().map(|p| p.1).fold(f64::MIN, f64::max);
        assert_eq!(max(&kept), max(&points));
        // Short or unsorted curves are left alone.
        assert_eq!(decimate(&points[..100], &x).len(), 100);
        let mut shuffled = points.clone();
        shuffled.swap(10, 20_000);
        assert_eq!(decimate(&shuffled, &x).len(), points.len());
    }
}
