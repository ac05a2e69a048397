//! Config files for the command-line tools: a TOML table whose keys are the long flag names of
//! a subcommand (`domain = "grid-world"`, `iterations = 10`, `teacher = ["http://..", ..]`,
//! `resume = true`). The file's entries become flags placed *before* the real command line, so
//! a flag given on the command line wins over the file, and the file wins over environment
//! variables and defaults. Unknown keys and values of the wrong shape are errors naming the file
//! and the key.

use std::ffi::OsString;
use std::path::Path;

/// Errors of a config file.
#[derive(Debug, thiserror::Error)]
#[error("config file {file}: {message}")]
pub struct ConfigError {
    /// The file.
    pub file: String,
    /// What is wrong, naming the key.
    pub message: String,
}

/// The flags that the TOML file at `path` stands for, checked against `command`'s long flags.
pub fn args_from_file(path: &Path, command: &clap::Command) -> Result<Vec<OsString>, ConfigError> {
    let file = path.display().to_string();
    let err = |message: String| ConfigError { file: file.clone(), message };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let table: toml::Table = text.parse().map_err(|e: toml::de::Error| err(e.to_string()))?;
    let mut out = Vec::new();
    for (key, value) in &table {
        let arg = command.get_arguments().find(|a| a.get_long() == Some(key.as_str()));
        let Some(arg) = arg else {
            let known: Vec<&str> =
                command.get_arguments().filter_map(|a| a.get_long()).filter(|l| *l != "config").collect();
            return Err(err(format!("unknown key `{key}` (known keys: {})", known.join(", "))));
        };
        let takes_value = arg.get_action().takes_values();
        let scalar = |v: &toml::Value| -> Result<String, ConfigError> {
            match v {
                toml::Value::String(s) => Ok(s.clone()),
                toml::Value::Integer(i) => Ok(i.to_string()),
                toml::Value::Float(f) => Ok(f.to_string()),
                toml::Value::Boolean(b) => Ok(b.to_string()),
                other => {
                    Err(err(format!("key `{key}`: expected a string, number or boolean, got {}", other.type_str())))
                }
            }
        };
        match value {
            toml::Value::Boolean(b) if !takes_value => {
                if *b {
                    out.push(OsString::from(format!("--{key}")));
                }
            }
            _ if !takes_value => return Err(err(format!("key `{key}`: expected true or false"))),
            toml::Value::Array(items) => {
                for v in items {
                    out.push(OsString::from(format!("--{key}={}", scalar(v)?)));
                }
            }
            v => out.push(OsString::from(format!("--{key}={}", scalar(v)?))),
        }
    }
    Ok(out)
}

/// The command line with a `--config <file>` (or `--config=<file>`) expanded: the file's flags
/// are inserted right after the subcommand words, before the flags given on the command line,
/// leaving out every key the command line also gives (so that a repeatable flag such as
/// `--teacher` on the command line replaces the file's list instead of adding to it).
/// `subcommand_words` is how many leading arguments (program name included) precede the flags.
pub fn expand(
    argv: Vec<OsString>,
    subcommand_words: usize,
    command: &clap::Command,
) -> Result<Vec<OsString>, ConfigError> {
    let mut path = None;
    let mut rest = Vec::new();
    let mut it = argv.iter().skip(subcommand_words);
    while let Some(a) = it.next() {
        let s = a.to_string_lossy();
        if s == "--config" {
            path = it.next().cloned();
        } else if let Some(p) = s.strip_prefix("--config=") {
            path = Some(OsString::from(p));
        } else {
            rest.push(a.clone());
        }
    }
    let Some(path) = path else { return Ok(argv) };
    let key = |a: &OsString| -> Option<String> {
        let s = a.to_string_lossy();
        s.strip_prefix("--").map(|k| k.split('=').next().unwrap_or_default().to_string())
    };
    let given: std::collections::HashSet<String> = rest.iter().filter_map(key).collect();
    let mut out: Vec<OsString> = argv.iter().take(subcommand_words).cloned().collect();
    out.extend(
        args_from_file(Path::new(&path), command)?.into_iter().filter(|a| key(a).is_none_or(|k| !given.contains(&k))),
    );
    out.extend(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{Arg, ArgAction, Command};

    fn command() -> Command {
        Command::new("t")
            .args_override_self(true)
            .arg(Arg::new("domain").long("domain"))
            .arg(Arg::new("teacher").long("teacher").action(ArgAction::Append))
            .arg(Arg::new("resume").long("resume").action(ArgAction::SetTrue))
            .arg(Arg::new("steps").long("steps"))
    }

    #[test]
    fn file_flags_come_first_and_errors_name_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "domain = \"grid-world\"\nsteps = 50\nresume = true\nteacher = [\"a\", \"b\"]\n")
            .unwrap();
        let argv: Vec<OsString> =
            ["t", "--config", path.to_str().unwrap(), "--steps", "7"].map(OsString::from).to_vec();
        let expanded = expand(argv, 1, &command()).unwrap();
        let m = command().try_get_matches_from(expanded).unwrap();
        assert_eq!(m.get_one::<String>("domain").unwrap(), "grid-world");
        assert_eq!(m.get_one::<String>("steps").unwrap(), "7", "the command line wins");
        assert!(m.get_flag("resume"));
        assert_eq!(m.get_many::<String>("teacher").unwrap().count(), 2);
        // A repeatable flag on the command line replaces the file's list.
        let argv: Vec<OsString> = ["t", "--config", path.to_str().unwrap(), "--teacher=c"].map(OsString::from).to_vec();
        let m = command().try_get_matches_from(expand(argv, 1, &command()).unwrap()).unwrap();
        assert_eq!(m.get_many::<String>("teacher").unwrap().collect::<Vec<_>>(), ["c"]);
        std::fs::write(&path, "stpes = 3\n").unwrap();
        let e = args_from_file(&path, &command()).unwrap_err().to_string();
        assert!(e.contains("unknown key `stpes`"), "{e}");
        std::fs::write(&path, "resume = 3\n").unwrap();
        let e = args_from_file(&path, &command()).unwrap_err().to_string();
        assert!(e.contains("key `resume`: expected true or false"), "{e}");
        std::fs::write(&path, "domain = [1, {a = 1}]\n").unwrap();
        assert!(args_from_file(&path, &command()).is_err());
    }
}
