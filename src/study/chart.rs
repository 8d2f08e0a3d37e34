//! The study's grouped bar chart (like the paper's figures): one cluster per group plus the
//! average, one bar per variant with its 95% interval, and the paper's number as a black tick
//! across the bar where the paper has one.

use super::report::StudyReport;
use crate::plot::{draw_png, err, have_font};
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

const COLOURS: [RGBColor; 8] = [
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Where the legend row starts (x, y in pixels) and the x where each entry after it starts: one
/// swatch and name per variant, then the "paper" tick. Both the width and the drawing read it.
const LEGEND_START: (i32, i32) = (70, 40);
fn legend_xs(names: &[&str]) -> Vec<i32> {
    let mut xs = vec![LEGEND_START.0];
    for n in names {
        xs.push(xs[xs.len() - 1] + 30 + 9 * n.len() as i32);
    }
    xs
}

/// Writes the chart of `report` to `png` (temporary file, then rename).
pub fn grouped_bars_png(report: &StudyReport, png: &Path) -> Result<()> {
    let nv = report.variants.len();
    if nv == 0 {
        return Err(anyhow!("plot: the study has no variants"));
    }
    let mut clusters: Vec<String> = report.groups.clone();
    clusters.push("average".into());
    let nc = clusters.len();
    let caption = format!("study {} ({} split, {} episodes/task/seed, seeds {:?})", report.plan, report.split, report.episodes_per_task, report.seeds);
    // Wide enough for the clusters, the caption (~10 px a character at 20 px) and the legend row.
    let names: Vec<&str> = report.variants.iter().map(|v| v.name.as_str()).collect();
    let xs = legend_xs(&names);
    let legend = (xs[nv] + 80) as usize; // the "paper" tick and its word after the last entry
    let width = (160 + nc * (30 * nv + 40)).max(640).max(40 + 10 * caption.chars().count()).max(legend) as u32;
    draw_png(png, (width, 520), |root| {
        root.fill(&WHITE).map_err(err)?;
        let fonts = have_font();
        let mut chart = ChartBuilder::on(root);
        chart.margin(20).x_label_area_size(if fonts { 40 } else { 5 }).y_label_area_size(if fonts { 50 } else { 5 });
        if fonts {
            chart.caption(&caption, ("sans-serif", 20));
        }
        let mut chart = chart.build_cartesian_2d(0f64..nc as f64, 0f64..1.0f64).map_err(err)?;
        if fonts {
            chart.configure_mesh().disable_x_mesh().x_labels(0).y_desc("success rate").draw().map_err(err)?;
        }
        let bw = 0.8 / nv as f64;
        for (vi, v) in report.variants.iter().enumerate() {
            let colour = COLOURS[vi % COLOURS.len()];
            let stats: Vec<&super::report::Stat> = v.groups.iter().chain(std::iter::once(&v.average)).collect();
            for (ci, s) in stats.iter().enumerate() {
                let x0 = ci as f64 + 0.1 + vi as f64 * bw;
                chart.draw_series(std::iter::once(Rectangle::new([(x0, 0.0), (x0 + bw * 0.9, s.rate)], colour.mix(0.8).filled()))).map_err(err)?;
                let xm = x0 + bw * 0.45;
                chart.draw_series(std::iter::once(PathElement::new(vec![(xm, s.ci95.0), (xm, s.ci95.1)], BLACK.stroke_width(1)))).map_err(err)?;
                if let Some(p) = s.paper {
                    chart.draw_series(std::iter::once(PathElement::new(vec![(x0, p), (x0 + bw * 0.9, p)], BLACK.stroke_width(3)))).map_err(err)?;
                }
            }
        }
        if fonts {
            let style = ("sans-serif", 15).into_font().color(&BLACK);
            for (ci, name) in clusters.iter().enumerate() {
                let (px, py) = chart.backend_coord(&(ci as f64 + 0.35, 0.0));
                root.draw(&Text::new(name.clone(), (px, py + 8), style.clone())).map_err(err)?;
            }
            // Legend: a swatch and the name of each variant, then what the black tick means.
            let ly = LEGEND_START.1;
            for (vi, v) in report.variants.iter().enumerate() {
                let (c, lx) = (COLOURS[vi % COLOURS.len()], xs[vi]);
                root.draw(&Rectangle::new([(lx, ly), (lx + 12, ly + 12)], c.mix(0.8).filled())).map_err(err)?;
                root.draw(&Text::new(v.name.clone(), (lx + 16, ly), style.clone())).map_err(err)?;
            }
            let lx = xs[nv];
            root.draw(&PathElement::new(vec![(lx, ly + 6), (lx + 14, ly + 6)], BLACK.stroke_width(3))).map_err(err)?;
            root.draw(&Text::new("paper", (lx + 18, ly), style.clone())).map_err(err)?;
        }
        Ok(())
    })
}
