//! The bearer token that guards the learner's gRPC service: how it is read, carried and
//! compared.
//!
//! Every `dvac.v1.Learner` call carries `authorization: Bearer <token>` when the learner has a
//! token; the health service stays open for probes. The token never goes into configs,
//! checkpoints, logs or metrics ([`Secret`] prints as `<redacted>`).

use std::path::Path;

/// The gRPC metadata key.
pub const METADATA_KEY: &str = "authorization";

/// A secret string whose `Debug` output hides it.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<redacted>")
    }
}

impl Secret {
    /// Wraps a token; `None` for an empty (or all-whitespace) one.
    pub fn new(token: &str) -> Option<Self> {
        let t = token.trim();
        (!t.is_empty()).then(|| Self(t.to_owned()))
    }

    /// The `authorization` metadata value, `Bearer <token>`.
    pub fn bearer(&self) -> String {
        format!("Bearer {}", self.0)
    }

    /// Whether `header` (an `authorization` value) carries this token, compared in constant
    /// time over the token's bytes.
    pub fn accepts(&self, header: &str) -> bool {
        let presented = header.strip_prefix("Bearer ").unwrap_or("").as_bytes();
        let expected = self.0.as_bytes();
        let mut diff = u8::from(presented.len() != expected.len());
        for (i, &e) in expected.iter().enumerate() {
            diff |= e ^ presented.get(i).copied().unwrap_or(!e);
        }
        diff == 0
    }
}

/// Why a token could not be read.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    /// The token file could not be read.
    #[error("cannot read the auth token file {path}: {source}")]
    Read {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The token is empty.
    #[error("the auth token from {0} is empty")]
    Empty(String),
}

/// The token from `file` (its contents, trimmed) or else from `env_value` (e.g. the
/// `DVAC_AUTH_TOKEN` variable); `None` when neither is given.
///
/// # Errors
/// [`AuthError`] for an unreadable file or an empty token.
pub fn load(file: Option<&Path>, env_value: Option<&str>) -> Result<Option<Secret>, AuthError> {
    if let Some(path) = file {
        let text = std::fs::read_to_string(path).map_err(|source| AuthError::Read { path: path.into(), source })?;
        return Secret::new(&text).map(Some).ok_or_else(|| AuthError::Empty(path.display().to_string()));
    }
    match env_value {
        Some(v) => Secret::new(v).map(Some).ok_or_else(|| AuthError::Empty("DVAC_AUTH_TOKEN".into())),
        None => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_bearer_token_is_accepted_and_it_never_prints() {
        let s = Secret::new(" s3cret\n").expect("token");
        assert!(s.accepts("Bearer s3cret"));
        for bad in ["Bearer s3cre", "Bearer s3cret2", "s3cret", "Bearer S3cret", "", "Bearer "] {
            assert!(!s.accepts(bad), "{bad:?}");
        }
        assert_eq!(format!("{s:?}"), "<redacted>");
        assert!(Secret::new("  ").is_none());
        assert!(load(None, Some("")).is_err());
        assert!(load(None, None).expect("none").is_none());
        assert_eq!(load(None, Some("x")).expect("env"), Secret::new("x"));
    }
}
