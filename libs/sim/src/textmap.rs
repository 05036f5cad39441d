//! Text maps (ENVIRONMENTS.md, "Text maps"): one character a cell, rows top to bottom, after a
//! header line naming the domain and `key=value` options. Parsing and printing round-trip every
//! generated layout and every mid-episode state.
//!
//! Beyond the options of ENVIRONMENTS.md the header may carry the state a grid cannot show:
//! `step=N` (the step counter), `carrying=red|blue` (Placement), `inventory=wood,plank,…` and
//! `used=toolshed,…` (Crafting: tools used on the last step, which the observation shows) and
//! `under=w|g|i|T|W|F` (Crafting: the object the agent stands on). They are printed only when
//! they differ from a fresh layout, so generated layouts print with the plain header.

use std::fmt;

use crate::core::*;
use crate::crafting::{self, CraftTask, Crafting, CraftingConfig};
use crate::env::Env;
use crate::placement::{self, Placement, PlacementConfig, PlacementLayout, PlacementState, PlacementTask, CARRIED};

/// A malformed map, located by 1-based line and column.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("line {line}, column {column}: {message}")]
pub struct MapError {
    pub line: usize,
    pub column: usize,
    pub message: String,
}

/// The longest side of a text map, as of any environment a config builds.
pub const MAX_SIDE: usize = 64;

fn err<T>(line: usize, column: usize, message: impl Into<String>) -> Result<T, MapError> {
    Err(MapError { line, column, message: message.into() })
}

fn crafting_char(id: u8) -> char {
    match id {
        OBS_WALL => '#',
        4 => 'w',
        5 => 'g',
        6 => 'i',
        7 => 'T',
        8 => 'W',
        9 => 'F',
        _ => '.',
    }
}

fn crafting_id(c: char) -> Option<u8> {
    Some(match c {
        '#' => OBS_WALL,
        '.' => OBS_EMPTY,
        'w' => 4,
        'g' => 5,
        'i' => 6,
        'T' => 7,
        'W' => 8,
        'F' => 9,
        _ => return None,
    })
}

fn parse_bool(v: &str) -> Option<bool> {
    match v {
        "true" | "1" => Some(true),
        "false" | "0" => Some(false),
        _ => None,
    }
}

/// The rows of a state, agent drawn as `>v<^` over whatever lies under it.
pub fn rows(env: &Env) -> Vec<String> {
    match env {
        Env::Placement(e) => {
            let l = &e.layout;
            (0..l.height)
                .map(|y| {
                    (0..l.width)
                        .map(|x| {
                            let c = l.cell(x, y);
                            if c == e.state.agent {
                                AGENT_CHARS[e.state.dir as usize]
                            } else if l.walls[c as usize] {
                                '#'
                            } else {
                                match e.state.ball_at(c) {
                                    Some(placement::RED) => 'r',
                                    Some(_) => 'b',
                                    None => '.',
                                }
                            }
                        })
                        .collect()
                })
                .collect()
        }
        Env::Crafting(e) => {
            let w = e.width();
            e.grid
                .chunks(w)
                .enumerate()
                .map(|(y, row)| row.iter().enumerate().map(|(x, &id)| if y * w + x == e.agent as usize { AGENT_CHARS[e.dir as usize] } else { crafting_char(id) }).collect())
                .collect()
        }
    }
}

/// The header line: domain, options, and whatever state the grid cannot show.
pub fn header(env: &Env) -> String {
    match env {
        Env::Placement(e) => {
            let c = &e.config;
            let mut h = format!("placement task={} max_steps={} sticky={}", c.task.name(), c.max_steps, c.sticky);
            if c.curriculum {
                h.push_str(" curriculum=true");
            }
            if e.step_count > 0 {
                h.push_str(&format!(" step={}", e.step_count));
            }
            if let Some(b) = e.state.carrying() {
                h.push_str(&format!(" carrying={}", placement::SKILL_NAMES[b]));
            }
            h
        }
        Env::Crafting(e) => {
            let c = &e.config;
            let mut h = format!("crafting task={} max_steps={} ring={} dist_bonus={}", c.task.name(), c.max_steps, c.ring, c.dist_bonus);
            if e.step_count > 0 {
                h.push_str(&format!(" step={}", e.step_count));
            }
            let inv = e.inventory();
            if !inv.is_empty() {
                h.push_str(&format!(" inventory={}", inv.join(",")));
            }
            let used: Vec<&str> = (3..6u8).filter(|&g| e.flags & crafting::skill_bit(g) != 0).map(|g| crafting::SKILL_NAMES[g as usize]).collect();
            if !used.is_empty() {
                h.push_str(&format!(" used={}", used.join(",")));
            }
            let under = e.grid[e.agent as usize];
            if under != OBS_EMPTY {
                h.push_str(&format!(" under={}", crafting_char(under)));
            }
            h
        }
    }
}

/// The whole map: header line, then the rows, each line ending in a newline.
pub fn print(env: &Env) -> String {
    let mut s = header(env);
    s.push('\n');
    for r in rows(env) {
        s.push_str(&r);
        s.push('\n');
    }
    s
}

