//! Rendering a state: coloured text for the terminal, and a PNG picture (Minigrid's look:
//! black floor, grey walls, the agent as a red triangle pointing where it faces; each domain's
//! objects as its `DomainModel::glyph` says).

use std::io::Write;

use crate::domain::{Glyph, Rgb};
use crate::env::Env;
use crate::textmap;

const FLOOR: Rgb = [0, 0, 0];
const GRID_LINE: Rgb = [60, 60, 60];
const WALL: Rgb = [100, 100, 100];
const ZONE: Rgb = [20, 80, 20];
const ZONE_TEXT: Rgb = [80, 200, 80];
const AGENT: Rgb = [255, 40, 40];

fn ansi(rgb: Rgb, text: &str) -> String {
    format!("\x1b[38;2;{};{};{}m{}\x1b[0m", rgb[0], rgb[1], rgb[2], text)
}

/// The text map with colours (header line plain), for a terminal; plain text when `color` is
/// false (output to a pipe or file).
pub fn terminal(env: &Env, color: bool) -> String {
    if !color {
        return textmap::print(env);
    }
    let mut out = textmap::header(env);
    out.push('\n');
    for (y, row) in textmap::rows(env).iter().enumerate() {
        for (x, ch) in row.chars().enumerate() {
            let s = ch.to_string();
            let colored = match (ch, env.glyph(ch, x, y)) {
                ('>' | 'v' | '<' | '^', _) => ansi(AGENT, &s),
                (_, Glyph::Wall) => ansi(WALL, &s),
                (_, Glyph::Disc(c) | Glyph::Item(c) | Glyph::Block(c)) => ansi(c, &s),
                ('.', Glyph::Floor) if env.is_zone(x, y) => ansi(ZONE_TEXT, "."),
                _ => s,
            };
            out.push_str(&colored);
        }
        out.push('\n');
    }
    out
}

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Self {
        Canvas {
            w,
            h,
            px: vec![0; w * h * 3],
        }
    }

    fn put(&mut self, x: usize, y: usize, c: Rgb) {
        if x < self.w && y < self.h {
            let i = (y * self.w + x) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x0: usize, y0: usize, w: usize, h: usize, c: Rgb) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.put(x, y, c);
            }
        }
    }

    /// Fills the pixels of a cell of side `s` at (x0, y0) for which `inside(u, v)` holds,
    /// u and v in [0, 1] across the cell.
    fn shape(&mut self, x0: usize, y0: usize, s: usize, c: Rgb, inside: impl Fn(f32, f32) -> bool) {
        for y in 0..s {
            for x in 0..s {
                let (u, v) = ((x as f32 + 0.5) / s as f32, (y as f32 + 0.5) / s as f32);
                if inside(u, v) {
                    self.put(x0 + x, y0 + y, c);
                }
            }
        }
    }

    fn circle(&mut self, x0: usize, y0: usize, s: usize, r: f32, c: Rgb) {
        self.shape(x0, y0, s, c, |u, v| {
            (u - 0.5).powi(2) + (v - 0.5).powi(2) <= r * r
        });
    }

    fn agent(&mut self, x0: usize, y0: usize, s: usize, dir: u8) {
        // A triangle pointing east, rotated to the direction.
        self.shape(x0, y0, s, AGENT, |u, v| {
            let (a, b) = match dir {
                0 => (u, v),
                1 => (v, 1.0 - u),
                2 => (1.0 - u, 1.0 - v),
                _ => (1.0 - v, u),
            };
            (0.12..=0.88).contains(&a) && (b - 0.5).abs() <= 0.38 * (0.88 - a) / 0.76
        });
    }
}

/// Draws the state as a PNG (32 pixels a cell, an inventory strip below the grid).
pub fn png<W: Write>(env: &Env, out: W) -> Result<(), png::EncodingError> {
    const S: usize = 32;
    let rows = textmap::rows(env);
    let (gw, gh) = (rows[0].chars().count(), rows.len());
    let strip = S / 2 + 4;
    let mut cv = Canvas::new(gw * S, gh * S + strip);
    for (y, row) in rows.iter().enumerate() {
        for (x, ch) in row.chars().enumerate() {
            let (x0, y0) = (x * S, y * S);
            let glyph = env.glyph(ch, x, y);
            let zone = glyph != Glyph::Wall && env.is_zone(x, y);
            cv.rect(x0, y0, S, S, GRID_LINE);
            cv.rect(
                x0 + 1,
                y0 + 1,
                S - 1,
                S - 1,
                if zone { ZONE } else { FLOOR },
            );
            match glyph {
                Glyph::Wall => cv.rect(x0, y0, S, S, WALL),
                Glyph::Disc(c) => cv.circle(x0, y0, S, 0.3, c),
                Glyph::Item(c) => cv.circle(x0, y0, S, 0.25, c),
                Glyph::Block(c) => cv.rect(x0 + S / 5, y0 + S / 5, S * 3 / 5, S * 3 / 5, c),
                Glyph::Floor => {}
            }
        }
    }
    let (ax, ay, dir) = env.agent();
    // An object under the agent shows as a small mark in the corner.
    if let Some(c) = env.under_agent_color() {
        cv.rect(ax * S + 2, ay * S + 2, S / 4, S / 4, c);
    }
    cv.agent(ax * S, ay * S, S, dir);
    // Inventory strip: carried ball (Placement) or held items (Crafting).
    let y0 = gh * S + 2;
    let side = S / 2;
    let colors = env.inventory_colors();
    for (i, c) in colors.into_iter().enumerate() {
        cv.rect(2 + i * (side + 2), y0, side, side, c);
    }
    let mut enc = png::Encoder::new(out, cv.w as u32, cv.h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header()?;
    writer.write_image_data(&cv.px)?;
    writer.finish()
}
