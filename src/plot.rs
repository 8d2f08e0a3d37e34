//! PNG plots (plotters): the training loss curve and per-task success bar charts (used by `train`,
//! `eval` and `study`, so it sits beside `fsio` below them all). Text is drawn
//! with DejaVu Sans when the system has it (Debian `fonts-dejavu-core`); without a font the plot
//! is still drawn, without labels.

use anyhow::{anyhow, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

const FONT_PATHS: &[&str] = &["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"];

/// Registers a system font as "sans-serif" once; false when none was found.
pub(crate) fn have_font() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                // plotters keeps fonts for the whole process, hence the leak (once).
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

pub(crate) fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plot: {e:?}")
}

/// Draws a `w` x `h` picture with `draw` into an RGB buffer and writes it to `png` as a PNG: to a
/// temporary sibling, then renamed (crate::fsio), so a crash leaves the old plot. The encoding is
/// the `png` crate's (plotters' own encoder would pull in a second `image`).
pub(crate) fn draw_png(png: &Path, (w, h): (u32, u32), draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>) -> Result<()> {
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        draw(&root)?;
        root.present().map_err(err)?;
    }
    crate::fsio::atomic_write_with(png, |tmp| {
        let file = std::io::BufWriter::new(std::fs::File::create(tmp)?);
        let mut enc = ::png::Encoder::new(file, w, h);
        enc.set_color(::png::ColorType::Rgb);
        enc.set_depth(::png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(std::io::Error::other)?;
        writer.write_image_data(&rgb).map_err(std::io::Error::other)?;
        writer.finish().map_err(std::io::Error::other)
    })
    .map_err(|e| anyhow!("plot {}: {e}", png.display()))
}

/// A line plot of `values` against their index (log10 y when `log_y`), written to `png`.
pub fn line_png(values: &[f32], png: &Path, log_y: bool) -> Result<()> {
    if values.is_empty() {
        return Err(anyhow!("plot: no values to draw"));
    }
    let ys: Vec<f32> = values.iter().map(|&v| if log_y { v.max(1e-12).log10() } else { v }).collect();
    let (lo, hi) = ys.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &y| (a.min(y), b.max(y)));
    let pad = ((hi - lo) * 0.05).max(1e-3);
    draw_png(png, (800, 480), |root| {
        root.fill(&WHITE).map_err(err)?;
        let fonts = have_font();
        let mut chart = ChartBuilder::on(root);
        chart.margin(20).x_label_area_size(if fonts { 40 } else { 5 }).y_label_area_size(if fonts { 60 } else { 5 });
        if fonts {
            chart.caption(if log_y { "training loss (log10)" } else { "training loss" }, ("sans-serif", 22));
        }
        let mut chart = chart.build_cartesian_2d(0f32..values.len() as f32, (lo - pad)..(hi + pad)).map_err(err)?;
        if fonts {
            chart.configure_mesh().x_desc("step").y_desc(if log_y { "log10 loss" } else { "loss" }).draw().map_err(err)?;
        }
        chart.draw_series(LineSeries::new(ys.iter().enumerate().map(|(i, &y)| (i as f32, y)), &BLUE)).map_err(err)?;
        Ok(())
    })
}

/// A bar chart of success rates in [0, 1] with 95% interval whiskers, one bar per label.
pub fn bars_png(labels: &[String], rates: &[f64], intervals: &[(f64, f64)], title: &str, png: &Path) -> Result<()> {
    if labels.is_empty() || labels.len() != rates.len() || rates.len() != intervals.len() {
        return Err(anyhow!("plot: {} labels, {} rates, {} intervals", labels.len(), rates.len(), intervals.len()));
    }
    let width = (120 + 70 * labels.len()).max(480) as u32;
    draw_png(png, (width, 480), |root| {
        root.fill(&WHITE).map_err(err)?;
        let fonts = have_font();
        let mut chart = ChartBuilder::on(root);
        chart.margin(20).x_label_area_size(if fonts { 110 } else { 5 }).y_label_area_size(if fonts { 50 } else { 5 });
        if fonts {
            chart.caption(title, ("sans-serif", 22));
        }
        let n = labels.len();
        let mut chart = chart.build_cartesian_2d(0f64..n as f64, 0f64..1.0f64).map_err(err)?;
        if fonts {
            chart.configure_mesh().disable_x_mesh().x_labels(0).y_desc("success rate").draw().map_err(err)?;
        }
        chart
            .draw_series(rates.iter().enumerate().map(|(i, &r)| {
                Rectangle::new([(i as f64 + 0.15, 0.0), (i as f64 + 0.85, r)], RGBColor(70, 110, 180).filled())
            }))
            .map_err(err)?;
        for (i, &(lo, hi)) in intervals.iter().enumerate() {
            let x = i as f64 + 0.5;
            chart.draw_series(std::iter::once(PathElement::new(vec![(x, lo), (x, hi)], BLACK.stroke_width(2)))).map_err(err)?;
        }
        if fonts {
            // Task names under their bars, rotated: mesh labels would land on tick positions.
            let style = ("sans-serif", 13).into_font().transform(FontTransform::Rotate90).color(&BLACK);
            for (i, label) in labels.iter().enumerate() {
                let (px, py) = chart.backend_coord(&(i as f64 + 0.45, 0.0));
                root.draw(&Text::new(label.clone(), (px, py + 6), style.clone())).map_err(err)?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_write_pngs() {
        let dir = std::env::temp_dir().join(format!("fpvnet-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        line_png(&[1.0, 0.5, 0.25, 0.1], &dir.join("l.png"), true).unwrap();
        bars_png(&["A".into(), "B".into()], &[0.5, 1.0], &[(0.2, 0.8), (0.7, 1.0)], "t", &dir.join("b.png")).unwrap();
        for f in ["l.png", "b.png"] {
            let bytes = std::fs::read(dir.join(f)).unwrap();
            assert_eq!(&bytes[1..4], b"PNG", "{f} is a PNG");
            assert!(bytes.len() > 1000, "{f} has content");
        }
        assert!(line_png(&[], &dir.join("e.png"), false).is_err());
    }
}
