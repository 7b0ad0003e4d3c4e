//! A minimal raster plotter for the evaluation report: axes with numbered ticks, polylines,
//! dots and crosses on an RGB image, written as PNG with the `image` crate.
//!
//! Written by hand because the report needs only lines and markers, and the plotting crates
//! either need system fonts for any text or pull in a large dependency tree; tick labels use a
//! built-in 3x5 pixel font (digits, '.', '-'), and the legend lives in index.html.

use image::{Rgb, RgbImage};

pub type Colour = Rgb<u8>;

pub const BLACK: Colour = Rgb([0, 0, 0]);
pub const GREY: Colour = Rgb([200, 200, 200]);
pub const DARK_GREY: Colour = Rgb([110, 110, 110]);
pub const RED: Colour = Rgb([220, 30, 30]);
pub const GREEN: Colour = Rgb([20, 150, 60]);
pub const BLUE: Colour = Rgb([30, 80, 220]);

/// Distinct colours for one curve per variant; the html legend repeats them.
pub const PALETTE: [Colour; 8] = [
    Rgb([30, 80, 220]),
    Rgb([220, 30, 30]),
    Rgb([20, 150, 60]),
    Rgb([230, 140, 0]),
    Rgb([140, 50, 180]),
    Rgb([0, 160, 170]),
    Rgb([120, 80, 30]),
    Rgb([230, 60, 160]),
];

/// CSS form of a colour, for the html legend.
pub fn css(c: Colour) -> String {
    format!("#{:02x}{:02x}{:02x}", c.0[0], c.0[1], c.0[2])
}

/// A cumulative distribution as a polyline staircase over `sorted` values out of `n` in all
/// (failures never reach the curve): flat until each value, then a step of `1/n`, flat again
/// to `x_end`.
pub fn staircase(sorted: &[f64], n: f64, x_end: f64) -> Vec<(f64, f64)> {
    let mut pts = Vec::with_capacity(2 * sorted.len() + 2);
    pts.push((0.0, 0.0));
    for (i, v) in sorted.iter().enumerate() {
        pts.push((*v, i as f64 / n));
        pts.push((*v, (i + 1) as f64 / n));
    }
    pts.push((x_end, sorted.len() as f64 / n));
    pts
}

/// One plotting panel: a rectangle of the image mapped to a data range.
pub struct Panel {
    pub x0: u32,
    pub y0: u32,
    pub w: u32,
    pub h: u32,
    pub xmin: f64,
    pub xmax: f64,
    pub ymin: f64,
    pub ymax: f64,
}

impl Panel {
    /// Data to pixel coordinates (y up).
    pub fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let fx = (x - self.xmin) / (self.xmax - self.xmin);
        let fy = (y - self.ymin) / (self.ymax - self.ymin);
        (
            self.x0 as f64 + fx * self.w as f64,
            self.y0 as f64 + (1.0 - fy) * self.h as f64,
        )
    }

    /// A frame, grid lines and numbered ticks at "nice" steps.
    pub fn draw_axes(&self, img: &mut RgbImage) {
        for (t, vertical) in ticks(self.xmin, self.xmax)
            .into_iter()
            .map(|t| (t, true))
            .chain(ticks(self.ymin, self.ymax).into_iter().map(|t| (t, false)))
        {
            let label = format_tick(t);
            if vertical {
                let (px, _) = self.to_px(t, self.ymin);
                let top = self.y0 as f64;
                let bottom = (self.y0 + self.h) as f64;
                line(img, px, top, px, bottom, GREY, 1);
                let tw = text_width(&label, 2) as f64;
                text(
                    img,
                    (px - tw / 2.0) as i64,
                    (bottom + 6.0) as i64,
                    &label,
                    2,
                    BLACK,
                );
            } else {
                let (_, py) = self.to_px(self.xmin, t);
                let left = self.x0 as f64;
                let right = (self.x0 + self.w) as f64;
                line(img, left, py, right, py, GREY, 1);
                let tw = text_width(&label, 2) as i64;
                text(
                    img,
                    self.x0 as i64 - tw - 6,
                    py as i64 - 5,
                    &label,
                    2,
                    BLACK,
                );
            }
        }
        let (l, t, r, b) = (
            self.x0 as f64,
            self.y0 as f64,
            (self.x0 + self.w) as f64,
            (self.y0 + self.h) as f64,
        );
        line(img, l, t, r, t, BLACK, 1);
        line(img, l, b, r, b, BLACK, 1);
        line(img, l, t, l, b, BLACK, 1);
        line(img, r, t, r, b, BLACK, 1);
    }

    /// A polyline through data points, clipped to the panel.
    pub fn polyline(&self, img: &mut RgbImage, pts: &[(f64, f64)], c: Colour, width: u32) {
        for w in pts.windows(2) {
            let (ax, ay) = self.clamp(w[0]);
            let (bx, by) = self.clamp(w[1]);
            let (ax, ay) = self.to_px(ax, ay);
            let (bx, by) = self.to_px(bx, by);
            line(img, ax, ay, bx, by, c, width);
        }
    }

    fn clamp(&self, (x, y): (f64, f64)) -> (f64, f64) {
        (x.clamp(self.xmin, self.xmax), y.clamp(self.ymin, self.ymax))
    }

    pub fn dot(&self, img: &mut RgbImage, x: f64, y: f64, radius: f64, c: Colour) {
        let (px, py) = self.to_px(x, y);
        disc(img, px, py, radius, c);
    }

    pub fn cross(&self, img: &mut RgbImage, x: f64, y: f64, half: f64, c: Colour) {
        let (px, py) = self.to_px(x, y);
        line(img, px - half, py - half, px + half, py + half, c, 2);
        line(img, px - half, py + half, px + half, py - half, c, 2);
    }
}

