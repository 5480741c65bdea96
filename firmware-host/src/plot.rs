//! Plots (PNG): the trajectory (top view and height over time, estimate vs ground truth vs dead
//! reckoning) and the position error per axis against the filter's own 3-sigma bounds.
//!
//! Text is drawn in DejaVu Sans compiled into the binary (the `dejavu` crate, rendered by
//! `ab_glyph`), so plotting needs no font library or font file on the machine.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

/// The font family of every plot's text ([`canvas`] registers it).
pub const FONT: &str = "sans-serif";

/// Registers [`FONT`] (once per process).
fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let registered = *REGISTERED
        .get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok());
    anyhow::ensure!(registered, "the plot font compiled into the binary (DejaVu Sans) does not load");
    Ok(())
}

/// A white canvas of `size` pixels for a PNG at `path`, with the plot font registered.
pub fn canvas(path: &Path, size: (u32, u32)) -> Result<DrawingArea<BitMapBackend<'_>, Shift>> {
    register_font()?;
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE)?;
    Ok(root)
}

/// One line to draw: label, colour, points (t_s, x_m, y_m, z_m).
pub struct Track<'a> {
    pub label: &'a str,
    pub color: RGBColor,
    pub points: &'a [(f64, f64, f64, f64)],
}

fn bounds(tracks: &[Track<'_>], f: impl Fn(&(f64, f64, f64, f64)) -> f64) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for t in tracks {
        for p in t.points {
            let v = f(p);
            if v.is_finite() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(0.1);
    (lo - pad, hi + pad)
}

/// Segment `a`-`b` cut to the rectangle `x` x `y` (Liang-Barsky): the parameters (t0, t1) of
/// its part inside, 0 <= t0 <= t1 <= 1; None when no part of it is inside.
fn clip_segment(a: (f64, f64), b: (f64, f64), x: (f64, f64), y: (f64, f64)) -> Option<(f64, f64)> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (p, q) in [(-dx, a.0 - x.0), (dx, x.1 - a.0), (-dy, a.1 - y.0), (dy, y.1 - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else if p < 0.0 {
            t0 = t0.max(q / p);
        } else {
            t1 = t1.min(q / p);
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// The parts of a polyline inside the rectangle `x` x `y`, each cut at the rectangle's edge, a
/// new part wherever the line leaves it. plotters would put the points outside on the edge,
/// drawing a diverging line along the border as if it were there.
fn clipped_runs(points: impl IntoIterator<Item = (f64, f64)>, x: (f64, f64), y: (f64, f64)) -> Vec<Vec<(f64, f64)>> {
    let at = |a: (f64, f64), b: (f64, f64), t: f64| (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    // Whether the last run ends at the previous point (it was inside).
    let mut open = false;
    let mut prev: Option<(f64, f64)> = None;
    for p in points {
        match prev {
            None => {
                open = clip_segment(p, p, x, y).is_some();
                if open {
                    runs.push(vec![p]);
                }
            }
            Some(a) => match clip_segment(a, p, x, y) {
                Some((t0, t1)) => {
                    match runs.last_mut() {
                        Some(run) if open => run.push(at(a, p, t1)),
                        _ => runs.push(vec![at(a, p, t0), at(a, p, t1)]),
                    }
                    open = t1 >= 1.0;
                }
                None => open = false,
            },
        }
        prev = Some(p);
    }
    runs
}

/// Draws `points` in `color`, cut to the chart's ranges `x` x `y` ([`clipped_runs`]), with `label`
/// in the legend.
fn draw_clipped<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    points: impl IntoIterator<Item = (f64, f64)>,
    (x, y): ((f64, f64), (f64, f64)),
    color: RGBColor,
    label: Option<&str>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let mut runs = clipped_runs(points, x, y);
    if runs.is_empty() {
        // A track wholly outside still gets its legend entry.
        runs.push(Vec::new());
    }
    for (k, run) in runs.into_iter().enumerate() {
        let series = chart
            .draw_series(LineSeries::new(run, color.stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("drawing a line: {e}"))?;
        if let (0, Some(label)) = (k, label) {
            series
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3)));
        }
    }
    Ok(())
}

/// Draws the trajectory figure. `range_from` lists the tracks that set the plot range; the others
/// (e.g. dead reckoning) may leave it, and are cut at its edge, so that a diverging baseline does
/// not squash the plot.
pub fn trajectory_png(path: &Path, title: &str, tracks: &[Track<'_>], range_from: &[usize]) -> Result<()> {
    let root = canvas(path, (1400, 650))?;
    let root = root.titled(title, (FONT, 22))?;
    let (left, right) = root.split_horizontally(650);
    let ranged: Vec<&Track<'_>> = range_from.iter().filter_map(|&i| tracks.get(i)).collect();
    let ranged_tracks: Vec<Track<'_>> =
        ranged.iter().map(|t| Track { label: t.label, color: t.color, points: t.points }).collect();
    let (x0, x1) = bounds(&ranged_tracks, |p| p.1);
    let (y0, y1) = bounds(&ranged_tracks, |p| p.2);
    // Equal axis scale for the top view.
    let span = (x1 - x0).max(y1 - y0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (xr, yr) = ((cx - span / 2.0, cx + span / 2.0), (cy - span / 2.0, cy + span / 2.0));
    let mut top = ChartBuilder::on(&left)
        .caption("top view (world frame)", (FONT, 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
    top.configure_mesh().x_desc("x [m]").y_desc("y [m]").draw()?;
    for t in tracks {
        let pts = t.points.iter().filter(|p| p.1.is_finite() && p.2.is_finite()).map(|p| (p.1, p.2));
        draw_clipped(&mut top, pts, (xr, yr), t.color, Some(t.label)).context("drawing the top view")?;
    }
    top.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()?;

    let (t0, t1) = bounds(tracks, |p| p.0);
    let (z0, z1) = bounds(&ranged_tracks, |p| p.3);
    let mut h = ChartBuilder::on(&right)
        .caption("height over time", (FONT, 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(t0..t1, z0..z1)?;
    h.configure_mesh().x_desc("t [s]").y_desc("z [m]").draw()?;
    for t in tracks {
        let pts = t.points.iter().filter(|p| p.3.is_finite()).map(|p| (p.0, p.3));
        draw_clipped(&mut h, pts, ((t0, t1), (z0, z1)), t.color, None).context("drawing the height")?;
    }
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// One sample of the error figure: time (s), position error per world axis (m) and the filter's
/// 1-sigma per axis (m).
pub type ErrorSample = (f64, [f64; 3], [f64; 3]);

/// Draws the position error of each world axis over time with the filter's +-3 sigma bounds: the
/// consistency plot of a filter (the error should stay inside its bounds about 99.7 % of the time).
pub fn errors_png(path: &Path, title: &str, samples: &[ErrorSample]) -> Result<()> {
    let root = canvas(path, (1400, 900))?;
    let root = root.titled(title, (FONT, 22))?;
    let (t0, t1) = match (samples.first(), samples.last()) {
        (Some(a), Some(b)) if b.0 > a.0 => (a.0, b.0),
        _ => (0.0, 1.0),
    };
    let red = RGBColor(220, 60, 30);
    let grey = RGBColor(110, 110, 110);
    for (axis, area) in root.split_evenly((3, 1)).iter().enumerate() {
        let name = ["x", "y", "z"][axis];
        let reach = samples
            .iter()
            .flat_map(|s| [s.1[axis].abs(), 3.0 * s.2[axis]])
            .filter(|v| v.is_finite())
            .fold(0.1_f64, f64::max)
            * 1.05;
        let mut c = ChartBuilder::on(area)
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(t0..t1, -reach..reach)?;
        c.configure_mesh().x_desc("t [s]").y_desc(format!("{name} error [m]")).draw()?;
        for sign in [3.0, -3.0] {
            let bound = samples.iter().filter(|s| s.2[axis].is_finite()).map(|s| (s.0, sign * s.2[axis]));
            let series = c.draw_series(LineSeries::new(bound, grey.stroke_width(1)))?;
            if sign > 0.0 {
                series
                    .label("+-3 sigma (filter)")
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], grey.stroke_width(2)));
            }
        }
        let err = samples.iter().filter(|s| s.1[axis].is_finite()).map(|s| (s.0, s.1[axis]));
        c.draw_series(LineSeries::new(err, red.stroke_width(2)))?
            .label("estimate - ground truth (start-aligned)")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], red.stroke_width(3)));
        if axis == 0 {
            c.configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperLeft)
                .draw()?;
        }
    }
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Text is drawn with the font compiled in: a caption darkens pixels, and a second caption
    /// in the same process (the font registered once) does too.
    #[test]
    fn captions_are_drawn_with_the_built_in_font() {
        let (w, h) = (240u32, 60u32);
        for text in ["ATE 4.299 m", "height over time"] {
            let mut rgb = vec![255u8; (w * h * 3) as usize];
            {
                register_font().unwrap();
                let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
                root.titled(text, (FONT, 22)).unwrap();
                root.present().unwrap();
            }
            let dark = rgb.chunks(3).filter(|p| p.iter().all(|&c| c < 128)).count();
            assert!(dark > 100, "`{text}`: {dark} dark pixels");
        }
    }

    /// A line leaving the range ends at its edge and one coming back starts a new part there;
    /// a segment passing the range by gives nothing, and one crossing it gives its inside part.
    #[test]
    fn lines_are_cut_at_the_edge_of_the_range() {
        let (x, y) = ((0.0, 10.0), (0.0, 10.0));
        let same = |runs: Vec<Vec<(f64, f64)>>, want: &[&[(f64, f64)]]| {
            let near = |a: &(f64, f64), b: &(f64, f64)| (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12;
            let ok = runs.len() == want.len()
                && runs.iter().zip(want).all(|(r, w)| r.len() == w.len() && r.iter().zip(*w).all(|(a, b)| near(a, b)));
            assert!(ok, "{runs:?} against {want:?}");
        };
        let runs = clipped_runs([(5.0, 5.0), (5.0, 8.0), (5.0, 20.0), (8.0, 20.0), (8.0, 5.0), (9.0, 5.0)], x, y);
        same(runs, &[&[(5.0, 5.0), (5.0, 8.0), (5.0, 10.0)], &[(8.0, 10.0), (8.0, 5.0), (9.0, 5.0)]]);
        same(clipped_runs([(-5.0, 20.0), (20.0, 20.0), (20.0, -3.0)], x, y), &[]);
        same(clipped_runs([(-5.0, 5.0), (15.0, 5.0)], x, y), &[&[(0.0, 5.0), (10.0, 5.0)]]);
        // From a point outside to one inside: the part starts at the edge.
        same(clipped_runs([(-10.0, 0.0), (10.0, 10.0)], x, y), &[&[(0.0, 5.0), (10.0, 10.0)]]);
    }

    /// The build compiles no C or C++ and needs no system library found by pkg-config (the
    /// plots' fonts once needed fontconfig and freetype): a Jetson build, or a cross build for
    /// aarch64, needs Rust and a linker only.
    #[test]
    fn the_build_compiles_no_c_code() {
        let lock = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.lock")).unwrap();
        for name in ["cc", "cmake", "pkg-config", "yeslogic-fontconfig-sys", "freetype-sys"] {
            let entry = format!("[[package]]\nname = \"{name}\"\n");
            assert!(!lock.contains(&entry), "Cargo.lock has `{name}`");
        }
        assert!(lock.contains("[[package]]\nname = \"plotters\"\n"), "the entry format changed");
    }
}
