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

/// Draws the trajectory figure. `clip_tracks` lists tracks (e.g. dead reckoning) whose points may
/// leave the plot range; the range is set by the others so a diverging baseline does not squash it.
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
    let mut top = ChartBuilder::on(&left)
        .caption("top view (world frame)", (FONT, 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(cx - span / 2.0..cx + span / 2.0, cy - span / 2.0..cy + span / 2.0)?;
    top.configure_mesh().x_desc("x [m]").y_desc("y [m]").draw()?;
    for t in tracks {
        let color = t.color;
        let pts = t.points.iter().filter(|p| p.1.is_finite() && p.2.is_finite()).map(|p| (p.1, p.2));
        top.draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .context("drawing top view")?
            .label(t.label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3)));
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
        let color = t.color;
        let pts = t.points.iter().filter(|p| p.3.is_finite()).map(|p| (p.0, p.3));
        h.draw_series(LineSeries::new(pts, color.stroke_width(2)))?;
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
