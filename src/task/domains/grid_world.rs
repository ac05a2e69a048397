//! Grid worlds, by default BURLAP's 11 x 11 four-rooms layout (docs/design.md §3.2).
//!
//! Maps are ASCII (`#` wall, `.` free, `S` start, `G` goal; the top line is the highest y;
//! spaces between cells are ignored, `;` starts a comment line). Actions north, south, east,
//! west; the chosen direction happens with probability `p` and each other with `(1-p)/3`; a move
//! into a wall or off the grid stays put. Entering the goal pays 0 and returns to the start; every
//! other transition pays -1. The goal cell is never occupied, so it is not a state.
//! States are the free cells but the goal, numbered row by row from y = 0 (x increasing).

use super::DomainError;
use crate::task::mdp::{Mdp, MdpBuilder};

/// The built-in four-rooms map.
pub const FOUR_ROOMS: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/four-rooms.txt"));
/// BURLAP's `setProbSucceedTransitionDynamics(0.8)`.
pub const DEFAULT_P: f64 = 0.8;

/// Action directions (dx, dy), indexed by action id.
const MOVES: [(i64, i64); 4] = [(0, 1), (0, -1), (1, 0), (-1, 0)];
const ACTION_NAMES: [&str; 4] = ["north", "south", "east", "west"];

/// A parsed grid map.
#[derive(Clone, Debug, PartialEq)]
pub struct GridMap {
    /// Width (x runs 0..width, east).
    pub width: usize,
    /// Height (y runs 0..height, north).
    pub height: usize,
    /// `wall[y][x]`.
    pub wall: Vec<Vec<bool>>,
    /// Start cell (x, y).
    pub start: (usize, usize),
    /// Goal cell (x, y).
    pub goal: (usize, usize),
}

impl GridMap {
    /// Parse an ASCII map. `source` names the text in error messages (a file name).
    pub fn parse(text: &str, source: &str) -> Result<GridMap, DomainError> {
        let mut rows: Vec<(usize, Vec<char>)> = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let t = line.trim();
            if t.is_empty() || t.starts_with(';') {
                continue;
            }
            let cells: Vec<char> = t.chars().filter(|c| !c.is_whitespace()).collect();
            if let Some((col, c)) = cells.iter().enumerate().find(|(_, c)| !"#.SG".contains(**c)) {
                return Err(DomainError::Map {
                    file: source.into(),
                    line: i + 1,
                    message: format!("cell {col}: unexpected character {c:?} (use # . S G)"),
                });
            }
            if let Some((_, first)) = rows.first() {
                if first.len() != cells.len() {
                    return Err(DomainError::Map {
                        file: source.into(),
                        line: i + 1,
                        message: format!("row has {} cells, the first row has {}", cells.len(), first.len()),
                    });
                }
            }
            rows.push((i + 1, cells));
        }
        let map_err = |message: String| DomainError::Map { file: source.into(), line: 0, message };
        if rows.is_empty() {
            return Err(map_err("the map is empty".into()));
        }
        let height = rows.len();
        let width = rows[0].1.len();
        let mut wall = vec![vec![false; width]; height];
        let (mut start, mut goal) = (Vec::new(), Vec::new());
        for (r, (_, cells)) in rows.iter().enumerate() {
            let y = height - 1 - r;
            for (x, &c) in cells.iter().enumerate() {
                match c {
                    '#' => wall[y][x] = true,
                    'S' => start.push((x, y)),
                    'G' => goal.push((x, y)),
                    _ => {}
                }
            }
        }
        if start.len() != 1 {
            return Err(map_err(format!("the map needs exactly one S, it has {}", start.len())));
        }
        if goal.len() != 1 {
            return Err(map_err(format!("the map needs exactly one G, it has {}", goal.len())));
        }
        Ok(GridMap { width, height, wall, start: start[0], goal: goal[0] })
    }

    fn free(&self, x: i64, y: i64) -> bool {
        x >= 0
            && y >= 0
            && (x as usize) < self.width
            && (y as usize) < self.height
            && !self.wall[y as usize][x as usize]
    }
}

/// Build the grid-world MDP for `map` with success probability `p`, named `name`.
pub fn build(map: &GridMap, p: f64, name: String) -> Result<Mdp, DomainError> {
    if !(0.0..=1.0).contains(&p) {
        return Err(DomainError::Parameter {
            param: "p".into(),
            message: format!("success probability {p} is not in [0, 1]"),
        });
    }
    let mut id = vec![vec![usize::MAX; map.width]; map.height];
    let mut cells = Vec::new();
    for (y, row) in id.iter_mut().enumerate() {
        for (x, slot) in row.iter_mut().enumerate() {
            if !map.wall[y][x] && (x, y) != map.goal {
                *slot = cells.len();
                cells.push((x, y));
            }
        }
    }
    let start = id[map.start.1][map.start.0];
    let mut b = MdpBuilder::new(name, cells.len(), 4);
    b.start(start);
    b.labels(cells.iter().map(|(x, y)| format!("({x},{y})")).collect());
    b.action_names(ACTION_NAMES.iter().map(|s| s.to_string()).collect());
    let other = (1.0 - p) / 3.0;
    for (s, &(x, y)) in cells.iter().enumerate() {
        for a in 0..4 {
            for (d, &(dx, dy)) in MOVES.iter().enumerate() {
                let q = if d == a { p } else { other };
                if q == 0.0 {
                    continue;
                }
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                let (tx, ty) = if map.free(nx, ny) { (nx as usize, ny as usize) } else { (x, y) };
                let (next, reward) = if (tx, ty) == map.goal { (start, 0.0) } else { (id[ty][tx], -1.0) };
                b.transition(s, a, next, q, Some(reward))?;
            }
        }
    }
    Ok(b.build()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_rooms_layout() {
        let m = GridMap::parse(FOUR_ROOMS, "four-rooms").unwrap();
        assert_eq!((m.width, m.height), (11, 11));
        assert_eq!(m.start, (0, 0));
        assert_eq!(m.goal, (10, 10));
        let walls: usize = m.wall.iter().flatten().filter(|&&w| w).count();
        assert_eq!(walls, 17);
        for door in [(1, 5), (8, 4), (5, 1), (5, 8)] {
            assert!(!m.wall[door.1][door.0]);
        }
    }

    #[test]
    fn bad_maps_name_the_line() {
        let e = GridMap::parse("S..\n.x.\n..G\n", "m.txt").unwrap_err().to_string();
        assert_eq!(e, "m.txt:2: cell 1: unexpected character 'x' (use # . S G)");
        let e = GridMap::parse("S..\n..\n..G\n", "m.txt").unwrap_err().to_string();
        assert_eq!(e, "m.txt:2: row has 2 cells, the first row has 3");
        let e = GridMap::parse("...\n..G\n", "m.txt").unwrap_err().to_string();
        assert!(e.contains("exactly one S"), "{e}");
    }
}
