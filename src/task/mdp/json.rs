//! The JSON MDP file format (docs/design.md §2), import and export.
//!
//! ```json
//! {"name": "my-task", "states": 3, "actions": 2, "start": 0,
//!  "transitions": [[0, 0, 1, 0.5], [0, 0, 2, 0.5, 1.0], ...],
//!  "rewards": [[0, 0, -1.0], ...],
//!  "labels": ["s0", "s1", "s2"], "action_names": ["left", "right"]}
//! ```
//! Lists are sparse: missing rewards are 0, and an action with no transition listed for a state
//! is not available there. A transition may carry a fifth element, the reward paid on that
//! transition; `rewards` then holds the expected reward r(s,a) (checked against the
//! transitions, or computed from them when absent). `name`, `labels` and `action_names` are
//! optional; export always writes them so that a round trip keeps the fingerprint.
//! Errors name the entry at fault, for example `transitions[17]: probability -0.2 is negative`.

use super::{Mdp, MdpBuilder, MdpError};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;

const FIELDS: &[&str] = &["name", "states", "actions", "start", "transitions", "rewards", "labels", "action_names"];

/// Parse an MDP from JSON text. `default_name` is used when the file has no `name`.
pub fn from_json_str(text: &str, default_name: &str) -> Result<Mdp, MdpError> {
    let value: Value = serde_json::from_str(text).map_err(|e| MdpError::Syntax {
        line: e.line(),
        column: e.column(),
        message: e.to_string(),
    })?;
    let obj = value.as_object().ok_or_else(|| MdpError::entry("(top level)", "expected a JSON object"))?;
    if let Some(k) = obj.keys().find(|k| !FIELDS.contains(&k.as_str())) {
        return Err(MdpError::entry(k.clone(), format!("unknown field (expected one of {})", FIELDS.join(", "))));
    }
    let name = match obj.get("name") {
        None => default_name.to_string(),
        Some(v) => v.as_str().ok_or_else(|| MdpError::entry("name", "expected a string"))?.to_string(),
    };
    let count = |field: &str| -> Result<usize, MdpError> {
        let v = obj.get(field).ok_or_else(|| MdpError::entry(field, "missing (required)"))?;
        as_index(v).ok_or_else(|| MdpError::entry(field, format!("expected a non-negative integer, got {v}")))
    };
    let n_states = count("states")?;
    let n_actions = count("actions")?;
    // Declared sizes against the content and the limits, before anything is allocated for them.
    let n_listed = match obj.get("transitions") {
        Some(Value::Array(a)) => a.len(),
        _ => 0,
    };
    if n_states > super::MAX_STATES {
        return Err(MdpError::entry(
            "states",
            format!("{n_states} states, at most {} are supported", super::MAX_STATES),
        ));
    }
    if n_actions > super::MAX_ACTIONS {
        return Err(MdpError::entry(
            "actions",
            format!("{n_actions} actions, at most {} are supported", super::MAX_ACTIONS),
        ));
    }
    // (Small files get the builder's more precise "state s: has no available action".)
    if n_states > n_listed && n_states > 1 << 16 && obj.contains_key("transitions") {
        return Err(MdpError::entry(
            "states",
            format!(
                "{n_states} states declared but only {n_listed} transitions listed (every state needs at least one)"
            ),
        ));
    }
    let mut b = MdpBuilder::new(name, n_states, n_actions);
    if obj.contains_key("start") {
        b.start(count("start")?);
    }
    let list = |field: &str| -> Result<&Vec<Value>, MdpError> {
        match obj.get(field) {
            Some(Value::Array(a)) => Ok(a),
            Some(_) => Err(MdpError::entry(field, "expected an array")),
            None => Err(MdpError::entry(field, "missing (required)")),
        }
    };
    for (i, t) in list("transitions")?.iter().enumerate() {
        let entry = format!("transitions[{i}]");
        let items = t
            .as_array()
            .filter(|a| a.len() == 4 || a.len() == 5)
            .ok_or_else(|| MdpError::entry(&entry, format!("expected [s, a, s2, p] or [s, a, s2, p, r], got {t}")))?;
        let idx = |k: usize, what: &str| {
            as_index(&items[k]).ok_or_else(|| {
                MdpError::entry(&entry, format!("{what} must be a non-negative integer, got {}", items[k]))
            })
        };
        let num = |k: usize, what: &str| {
            items[k]
                .as_f64()
                .ok_or_else(|| MdpError::entry(&entry, format!("{what} must be a number, got {}", items[k])))
        };
        let (s, a, s2, p) = (idx(0, "state")?, idx(1, "action")?, idx(2, "next state")?, num(3, "probability")?);
        let r = if items.len() == 5 { Some(num(4, "reward")?) } else { None };
        b.transition(s, a, s2, p, r)?;
    }
    if obj.contains_key("rewards") {
        for (i, t) in list("rewards")?.iter().enumerate() {
            let entry = format!("rewards[{i}]");
            let items = t
                .as_array()
                .filter(|a| a.len() == 3)
                .ok_or_else(|| MdpError::entry(&entry, format!("expected [s, a, r], got {t}")))?;
            let s = as_index(&items[0]).ok_or_else(|| {
                MdpError::entry(&entry, format!("state must be a non-negative integer, got {}", items[0]))
            })?;
            let a = as_index(&items[1]).ok_or_else(|| {
                MdpError::entry(&entry, format!("action must be a non-negative integer, got {}", items[1]))
            })?;
            let r = items[2]
                .as_f64()
                .ok_or_else(|| MdpError::entry(&entry, format!("reward must be a number, got {}", items[2])))?;
            b.reward(s, a, r)?;
        }
    }
    for field in ["labels", "action_names"] {
        if !obj.contains_key(field) {
            continue;
        }
        let strings = list(field)?
            .iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_str()
                    .map(str::to_string)
                    .ok_or_else(|| MdpError::entry(format!("{field}[{i}]"), "expected a string"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        if field == "labels" {
            b.labels(strings);
        } else {
            b.action_names(strings);
        }
    }
    b.build()
}

/// Read an MDP from a JSON file; errors carry the file name.
pub fn load(path: &Path) -> Result<Mdp, MdpError> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| MdpError::Io { path: shown.clone(), source })?;
    let stem = path.file_stem().map_or("mdp".into(), |s| s.to_string_lossy().into_owned());
    from_json_str(&text, &format!("mdp:{stem}")).map_err(|e| e.in_file(shown))
}