/// A white image.
pub fn blank(width: u32, height: u32) -> RgbImage {
    RgbImage::from_pixel(width, height, Rgb([255, 255, 255]))
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Colour) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A straight line of the given width (a square brush stepped along the longer axis).
pub fn line(img: &mut RgbImage, ax: f64, ay: f64, bx: f64, by: f64, c: Colour, width: u32) {
    if !(ax.is_finite() && ay.is_finite() && bx.is_finite() && by.is_finite()) {
        return;
    }
    let steps = (bx - ax).abs().max((by - ay).abs()).ceil().max(1.0) as usize;
    let lo = -((width as i64 - 1) / 2);
    let hi = width as i64 / 2;
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        let x = (ax + t * (bx - ax)).round() as i64;
        let y = (ay + t * (by - ay)).round() as i64;
        for dy in lo..=hi {
            for dx in lo..=hi {
                put(img, x + dx, y + dy, c);
            }
        }
    }
}

pub fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, c: Colour) {
    if !(cx.is_finite() && cy.is_finite()) {
        return;
    }
    let ri = r.ceil() as i64;
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            if (dx * dx + dy * dy) as f64 <= r * r {
                put(img, cx.round() as i64 + dx, cy.round() as i64 + dy, c);
            }
        }
    }
}

/// 3x5 glyphs, one row per u8 (low 3 bits, leftmost pixel in bit 2).
fn glyph(ch: char) -> Option<[u8; 5]> {
    Some(match ch {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        _ => return None,
    })
}

pub fn text_width(s: &str, scale: u32) -> u32 {
    s.chars().count() as u32 * 4 * scale
}

/// Draws digits, '.' and '-' (other characters leave a gap).
pub fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: u32, c: Colour) {
    let sc = scale as i64;
    for (i, ch) in s.chars().enumerate() {
        let Some(rows) = glyph(ch) else { continue };
        let gx = x + i as i64 * 4 * sc;
        for (ry, bits) in rows.iter().enumerate() {
            for rx in 0..3 {
                if bits & (4 >> rx) != 0 {
                    for dy in 0..sc {
                        for dx in 0..sc {
                            put(img, gx + rx * sc + dx, y + ry as i64 * sc + dy, c);
                        }
                    }
                }
            }
        }
    }
}

/// Tick positions at a 1-2-5 step giving about 5 intervals.
pub fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    if !lo.is_finite() || !hi.is_finite() || hi <= lo {
        return Vec::new();
    }
    let raw = (hi - lo) / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

fn format_tick(t: f64) -> String {
    let t = if t.abs() < 1e-12 { 0.0 } else { t };
    if (t - t.round()).abs() < 1e-9 {
        format!("{}", t.round() as i64)
    } else if (t * 10.0 - (t * 10.0).round()).abs() < 1e-9 {
        format!("{t:.1}")
    } else {
        format!("{t:.2}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice_and_inside() {
        assert_eq!(ticks(0.0, 10.0), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(-0.37, 1.21);
        assert!(t.iter().all(|v| *v >= -0.37 && *v <= 1.21));
        assert_eq!(t, vec![0.0, 0.5, 1.0]);
        assert!(ticks(1.0, 1.0).is_empty());
        assert!(ticks(0.0, f64::NAN).is_empty());
    }

    #[test]
    fn drawing_marks_the_expected_pixels_and_clips() {
        let mut img = blank(50, 40);
        let p = Panel {
            x0: 10,
            y0: 10,
            w: 30,
            h: 20,
            xmin: 0.0,
            xmax: 1.0,
            ymin: 0.0,
            ymax: 1.0,
        };
        p.dot(&mut img, 0.5, 0.5, 1.0, RED);
        assert_eq!(*img.get_pixel(25, 20), RED);
        // Far outside the image: no panic.
        line(&mut img, -100.0, -100.0, 500.0, 300.0, BLUE, 3);
        disc(&mut img, f64::NAN, 0.0, 3.0, BLUE);
        text(&mut img, 0, 0, "1.5-x", 1, BLACK);
        assert_eq!(*img.get_pixel(1, 0), BLACK); // the top bar of "1" is its middle pixel
        assert_eq!(format_tick(2.0), "2");
        assert_eq!(format_tick(0.5), "0.5");
    }
}
