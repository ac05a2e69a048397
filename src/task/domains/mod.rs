//! The built-in tasks and the domain specs that name them on the command line.
//!
//! A spec is `name[:key=value,...]`: `combination-lock` (`combination-lock:n=20`), `grid-world`
//! (`grid-world:map=rooms.txt,p=0.8`), `block-dude` (`block-dude:level=level.txt`),
//! `random-mdp` (`random-mdp:states=2000,actions=4,successors=5,seed=1`) or `mdp:<file.json>`.
//! [`load`] turns a spec into an [`Mdp`] whose name is the canonical spec, so the same names
//! appear in every output file and in the fingerprint.

pub mod block_dude;
pub mod combination_lock;
pub mod grid_world;
pub mod random_mdp;

use crate::task::mdp::{json, Mdp, MdpError};
use std::path::Path;

/// Errors in a domain spec, a map file or the task it describes.
#[derive(Debug, thiserror::Error)]
pub enum DomainError {
    /// The spec names no known domain.
    #[error("unknown domain {0:?} (expected combination-lock, grid-world, block-dude, random-mdp or mdp:<file.json>)")]
    Unknown(String),
    /// A parameter of the spec is wrong.
    #[error("parameter {param}: {message}")]
    Parameter {
        /// The parameter.
        param: String,
        /// What is wrong with it.
        message: String,
    },
    /// A map or level file is malformed (`line` 0: the file as a whole).
    #[error("{}", location(file, *line, message))]
    Map {
        /// File (or built-in map) name.
        file: String,
        /// 1-based line, 0 when the fault is not on one line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The task itself is invalid.
    #[error(transparent)]
    Mdp(#[from] MdpError),
}

fn location(file: &str, line: usize, message: &str) -> String {
    if line == 0 {
        format!("{file}: {message}")
    } else {
        format!("{file}:{line}: {message}")
    }
}

/// The domains shown by `experiment domains`, by spec.
pub const BUILT_IN: [&str; 3] = ["combination-lock", "grid-world", "block-dude"];

/// A parsed spec: the domain name and its `key=value` parameters in order.
struct Spec<'a> {
    name: &'a str,
    params: Vec<(&'a str, &'a str)>,
}

impl<'a> Spec<'a> {
    fn parse(spec: &'a str) -> Result<Spec<'a>, DomainError> {
        let (name, rest) = spec.split_once(':').unwrap_or((spec, ""));
        let mut params = Vec::new();
        for item in rest.split(',').filter(|s| !s.is_empty()) {
            let (k, v) = item
                .split_once('=')
                .ok_or_else(|| DomainError::Parameter { param: item.into(), message: "expected key=value".into() })?;
            params.push((k.trim(), v.trim()));
        }
        Ok(Spec { name, params })
    }

    fn check_keys(&self, allowed: &[&str]) -> Result<(), DomainError> {
        for (k, _) in &self.params {
            if !allowed.contains(k) {
                return Err(DomainError::Parameter {
                    param: k.to_string(),
                    message: format!("unknown parameter of {} (expected {})", self.name, allowed.join(", ")),
                });
            }
        }
        Ok(())
    }

    fn get(&self, key: &str) -> Option<&'a str> {
        self.params.iter().rev().find(|(k, _)| *k == key).map(|(_, v)| *v)
    }