impl fmt::Display for Env {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&print(self))
    }
}

struct Header<'a> {
    domain: Domain,
    /// (key, value, column of the key)
    options: Vec<(&'a str, &'a str, usize)>,
}

fn parse_header(line: &str) -> Result<Header<'_>, MapError> {
    let mut words = Vec::new();
    let mut start = None;
    for (i, ch) in line.char_indices().chain(std::iter::once((line.len(), ' '))) {
        match (ch == ' ' || ch == '\t', start) {
            (false, None) => start = Some(i),
            (true, Some(s)) => {
                words.push((&line[s..i], s + 1));
                start = None;
            }
            _ => {}
        }
    }
    let Some(&(first, _)) = words.first() else {
        return err(1, 1, "empty header: expected 'placement' or 'crafting' and options");
    };
    let Some(domain) = Domain::parse(first) else {
        return err(1, 1, format!("unknown domain '{first}' (expected placement or crafting)"));
    };
    let mut options = Vec::new();
    for &(w, c) in &words[1..] {
        let Some((k, v)) = w.split_once('=') else {
            return err(1, c, format!("expected key=value, got '{w}'"));
        };
        if options.iter().any(|(k2, _, _)| *k2 == k) {
            return err(1, c, format!("option '{k}' given twice"));
        }
        options.push((k, v, c));
    }
    Ok(Header { domain, options })
}

