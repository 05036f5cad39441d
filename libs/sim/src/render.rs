//! Rendering a state: coloured text for the terminal, and a PNG picture (Minigrid's look:
//! black floor, grey walls, the agent as a red triangle pointing where it faces).

use std::io::Write;

use crate::env::Env;
use crate::textmap;

type Rgb = [u8; 3];

const FLOOR: Rgb = [0, 0, 0];
const GRID_LINE: Rgb = [60, 60, 60];
const WALL: Rgb = [100, 100, 100];
const ZONE: Rgb = [20, 80, 20];
const AGENT: Rgb = [255, 40, 40];
const RED: Rgb = [230, 30, 30];
const BLUE: Rgb = [40, 80, 240];
/// Wood, grass, iron, toolshed, workbench, factory.
const CRAFT: [Rgb; 6] = [[139, 90, 43], [60, 200, 60], [190, 190, 200], [230, 140, 30], [150, 70, 200], [210, 200, 40]];
/// Products, for the inventory strip.
const PRODUCT: Rgb = [240, 240, 240];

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
            let colored = match ch {
                '#' => ansi(WALL, "#"),
                '>' | 'v' | '<' | '^' => ansi(AGENT, &s),
                'r' => ansi(RED, "r"),
                'b' => ansi(BLUE, "b"),
                'w' => ansi(CRAFT[0], "w"),
                'g' => ansi(CRAFT[1], "g"),
                'i' => ansi(CRAFT[2], "i"),
                'T' => ansi(CRAFT[3], "T"),
                'W' => ansi(CRAFT[4], "W"),
                'F' => ansi(CRAFT[5], "F"),
                '.' if matches!(env, Env::Placement(_)) && x <= crate::placement::ZONE_MAX_X && y > 0 => ansi([80, 200, 80], "."),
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
        Canvas { w, h, px: vec![0; w * h * 3] }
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
        self.shape(x0, y0, s, c, |u, v| (u - 0.5).powi(2) + (v - 0.5).powi(2) <= r * r);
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
            let zone = matches!(env, Env::Placement(_)) && x <= crate::placement::ZONE_MAX_X;
            cv.rect(x0, y0, S, S, GRID_LINE);
            cv.rect(x0 + 1, y0 + 1, S - 1, S - 1, if zone && ch != '#' { ZONE } else { FLOOR });
            match ch {
                '#' => cv.rect(x0, y0, S, S, WALL),
                'r' => cv.circle(x0, y0, S, 0.3, RED),
                'b' => cv.circle(x0, y0, S, 0.3, BLUE),
                'w' | 'g' | 'i' => {
                    let k = "wgi".find(ch).unwrap();
                    cv.circle(x0, y0, S, 0.25, CRAFT[k]);
                }
                'T' | 'W' | 'F' => {
                    let k = 3 + "TWF".find(ch).unwrap();
                    cv.rect(x0 + S / 5, y0 + S / 5, S * 3 / 5, S * 3 / 5, CRAFT[k]);
                }
                _ => {}
            }
        }
    }
    let (ax, ay, dir) = env.agent();
    if let Env::Crafting(e) = env {
        // An object under the agent shows as a small mark in the corner.
        if let Some(k) = crate::crafting::object_kind(e.grid[e.agent as usize]) {
            cv.rect(ax * S + 2, ay * S + 2, S / 4, S / 4, CRAFT[k as usize]);
        }
    }
    cv.agent(ax * S, ay * S, S, dir);
    // Inventory strip: carried ball (Placement) or held items (Crafting).
    let y0 = gh * S + 2;
    let side = S / 2;
    let mut colors: Vec<Rgb> = Vec::new();
    match env {
        Env::Placement(e) => {
            if let Some(b) = e.state.carrying() {
                colors.push(if b == 0 { RED } else { BLUE });
            }
        }
        Env::Crafting(e) => {
            for g in 0..3u8 {
                if e.flags & crate::crafting::skill_bit(g) != 0 {
                    colors.push(CRAFT[g as usize]);
                }
            }
            for p in 0..8u8 {
                if e.flags & crate::crafting::product_bit(p) != 0 {
                    colors.push(PRODUCT);
                }
            }
        }
    }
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