    fn parsed<T: std::str::FromStr>(&self, key: &str, default: T) -> Result<T, DomainError> {
        match self.get(key) {
            None => Ok(default),
            Some(v) => v
                .parse()
                .map_err(|_| DomainError::Parameter { param: key.into(), message: format!("cannot parse {v:?}") }),
        }
    }
}

fn read(path: &str) -> Result<String, DomainError> {
    std::fs::read_to_string(path).map_err(|source| DomainError::Io { path: path.into(), source })
}

/// Build the task a spec names.
pub fn load(spec: &str) -> Result<Mdp, DomainError> {
    if let Some(path) = spec.strip_prefix("mdp:") {
        return Ok(json::load(Path::new(path))?);
    }
    let s = Spec::parse(spec)?;
    match s.name {
        "combination-lock" => {
            s.check_keys(&["n"])?;
            let n: usize = s.parsed("n", combination_lock::DEFAULT_N)?;
            if n == 0 || n >= crate::task::mdp::MAX_STATES {
                return Err(DomainError::Parameter {
                    param: "n".into(),
                    message: format!("the lock needs 1 <= n < {}", crate::task::mdp::MAX_STATES),
                });
            }
            Ok(combination_lock::build(n))
        }
        "grid-world" => {
            s.check_keys(&["map", "p"])?;
            let p: f64 = s.parsed("p", grid_world::DEFAULT_P)?;
            let (map, name) = match s.get("map") {
                None => {
                    (grid_world::GridMap::parse(grid_world::FOUR_ROOMS, "four-rooms")?, format!("grid-world:p={p}"))
                }
                Some(path) => (grid_world::GridMap::parse(&read(path)?, path)?, format!("grid-world:map={path},p={p}")),
            };
            grid_world::build(&map, p, name)
        }
        "block-dude" => Ok(block_dude_level(spec)?.0),
        "random-mdp" => {
            s.check_keys(&["states", "actions", "successors", "seed"])?;
            let states: usize = s.parsed("states", 100)?;
            let actions: usize = s.parsed("actions", 4)?;
            let successors: usize = s.parsed("successors", 5)?;
            let seed: u64 = s.parsed("seed", 0)?;
            if states == 0 || actions == 0 || successors == 0 {
                return Err(DomainError::Parameter {
                    param: "states".into(),
                    message: "states, actions and successors must all be at least 1".into(),
                });
            }
            let limit = |param: &str, value: usize, max: usize| {
                if value > max {
                    Err(DomainError::Parameter { param: param.into(), message: format!("{value} is more than {max}") })
                } else {
                    Ok(())
                }
            };
            limit("states", states, crate::task::mdp::MAX_STATES)?;
            limit("actions", actions, crate::task::mdp::MAX_ACTIONS)?;
            let transitions = states.saturating_mul(actions).saturating_mul(successors.min(states));
            limit("successors", transitions, crate::task::mdp::MAX_TRANSITIONS).map_err(|_| {
                DomainError::Parameter {
                    param: "successors".into(),
                    message: format!(
                        "states x actions x successors = {transitions} transitions, at most {} are supported",
                        crate::task::mdp::MAX_TRANSITIONS
                    ),
                }
            })?;
            Ok(random_mdp::build(states, actions, successors, seed))
        }
        other => Err(DomainError::Unknown(other.into())),
    }
}

/// Build a Block Dude task from its spec, with the level's analysis (state and dead-end counts).
pub fn block_dude_level(spec: &str) -> Result<(Mdp, block_dude::Analysis), DomainError> {
    let s = Spec::parse(spec)?;
    if s.name != "block-dude" {
        return Err(DomainError::Unknown(s.name.into()));
    }
    s.check_keys(&["level"])?;
    let (level, name) = match s.get("level") {
        None => (block_dude::Level::parse(block_dude::LEVEL_1, "block-dude-1")?, "block-dude".to_string()),
        Some(path) => (block_dude::Level::parse(&read(path)?, path)?, format!("block-dude:level={path}")),
    };
    level.build(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_and_errors() {
        assert_eq!(load("combination-lock:n=3").unwrap().n_states(), 4);
        assert_eq!(load("grid-world").unwrap().name(), "grid-world:p=0.8");
        assert!(matches!(load("chess"), Err(DomainError::Unknown(_))));
        let e = load("combination-lock:k=3").unwrap_err().to_string();
        assert!(e.starts_with("parameter k: unknown parameter"), "{e}");
        let e = load("grid-world:p=abc").unwrap_err().to_string();
        assert_eq!(e, "parameter p: cannot parse \"abc\"");
        let e = load("grid-world:p=1.5").unwrap_err().to_string();
        assert!(e.contains("not in [0, 1]"), "{e}");
        let e = load("mdp:/nonexistent/x.json").unwrap_err().to_string();
        assert!(e.starts_with("/nonexistent/x.json:"), "{e}");
    }
}
