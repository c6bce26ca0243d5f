//! The main job's picture: the town in plan view with the true route and
//! each frame coloured by the filter's answer, a legend, and below it the
//! error of every frame (single shot and filter) on a log scale.

use demo_world::{top_down, Traversal};
use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

use crate::Report;

/// Reported and within the positive radius.
pub const RIGHT: [u8; 3] = [30, 170, 60];
/// Reported and beyond it.
pub const WRONG: [u8; 3] = [220, 40, 30];
/// Not reported (the confidence is below the threshold).
pub const NOT_REPORTED: [u8; 3] = [150, 150, 150];
/// The true route.
const ROUTE: [u8; 3] = [40, 90, 200];
/// The single-shot error in the plot.
const SINGLE: [u8; 3] = [175, 140, 210];
const INK: [u8; 3] = [20, 20, 20];
const PAPER: [u8; 3] = [255, 255, 255];

/// Height of the error plot, pixels.
const PLOT_H: u32 = 260;
/// Margins of the plot and the legend, pixels.
const MARGIN: u32 = 48;
/// Text scale: an 8 x 8 glyph is drawn this many pixels a side.
const TEXT_SCALE: u32 = 1;
/// Error range of the plot's log scale, metres.
const PLOT_RANGE_M: (f32, f32) = (0.5, 1000.0);

/// The colour of a frame's answer.
pub fn colour(reported: bool, right: bool) -> [u8; 3] {
    match (reported, right) {
        (false, _) => NOT_REPORTED,
        (true, true) => RIGHT,
        (true, false) => WRONG,
    }
}

/// Draws the report: the map above, the error plot below.
pub fn draw(report: &Report) -> RgbImage {
    let mut map = top_down(&report.world);
    let drive = report.world.poses_of(Traversal::Query(1));
    let route: Vec<[f32; 2]> = drive
        .iter()
        .take(report.frames.len())
        .map(|p| [p.x, p.y])
        .collect();
    // A kidnapping is a jump, not a road: draw the route in its two parts.
    let split = report.summary.kidnap_index.unwrap_or(route.len());
    map.polyline(&route[..split], 2.0, ROUTE);
    map.polyline(&route[split..], 2.0, ROUTE);
    for f in &report.frames {
        let right = f.error_m <= report.radius_m;
        let c = colour(f.reported, right);
        if f.reported && !right {
            map.line(f.position, f.estimate, 1.0, c);
        }
        map.dot(f.position[0], f.position[1], 2.5, c);
    }
    let map = map.image;
    let width = map.width().max(640);
    let legend_h = 4 * line_height() + MARGIN / 2;
    let mut out = RgbImage::from_pixel(width, map.height() + legend_h + PLOT_H, Rgb(PAPER));
    image::imageops::overlay(&mut out, &map, 0, 0);
    draw_legend(&mut out, report, map.height() + MARGIN / 4);
    draw_plot(&mut out, report, map.height() + legend_h);
    out
}

fn line_height() -> u32 {
    12 * TEXT_SCALE
}

fn draw_legend(out: &mut RgbImage, report: &Report, top: u32) {
    let s = &report.summary;
    let pct = |v: f64| v * 100.0;
    let x = MARGIN / 4;
    let mut col = x;
    for (c, label) in [
        (ROUTE, "true route"),
        (RIGHT, "reported, right"),
        (WRONG, "reported, wrong (a line to it)"),
        (NOT_REPORTED, "not reported"),
    ] {
        fill(out, col, top, 8, 8, c);
        col = text(out, col + 12, top, label, INK) + 16;
    }
    let lines = [
        format!(
            "town {}: {} frames, {} map places, {} m rule",
            report.world.config().seed,
            s.frames,
            report.database_entries,
            report.radius_m
        ),
        format!(
            "filter right {:.1} %, reported {:.1} % ({:.1} % of them right); single shot right {:.1} %",
            pct(s.recall()),
            pct(s.reported_fraction()),
            pct(s.reported_precision()),
            pct(s.single_recall()),
        ),
        "below: each frame's error, single shot (violet) and filter (coloured as above)".to_string(),
    ];
    for (k, line) in lines.iter().enumerate() {
        text(out, x, top + (k as u32 + 1) * line_height(), line, INK);
    }
}

fn draw_plot(out: &mut RgbImage, report: &Report, top: u32) {
    let (x0, x1) = (MARGIN + 16, out.width() - MARGIN / 2);
    let (y0, y1) = (top + MARGIN / 4, top + PLOT_H - MARGIN / 2);
    let n = report.frames.len().max(2);
    let px = |i: usize| x0 as f32 + (x1 - x0) as f32 * i as f32 / (n - 1) as f32;
    let (lo, hi) = (PLOT_RANGE_M.0.log10(), PLOT_RANGE_M.1.log10());
    let py = |e: f32| {
        let v = e.clamp(PLOT_RANGE_M.0, PLOT_RANGE_M.1).log10();
        y1 as f32 - (y1 - y0) as f32 * (v - lo) / (hi - lo)
    };
    for metres in [1.0f32, 10.0, 100.0, 1000.0] {
        let y = py(metres) as u32;
        let c = if metres == report.radius_m {
            INK
        } else {
            [215, 215, 215]
        };
        fill(out, x0, y, x1 - x0, 1, c);
        text(out, 4, y.saturating_sub(8), &format!("{metres}"), INK);
    }
    text(out, 4, y1 + 6, "error m", INK);
    let label = "frame ->";
    text(
        out,
        x1.saturating_sub(8 * TEXT_SCALE * label.len() as u32),
        y1 + 6,
        label,
        INK,
    );
    if let Some(k) = report.summary.kidnap_index {
        let x = px(k) as u32;
        fill(out, x, y0, 1, y1 - y0, WRONG);
        text(out, x + 4, y0, "kidnapped", WRONG);
    }
    for (i, f) in report.frames.iter().enumerate() {
        let x = px(i) as u32;
        fill(out, x, py(f.single_error_m) as u32, 2, 2, SINGLE);
    }
    for (i, f) in report.frames.iter().enumerate() {
        let c = colour(f.reported, f.error_m <= report.radius_m);
        let (x, y) = (px(i) as u32, py(f.error_m) as u32);
        fill(out, x.saturating_sub(1), y.saturating_sub(1), 3, 3, c);
    }
}

/// Fills a rectangle, clipped to the picture.
fn fill(out: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, c: [u8; 3]) {
    for row in y..(y + h).min(out.height()) {
        for col in x..(x + w).min(out.width()) {
            out.put_pixel(col, row, Rgb(c));
        }
    }
}

/// Writes `s` with the 8 x 8 font at (x, y); returns the column after it.
fn text(out: &mut RgbImage, x: u32, y: u32, s: &str, c: [u8; 3]) -> u32 {
    let mut col = x;
    for ch in s.chars() {
        if let Some(glyph) = font8x8::BASIC_FONTS.get(ch) {
            for (row, bits) in glyph.iter().enumerate() {
                for bit in 0..8u32 {
                    if bits >> bit & 1 == 1 {
                        let (gx, gy) = (col + bit * TEXT_SCALE, y + row as u32 * TEXT_SCALE);
                        fill(out, gx, gy, TEXT_SCALE, TEXT_SCALE, c);
                    }
                }
            }
        }
        col += 8 * TEXT_SCALE;
    }
    col
}