/// Parses a text map into an environment in that state.
pub fn parse(text: &str) -> Result<Env, MapError> {
    let mut lines = text.lines();
    let header = parse_header(lines.next().unwrap_or(""))?;
    let rows: Vec<&str> = lines.map(|l| l.trim_end_matches('\r')).collect();
    let rows: Vec<&str> = match rows.iter().rposition(|r| !r.trim().is_empty()) {
        Some(last) => rows[..=last].to_vec(),
        None => Vec::new(),
    };
    if rows.len() < 3 {
        return err(rows.len() + 2, 1, "a map needs at least 3 rows");
    }
    let width = rows[0].chars().count();
    for (y, r) in rows.iter().enumerate() {
        let n = r.chars().count();
        if n != width {
            return err(y + 2, n.min(width) + 1, format!("row has {n} cells, the first row has {width}"));
        }
    }
    if width < 3 {
        return err(2, 1, "a map needs at least 3 columns");
    }
    let height = rows.len();
    // The limits every config and `env sample` apply; a cell index must also fit in a u16.
    if width > MAX_SIDE || height > MAX_SIDE {
        return err(2, 1, format!("a map is at most {MAX_SIDE}×{MAX_SIDE} cells, this one is {width}×{height}"));
    }
    let mut agent = None;
    let mut cells = Vec::with_capacity(width * height);
    for (y, r) in rows.iter().enumerate() {
        for (x, ch) in r.chars().enumerate() {
            let (line, column) = (y + 2, x + 1);
            let border = x == 0 || y == 0 || x == width - 1 || y == height - 1;
            if let Some(dir) = AGENT_CHARS.iter().position(|&a| a == ch) {
                if agent.is_some() {
                    return err(line, column, "a second agent");
                }
                if border {
                    return err(line, column, "the agent stands on the border, which must be wall '#'");
                }
                agent = Some(((y * width + x) as u16, dir as u8));
                cells.push('.');
                continue;
            }
            if border && ch != '#' {
                return err(line, column, format!("the border must be wall '#', got '{ch}'"));
            }
            cells.push(ch);
        }
    }
    let Some((agent, dir)) = agent else {
        return err(2, 1, "no agent (one of > v < ^)");
    };
    let at = |cell: usize| (cell / width + 2, cell % width + 1);
    match header.domain {
        Domain::Placement => {
            let mut config = PlacementConfig { width, ..Default::default() };
            let mut step_count = 0;
            let mut carrying = None;
            for &(k, v, c) in &header.options {
                match k {
                    "task" => {
                        config.task =
                            PlacementTask::parse(v).ok_or_else(|| MapError { line: 1, column: c, message: format!("unknown placement task '{v}' (known: red, blue, both)") })?
                    }
                    "max_steps" => config.max_steps = parse_num(v, c)?,
                    "step" => step_count = parse_num(v, c)?,
                    "sticky" => config.sticky = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                    "curriculum" => config.curriculum = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                    "carrying" => {
                        carrying = Some(match v {
                            "red" => placement::RED,
                            "blue" => placement::BLUE,
                            _ => return err(1, c, format!("carrying must be red or blue, got '{v}'")),
                        })
                    }
                    _ => return err(1, c, format!("unknown placement option '{k}' (known: task, max_steps, sticky, curriculum, step, carrying)")),
                }
            }
            // A map fixes its layout, so the smallest sizes random layouts need (ring
            // placement, a start block) do not apply; the largest did, above.
            if config.max_steps == 0 {
                return err(1, 1, "max_steps must be positive");
            }
            if step_count >= config.max_steps {
                return err(1, 1, format!("step {step_count} is past the episode's end (max_steps {})", config.max_steps));
            }
            let mut walls = vec![false; width * height];
            let mut balls = [None, None];
            for (i, &ch) in cells.iter().enumerate() {
                let (line, column) = at(i);
                match ch {
                    '#' => walls[i] = true,
                    '.' => {}
                    'r' | 'b' => {
                        let b = if ch == 'r' { placement::RED } else { placement::BLUE };
                        if balls[b].is_some() {
                            return err(line, column, format!("a second {} ball", placement::SKILL_NAMES[b]));
                        }
                        balls[b] = Some(i as u16);
                    }
                    _ => return err(line, column, format!("unknown placement cell '{ch}' (expected # . r b or > v < ^)")),
                }
            }
            let mut state = PlacementState { agent, dir, balls: [CARRIED, CARRIED] };
            for (b, &ball) in balls.iter().enumerate() {
                match (ball, carrying == Some(b)) {
                    (Some(cell), false) => state.balls[b] = cell,
                    (None, true) => {}
                    (Some(cell), true) => {
                        let (line, column) = at(cell as usize);
                        return err(line, column, format!("the {} ball is on the grid and carried", placement::SKILL_NAMES[b]));
                    }
                    (None, false) => return err(2, 1, format!("no {} ball ('{}')", placement::SKILL_NAMES[b], if b == 0 { 'r' } else { 'b' })),
                }
            }
            let layout = PlacementLayout { width, height, walls, sticky: config.sticky };
            Ok(Env::Placement(Placement { config, layout, state, step_count }))
        }
        Domain::Crafting => {
            let mut config = CraftingConfig { width, height, ..Default::default() };
            let mut step_count = 0;
            let mut flags = 0u16;
            let mut under = OBS_EMPTY;
            for &(k, v, c) in &header.options {
                match k {
                    "task" => {
                        config.task = CraftTask::parse(v).ok_or_else(|| MapError {
                            line: 1,
                            column: c,
                            message: format!("unknown crafting task '{v}' (known: {}, {})", crafting::SKILL_NAMES.join(", "), crafting::PRODUCT_NAMES.join(", ")),
                        })?
                    }
                    "max_steps" => config.max_steps = parse_num(v, c)?,
                    "step" => step_count = parse_num(v, c)?,
                    "ring" => config.ring = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                    "dist_bonus" => config.dist_bonus = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                    "inventory" => {
                        for item in v.split(',').filter(|s| !s.is_empty()) {
                            if let Some(g) = crafting::SKILL_NAMES[..3].iter().position(|n| *n == item) {
                                flags |= crafting::skill_bit(g as u8);
                            } else if let Some(p) = crafting::PRODUCT_NAMES.iter().position(|n| *n == item) {
                                flags |= crafting::product_bit(p as u8);
                            } else {
                                return err(1, c, format!("unknown inventory item '{item}'"));
                            }
                        }
                    }
                    "used" => {
                        for tool in v.split(',').filter(|s| !s.is_empty()) {
                            match crafting::SKILL_NAMES[3..].iter().position(|n| *n == tool) {
                                Some(t) => flags |= crafting::skill_bit(3 + t as u8),
                                None => return err(1, c, format!("unknown tool '{tool}' (known: toolshed, workbench, factory)")),
                            }
                        }
                    }
                    "under" => {
                        under = match v.chars().next().and_then(crafting_id) {
                            Some(id) if v.len() == 1 && id != OBS_WALL => id,
                            _ => return err(1, c, format!("under must be one of . w g i T W F, got '{v}'")),
                        }
                    }
                    _ => return err(1, c, format!("unknown crafting option '{k}' (known: task, max_steps, ring, dist_bonus, step, inventory, used, under)")),
                }
            }
            // A map fixes its layout, so the smallest sizes random layouts need (ring
            // placement, a start block) do not apply; the largest did, above.
            if config.max_steps == 0 {
                return err(1, 1, "max_steps must be positive");
            }
            if step_count >= config.max_steps {
                return err(1, 1, format!("step {step_count} is past the episode's end (max_steps {})", config.max_steps));
            }
            let mut grid = Vec::with_capacity(width * height);
            for (i, &ch) in cells.iter().enumerate() {
                let (line, column) = at(i);
                match crafting_id(ch) {
                    Some(id) => grid.push(id),
                    None => return err(line, column, format!("unknown crafting cell '{ch}' (expected # . w g i T W F or > v < ^)")),
                }
            }
            grid[agent as usize] = under;
            Ok(Env::Crafting(Crafting::from_parts(config, grid, agent, dir, flags, step_count)))
        }
    }
}

fn parse_num<T: std::str::FromStr>(v: &str, column: usize) -> Result<T, MapError> {
    v.parse().map_err(|_| MapError { line: 1, column, message: format!("expected a whole number, got '{v}'") })
}

fn bad_bool(k: &str, v: &str, column: usize) -> MapError {
    MapError { line: 1, column, message: format!("{k} must be true or false, got '{v}'") }
}
