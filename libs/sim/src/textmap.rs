//! Text maps (docs/environments.md, "Text maps"): one character a cell, rows top to bottom, after a
//! header line naming the domain and `key=value` options. Parsing and printing round-trip every
//! generated layout and every mid-episode state.
//!
//! Beyond the options of docs/environments.md the header may carry the state a grid cannot show:
//! `step=N` (the step counter), `carrying=red|blue` (Placement), `inventory=wood,plank,…` and
//! `used=toolshed,…` (Crafting: tools used on the last step, which the observation shows) and
//! `under=w|g|i|T|W|F` (Crafting: the object the agent stands on). They are printed only when
//! they differ from a fresh layout, so generated layouts print with the plain header.

use std::fmt;

use crate::core::*;
use crate::env::Env;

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

pub(crate) fn err<T>(
    line: usize,
    column: usize,
    message: impl Into<String>,
) -> Result<T, MapError> {
    Err(MapError {
        line,
        column,
        message: message.into(),
    })
}

pub(crate) fn parse_bool(v: &str) -> Option<bool> {
    match v {
        "true" | "1" => Some(true),
        "false" | "0" => Some(false),
        _ => None,
    }
}

/// The rows of a state, agent drawn as `>v<^` over whatever lies under it.
pub fn rows(env: &Env) -> Vec<String> {
    env.map_rows()
}

/// The header line: domain, options, and whatever state the grid cannot show.
pub fn header(env: &Env) -> String {
    env.map_header()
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

/// What the shared part of the parser hands a domain's: the grid's size, its cells (the
/// agent's as '.'), the agent, and the header's options.
pub struct MapParts<'a> {
    pub width: usize,
    pub height: usize,
    pub cells: Vec<char>,
    pub agent: u16,
    pub dir: u8,
    /// (key, value, column of the key)
    pub options: &'a [(&'a str, &'a str, usize)],
}

impl MapParts<'_> {
    /// The 1-based line and column of a cell.
    pub fn at(&self, cell: usize) -> (usize, usize) {
        (cell / self.width + 2, cell % self.width + 1)
    }
}

/// A map fixes its layout, so the smallest sizes random layouts need (ring placement, a start
/// block) do not apply (the largest did, before); the episode must still have steps left.
pub(crate) fn check_steps(max_steps: u32, step: u32) -> Result<(), MapError> {
    if max_steps == 0 {
        return err(1, 1, "max_steps must be positive");
    }
    if step >= max_steps {
        return err(
            1,
            1,
            format!("step {step} is past the episode's end (max_steps {max_steps})"),
        );
    }
    Ok(())
}

struct Header<'a> {
    domain: Domain,
    /// (key, value, column of the key)
    options: Vec<(&'a str, &'a str, usize)>,
}

fn parse_header(line: &str) -> Result<Header<'_>, MapError> {
    let mut words = Vec::new();
    let mut start = None;
    for (i, ch) in line
        .char_indices()
        .chain(std::iter::once((line.len(), ' ')))
    {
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
        return err(
            1,
            1,
            format!(
                "empty header: expected a domain ({}) and options",
                Domain::names()
            ),
        );
    };
    let Some(domain) = Domain::parse(first) else {
        return err(
            1,
            1,
            format!(
                "unknown domain '{first}' (expected one of {})",
                Domain::names()
            ),
        );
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
            return err(
                y + 2,
                n.min(width) + 1,
                format!("row has {n} cells, the first row has {width}"),
            );
        }
    }
    if width < 3 {
        return err(2, 1, "a map needs at least 3 columns");
    }
    let height = rows.len();
    // The limits every config and `env sample` apply; a cell index must also fit in a u16.
    if width > MAX_SIDE || height > MAX_SIDE {
        return err(
            2,
            1,
            format!("a map is at most {MAX_SIDE}×{MAX_SIDE} cells, this one is {width}×{height}"),
        );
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
                    return err(
                        line,
                        column,
                        "the agent stands on the border, which must be wall '#'",
                    );
                }
                agent = Some(((y * width + x) as u16, dir as u8));
                cells.push('.');
                continue;
            }
            if border && ch != '#' {
                return err(
                    line,
                    column,
                    format!("the border must be wall '#', got '{ch}'"),
                );
            }
            cells.push(ch);
        }
    }
    let Some((agent, dir)) = agent else {
        return err(2, 1, "no agent (one of > v < ^)");
    };
    let parts = MapParts {
        width,
        height,
        cells,
        agent,
        dir,
        options: &header.options,
    };
    Env::from_map(header.domain, &parts)
}

pub(crate) fn parse_num<T: std::str::FromStr>(v: &str, column: usize) -> Result<T, MapError> {
    v.parse().map_err(|_| MapError {
        line: 1,
        column,
        message: format!("expected a whole number, got '{v}'"),
    })
}

pub(crate) fn bad_bool(k: &str, v: &str, column: usize) -> MapError {
    MapError {
        line: 1,
        column,
        message: format!("{k} must be true or false, got '{v}'"),
    }
}
