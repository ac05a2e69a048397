//! Bearer tokens and student ids.
//!
//! With a tokens file the teacher requires `authorization: Bearer <token>` metadata on every
//! `Teacher` RPC and takes the student id from the token (a request may repeat that id or leave it
//! empty; naming another student is PERMISSION_DENIED). Without one, the student id is taken
//! from the request as given.
//!
//! The tokens file is TOML, one entry per token, mapping the token to its student id; a student
//! may have several tokens:
//!
//! ```toml
//! [tokens]
//! "9f86d081884c7d659a2feaa0c55ad015" = "s1"
//! "60303ae22b998861bce3b28f33eec1be" = "s2"
//! ```
//!
//! Tokens are printable ASCII without spaces (they travel in an HTTP/2 header). The teacher keeps
//! only their SHA-256 digests, so a lookup's timing does not depend on how much of a guessed
//! token matches a real one.

use super::error::AdviceError;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::Path;

/// Longest student id accepted, in bytes.
pub const MAX_STUDENT_ID: usize = 256;

/// Check a student id: non-empty, at most [`MAX_STUDENT_ID`] bytes, no control characters.
pub fn check_student_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("student_id is empty".into());
    }
    if id.len() > MAX_STUDENT_ID {
        return Err(format!("student_id is {} bytes long, at most {MAX_STUDENT_ID} are allowed", id.len()));
    }
    if id.chars().any(char::is_control) {
        return Err("student_id contains control characters".into());
    }
    Ok(())
}

/// Tokens mapped to student ids.
#[derive(Clone, Default)]
pub struct TokenMap {
    by_digest: HashMap<[u8; 32], String>,
}

impl std::fmt::Debug for TokenMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TokenMap({} tokens)", self.by_digest.len())
    }
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TokensFile {
    tokens: HashMap<String, String>,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

impl TokenMap {
    /// A map from `(token, student id)` pairs. Fails on an empty or unusable token or student id.
    pub fn from_pairs<I, T, S>(pairs: I) -> Result<TokenMap, String>
    where
        I: IntoIterator<Item = (T, S)>,
        T: AsRef<str>,
        S: AsRef<str>,
    {
        let mut by_digest = HashMap::new();
        for (token, student) in pairs {
            let (token, student) = (token.as_ref(), student.as_ref());
            if token.is_empty() {
                return Err(format!("student {student:?}: the token is empty"));
            }
            if let Some(c) = token.chars().find(|c| !c.is_ascii_graphic()) {
                return Err(format!(
                    "student {student:?}: the token contains {c:?}; tokens are printable ASCII without spaces"
                ));
            }
            check_student_id(student).map_err(|e| format!("token for {student:?}: {e}"))?;
            by_digest.insert(digest(token), student.to_string());
        }
        if by_digest.is_empty() {
            return Err("no tokens".into());
        }
        Ok(TokenMap { by_digest })
    }

    /// Parse a tokens file's text; `file` names it in errors.
    pub fn from_toml_str(text: &str, file: &str) -> Result<TokenMap, String> {
        let parsed: TokensFile = toml::from_str(text).map_err(|e| format!("{file}: {e}"))?;
        let mut pairs: Vec<_> = parsed.tokens.into_iter().collect();
        pairs.sort();
        TokenMap::from_pairs(pairs).map_err(|e| format!("{file}: tokens: {e}"))
    }

    /// Read a tokens file.
    pub fn load(path: &Path) -> Result<TokenMap, String> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| format!("{file}: {e}"))?;
        TokenMap::from_toml_str(&text, &file)
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.by_digest.len()
    }

    /// Whether there are no tokens (never true for a map built by this module).
    pub fn is_empty(&self) -> bool {
        self.by_digest.is_empty()
    }

    /// The student a token belongs to.
    pub fn student(&self, token: &str) -> Option<&str> {
        self.by_digest.get(&digest(token)).map(String::as_str)
    }
}

/// The student a request acts for.
///
/// * Without tokens: `requested`, which must be a valid student id.
/// * With tokens: the token's student; `requested` may be empty or equal to it.
pub fn authorize(
    tokens: Option<&TokenMap>,
    metadata: &tonic::metadata::MetadataMap,
    requested: &str,
) -> Result<String, AdviceError> {
    let Some(tokens) = tokens else {
        check_student_id(requested).map_err(AdviceError::InvalidRequest)?;
        return Ok(requested.to_string());
    };
    let value = metadata.get("authorization").ok_or(AdviceError::MissingToken)?;
    let value = value.to_str().map_err(|_| AdviceError::MalformedToken)?;
    let (scheme, token) = value.trim().split_once(' ').ok_or(AdviceError::MalformedToken)?;
    if !scheme.eq_ignore_ascii_case("bearer") {
        return Err(AdviceError::MalformedToken);
    }
    let student = tokens.student(token.trim()).ok_or(AdviceError::InvalidToken)?;
    if !requested.is_empty() && requested != student {
        return Err(AdviceError::PermissionDenied {
            token_student: student.to_string(),
            requested: crate::text::truncate(requested, super::error::MAX_ECHOED),
        });
    }
    Ok(student.to_string())
}

/// Check only the token (for RPCs that name no student, such as `Describe`).
pub fn authenticate(tokens: Option<&TokenMap>, metadata: &tonic::metadata::MetadataMap) -> Result<(), AdviceError> {
    if tokens.is_some() {
        authorize(tokens, metadata, "")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::metadata::MetadataMap;

    fn md(v: &str) -> MetadataMap {
        let mut m = MetadataMap::new();
        m.insert("authorization", v.parse().unwrap());
        m
    }

    #[test]
    fn tokens_file_and_authorization() {
        let t = TokenMap::from_toml_str("[tokens]\n\"tok-1\" = \"s1\"\n\"tok-2\" = \"s2\"\n", "t.toml").unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(authorize(Some(&t), &md("Bearer tok-1"), "").unwrap(), "s1");
        assert_eq!(authorize(Some(&t), &md("bearer tok-2"), "s2").unwrap(), "s2");
        assert!(matches!(authorize(Some(&t), &md("Bearer tok-1"), "s2"), Err(AdviceError::PermissionDenied { .. })));
        assert_eq!(authorize(Some(&t), &md("Bearer nope"), ""), Err(AdviceError::InvalidToken));
        assert_eq!(authorize(Some(&t), &md("Basic tok-1"), ""), Err(AdviceError::MalformedToken));
        assert_eq!(authorize(Some(&t), &MetadataMap::new(), "s1"), Err(AdviceError::MissingToken));
        assert_eq!(authorize(None, &MetadataMap::new(), "s9").unwrap(), "s9");
        assert!(matches!(authorize(None, &MetadataMap::new(), ""), Err(AdviceError::InvalidRequest(_))));

        let e = TokenMap::from_toml_str("[tokens]\n\"a b\" = \"s1\"\n", "t.toml").unwrap_err();
        assert!(e.starts_with("t.toml: tokens: student \"s1\""), "{e}");
        let e = TokenMap::from_toml_str("[tokenz]\n", "t.toml").unwrap_err();
        assert!(e.starts_with("t.toml: ") && e.contains("tokenz"), "{e}");
        let e = TokenMap::from_toml_str("[tokens]\n", "t.toml").unwrap_err();
        assert_eq!(e, "t.toml: tokens: no tokens");
    }
}
