//! Block Dude, BURLAP level 1 (docs/design.md §3.3), as a continuing task.
//!
//! The level is ASCII (top line is the highest y): `#` brick, `.` empty, `B` block, `E` exit,
//! `<` / `>` the agent facing west / east. Five deterministic actions with BURLAP v2 semantics
//! (`up`, `east`, `west`, `pickup`, `putdown`); see [`Level::step`]. Blocks are interchangeable,
//! anything outside the map's x range is solid.
//!
//! The episodic puzzle is analysed first (configurations reachable from the start, exit
//! included; dead ends, from which the exit cannot be reached). The continuing MDP then pays +1
//! on the transition onto the exit and restarts, pays -1 otherwise, and sends every action of a
//! dead-end configuration back to the start. Its states are the configurations reachable from
//! the start under these dynamics, numbered breadth-first.

use super::DomainError;
use crate::task::mdp::{Mdp, MdpBuilder};
use std::collections::{HashMap, HashSet, VecDeque};

/// BURLAP level 1.
pub const LEVEL_1: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/block-dude-1.txt"));

const ACTION_NAMES: [&str; 5] = ["up", "east", "west", "pickup", "putdown"];
const UP: usize = 0;
const EAST: usize = 1;
const WEST: usize = 2;
const PICKUP: usize = 3;
const PUTDOWN: usize = 4;

/// One configuration of the puzzle.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Config {
    /// Agent x.
    pub x: i32,
    /// Agent y.
    pub y: i32,
    /// Facing: -1 west, +1 east.
    pub dir: i32,
    /// Whether the agent carries a block (it sits at (x, y+1) and is listed in `blocks`).
    pub holding: bool,
    /// Block positions, sorted (blocks are interchangeable).
    pub blocks: Vec<(i32, i32)>,
}

impl Config {
    /// Human-readable label, for example `agent=(15,1,east) holding=no blocks=(9,1),(13,1)`.
    pub fn label(&self) -> String {
        let blocks: Vec<String> = self.blocks.iter().map(|(x, y)| format!("({x},{y})")).collect();
        format!(
            "agent=({},{},{}) holding={} blocks={}",
            self.x,
            self.y,
            if self.dir < 0 { "west" } else { "east" },
            if self.holding { "yes" } else { "no" },
            blocks.join(",")
        )
    }
}

/// A Block Dude level: bricks, exit and initial configuration.
#[derive(Clone, Debug)]
pub struct Level {
    width: i32,
    bricks: HashSet<(i32, i32)>,
    exit: (i32, i32),
    start: Config,
}

/// Counts that characterise a level (docs/design.md §3.3 gives level 1's).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Analysis {
    /// Configurations reachable from the start in the episodic puzzle (exit included).
    pub configurations: usize,
    /// Of those, the dead ends (the exit cannot be reached).
    pub dead_ends: usize,
    /// Length of the shortest solution.
    pub shortest_solution: Option<usize>,
    /// States of the continuing MDP.
    pub states: usize,
    /// Dead-end states of the continuing MDP.
    pub dead_end_states: usize,
}