fn as_index(v: &Value) -> Option<usize> {
    v.as_u64().and_then(|x| usize::try_from(x).ok())
}

fn num(x: f64) -> String {
    serde_json::to_string(&x).expect("finite floats serialise")
}

fn string(s: &str) -> String {
    serde_json::to_string(s).expect("strings serialise")
}

/// Write an MDP as JSON text: one transition per line, every field present.
pub fn to_json_string(m: &Mdp) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{{\"name\": {},", string(m.name()));
    let _ = writeln!(out, " \"states\": {}, \"actions\": {}, \"start\": {},", m.n_states(), m.n_actions(), m.start());
    out.push_str(" \"transitions\": [");
    let mut first = true;
    let mut rewards = Vec::new();
    for s in 0..m.n_states() {
        for p in m.pairs(s) {
            let a = m.pair_action(p);
            if m.pair_reward(p) != 0.0 {
                rewards.push(format!("[{s}, {a}, {}]", num(m.pair_reward(p))));
            }
            for t in m.transitions(p) {
                out.push_str(if first { "\n  " } else { ",\n  " });
                first = false;
                if m.has_transition_rewards() {
                    let _ = write!(out, "[{s}, {a}, {}, {}, {}]", t.next, num(t.prob), num(t.reward));
                } else {
                    let _ = write!(out, "[{s}, {a}, {}, {}]", t.next, num(t.prob));
                }
            }
        }
    }
    out.push_str("],\n \"rewards\": [");
    for (i, r) in rewards.iter().enumerate() {
        out.push_str(if i == 0 { "\n  " } else { ",\n  " });
        out.push_str(r);
    }
    out.push_str("],\n \"labels\": [");
    let labels: Vec<String> = m.labels().iter().map(|l| string(l)).collect();
    out.push_str(&labels.join(", "));
    out.push_str("],\n \"action_names\": [");
    let names: Vec<String> = m.action_names().iter().map(|l| string(l)).collect();
    out.push_str(&names.join(", "));
    out.push_str("]}\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        from_json_str(text, "t").unwrap_err().to_string()
    }

    #[test]
    fn parses_minimal_file() {
        let m = from_json_str(
            r#"{"states": 2, "actions": 2, "transitions": [[0,0,1,1.0],[1,0,0,0.5],[1,0,1,0.5],[0,1,0,1]],
                "rewards": [[0,0,-1]]}"#,
            "t",
        )
        .unwrap();
        assert_eq!(m.n_pairs(), 3);
        assert_eq!(m.pair_reward(m.pair_of(0, 0).unwrap()), -1.0);
        assert_eq!(m.pair_of(1, 1), None);
    }

    #[test]
    fn errors_name_the_entry() {
        let base = r#""states": 2, "actions": 1"#;
        assert_eq!(
            err(&format!(r#"{{{base}, "transitions": [[0,0,1,1.0],[1,0,0,-0.2]]}}"#)),
            "transitions[1]: probability -0.2 is negative"
        );
        assert!(err(&format!(r#"{{{base}, "transitions": [[0,0,1,1.0],[1,0,5,1]]}}"#))
            .starts_with("transitions[1]: next state 5 is out of range"));
        assert!(err(&format!(r#"{{{base}, "transitions": [[0,0,1,1.0],[1,0,0,0.7]]}}"#))
            .starts_with("state 1 action 0: probabilities sum to 0.7"));
        assert!(err(&format!(r#"{{{base}, "transitions": [[0,0,1,1.0]]}}"#))
            .starts_with("state 1: has no available action"));
        assert!(err(&format!(r#"{{{base}, "transitions": [[0,0,1]]}}"#)).starts_with("transitions[0]: expected"));
        assert!(err(&format!(r#"{{{base}, "transitions": [[0,"x",1,1]]}}"#))
            .starts_with("transitions[0]: action must be a non-negative integer"));
        assert!(err(&format!(r#"{{{base}, "transitions": [[0,0,1,1],[1,0,0,1]], "rewards": [[0,0,1],[0,0,2]]}}"#))
            .starts_with("rewards[1]: reward of state 0 action 0 is already given by rewards[0]"));
        assert!(err(r#"{"states": 2, "transitions": []}"#).starts_with("actions: missing"));
        assert!(err(r#"{"states": 2, "actions": 1, "transition": []}"#).starts_with("transition: unknown field"));
        assert!(err("{\"states\": 2,\n \"actions\": }").starts_with("JSON syntax error at line 2"));
        assert!(err(&format!(r#"{{{base}, "start": 4, "transitions": [[0,0,1,1],[1,0,0,1]]}}"#))
            .starts_with("start: start state 4 is out of range"));
    }

    #[test]
    fn transition_rewards_define_expected_reward() {
        let m = from_json_str(
            r#"{"states": 2, "actions": 1, "transitions": [[0,0,1,0.25,4],[0,0,0,0.75,0],[1,0,0,1,2]]}"#,
            "t",
        )
        .unwrap();
        assert_eq!(m.pair_reward(0), 1.0);
        assert!(m.has_transition_rewards());
        let bad = err(
            r#"{"states": 2, "actions": 1, "transitions": [[0,0,1,0.25,4],[0,0,0,0.75,0],[1,0,0,1,2]], "rewards": [[0,0,3]]}"#,
        );
        assert!(bad.starts_with("rewards[0]: r(0,0) = 3 but"), "{bad}");
        let mixed = err(r#"{"states": 2, "actions": 1, "transitions": [[0,0,1,0.25,4],[0,0,0,0.75],[1,0,0,1,2]]}"#);
        assert!(mixed.starts_with("transitions[1]: state 0 action 0: transitions[0] carries a reward"), "{mixed}");
    }

    #[test]
    fn round_trip_keeps_fingerprint() {
        let m = from_json_str(
            r#"{"name": "x", "states": 2, "actions": 2, "transitions": [[0,0,1,0.1],[0,0,0,0.9],[0,1,0,1],[1,1,0,1,3]],
                "labels": ["a","b"]}"#,
            "t",
        )
        .unwrap();
        let again = from_json_str(&to_json_string(&m), "other").unwrap();
        assert_eq!(m.fingerprint(), again.fingerprint());
        assert_eq!(again.name(), "x");
    }
}