impl Level {
    /// Parse a level; `source` names it in error messages.
    pub fn parse(text: &str, source: &str) -> Result<Level, DomainError> {
        let rows: Vec<(usize, &str)> = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with(';'))
            .collect();
        let err = |line: usize, message: String| DomainError::Map { file: source.into(), line, message };
        if rows.is_empty() {
            return Err(err(0, "the level is empty".into()));
        }
        let width = rows[0].1.chars().count();
        let height = rows.len();
        let mut bricks = HashSet::new();
        let (mut exits, mut agents, mut blocks) = (Vec::new(), Vec::new(), Vec::new());
        for (r, &(line, text)) in rows.iter().enumerate() {
            if text.chars().count() != width {
                return Err(err(line, format!("row has {} cells, the first row has {width}", text.chars().count())));
            }
            let y = (height - 1 - r) as i32;
            for (x, c) in text.chars().enumerate() {
                let x = x as i32;
                match c {
                    '#' => {
                        bricks.insert((x, y));
                    }
                    'B' => blocks.push((x, y)),
                    'E' => exits.push((x, y)),
                    '<' => agents.push((x, y, -1)),
                    '>' => agents.push((x, y, 1)),
                    '.' => {}
                    other => {
                        return Err(err(line, format!("cell {x}: unexpected character {other:?} (use # . B E < >)")))
                    }
                }
            }
        }
        if exits.len() != 1 {
            return Err(err(0, format!("the level needs exactly one exit E, it has {}", exits.len())));
        }
        if agents.len() != 1 {
            return Err(err(0, format!("the level needs exactly one agent < or >, it has {}", agents.len())));
        }
        blocks.sort();
        let (x, y, dir) = agents[0];
        Ok(Level { width: width as i32, bricks, exit: exits[0], start: Config { x, y, dir, holding: false, blocks } })
    }

    /// The initial configuration.
    pub fn start(&self) -> &Config {
        &self.start
    }

    fn solid(&self, c: &Config, x: i32, y: i32) -> bool {
        x < 0 || x >= self.width || self.bricks.contains(&(x, y)) || c.blocks.contains(&(x, y))
    }

    /// Height of the highest solid cell of column `x` at or below `ymax` (-1 if none).
    fn top(&self, c: &Config, x: i32, ymax: i32) -> i32 {
        (0..=ymax).rev().find(|&y| self.solid(c, x, y)).unwrap_or(-1)
    }

    fn move_block(c: &mut Config, from: (i32, i32), to: (i32, i32)) {
        let i = c.blocks.iter().position(|&b| b == from).expect("the block exists");
        c.blocks[i] = to;
        c.blocks.sort();
    }

    /// Apply action `a` (0 up, 1 east, 2 west, 3 pickup, 4 putdown) to configuration `c`.
    pub fn step(&self, c: &Config, a: usize) -> Config {
        let mut n = c.clone();
        match a {
            EAST | WEST => {
                n.dir = if a == EAST { 1 } else { -1 };
                let nx = c.x + n.dir;
                if nx < 0 || nx >= self.width {
                    return n;
                }
                let h = self.top(c, nx, c.y);
                if h >= c.y {
                    return n;
                }
                n.x = nx;
                n.y = h + 1;
                if c.holding {
                    Self::move_block(&mut n, (c.x, c.y + 1), (nx, h + 2));
                }
            }
            UP => {
                let nx = c.x + c.dir;
                let ceiling = if c.holding { c.y + 2 } else { c.y + 1 };
                if self.top(c, nx, ceiling) == c.y {
                    n.x = nx;
                    n.y = c.y + 1;
                    if c.holding {
                        Self::move_block(&mut n, (c.x, c.y + 1), (nx, c.y + 2));
                    }
                }
            }
            PICKUP => {
                let bx = c.x + c.dir;
                if !c.holding && c.blocks.contains(&(bx, c.y)) && !self.solid(c, bx, c.y + 1) {
                    Self::move_block(&mut n, (bx, c.y), (c.x, c.y + 1));
                    n.holding = true;
                }
            }
            PUTDOWN => {
                let bx = c.x + c.dir;
                if c.holding {
                    let h = self.top(c, bx, c.y + 1);
                    if h <= c.y {
                        Self::move_block(&mut n, (c.x, c.y + 1), (bx, h + 1));
                        n.holding = false;
                    }
                }
            }
            _ => panic!("Block Dude has 5 actions, got {a}"),
        }
        n
    }

    /// Whether the agent stands on the exit.
    pub fn at_exit(&self, c: &Config) -> bool {
        (c.x, c.y) == self.exit
    }

    /// The episodic puzzle: configurations reachable from the start (the exit is absorbing,
    /// not expanded), in BFS order, with their successor lists.
    fn puzzle(&self) -> (Vec<Config>, Vec<[usize; 5]>) {
        let mut index: HashMap<Config, usize> = HashMap::new();
        let mut configs = vec![self.start.clone()];
        index.insert(self.start.clone(), 0);
        let mut succ = Vec::new();
        let mut i = 0;
        while i < configs.len() {
            let c = configs[i].clone();
            let mut row = [i; 5];
            if !self.at_exit(&c) {
                for (a, slot) in row.iter_mut().enumerate() {
                    let n = self.step(&c, a);
                    *slot = *index.entry(n.clone()).or_insert_with(|| {
                        configs.push(n);
                        configs.len() - 1
                    });
                }
            }
            succ.push(row);
            i += 1;
        }
        (configs, succ)
    }

    /// Which puzzle configurations can still reach the exit.
    fn can_reach_exit(&self, configs: &[Config], succ: &[[usize; 5]]) -> Vec<bool> {
        let mut pred = vec![Vec::new(); configs.len()];
        for (i, row) in succ.iter().enumerate() {
            for &j in row {
                pred[j].push(i);
            }
        }
        let mut ok = vec![false; configs.len()];
        let mut queue: VecDeque<usize> = (0..configs.len()).filter(|&i| self.at_exit(&configs[i])).collect();
        for &i in &queue {
            ok[i] = true;
        }
        while let Some(j) = queue.pop_front() {
            for &i in &pred[j] {
                if !ok[i] {
                    ok[i] = true;
                    queue.push_back(i);
                }
            }
        }
        ok
    }

    /// Build the continuing MDP named `name`, with the level's analysis.
    pub fn build(&self, name: String) -> Result<(Mdp, Analysis), DomainError> {
        let (configs, succ) = self.puzzle();
        let live = self.can_reach_exit(&configs, &succ);
        if self.at_exit(&self.start) || !live[0] {
            return Err(DomainError::Parameter {
                param: "level".into(),
                message: "the exit must be reachable from, and different from, the start".into(),
            });
        }
        // Continuing MDP: BFS over puzzle indices from the start.
        let mut state_of = vec![usize::MAX; configs.len()];
        let mut order = vec![0usize];
        state_of[0] = 0;
        let mut rows: Vec<Vec<(usize, f64)>> = Vec::new();
        let mut i = 0;
        while i < order.len() {
            let c = order[i];
            let mut row = Vec::with_capacity(5);
            for &t in &succ[c] {
                let (target, reward) = if !live[c] {
                    (0, -1.0)
                } else {
                    if self.at_exit(&configs[t]) {
                        (0, 1.0)
                    } else {
                        (t, -1.0)
                    }
                };
                if state_of[target] == usize::MAX {
                    state_of[target] = order.len();
                    order.push(target);
                }
                row.push((state_of[target], reward));
            }
            rows.push(row);
            i += 1;
        }
        let mut b = MdpBuilder::new(name, order.len(), 5);
        b.labels(order.iter().map(|&c| configs[c].label()).collect());
        b.action_names(ACTION_NAMES.iter().map(|s| s.to_string()).collect());
        for (s, row) in rows.iter().enumerate() {
            for (a, &(t, r)) in row.iter().enumerate() {
                b.transition(s, a, t, 1.0, None)?;
                b.reward(s, a, r)?;
            }
        }
        let mdp = b.build()?;
        let shortest = {
            let mut dist = vec![usize::MAX; configs.len()];
            dist[0] = 0;
            let mut q = VecDeque::from([0usize]);
            let mut found = None;
            while let Some(c) = q.pop_front() {
                if self.at_exit(&configs[c]) {
                    found = Some(dist[c]);
                    break;
                }
                for &t in &succ[c] {
                    if dist[t] == usize::MAX {
                        dist[t] = dist[c] + 1;
                        q.push_back(t);
                    }
                }
            }
            found
        };
        let analysis = Analysis {
            configurations: configs.len(),
            dead_ends: live.iter().filter(|&&l| !l).count(),
            shortest_solution: shortest,
            states: order.len(),
            dead_end_states: order.iter().filter(|&&c| !live[c]).count(),
        };
        Ok((mdp, analysis))
    }
}
