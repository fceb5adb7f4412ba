//! Site and session identifiers.
//!
//! Both become folder names (`site=S/session=ID/`) and Delta partition values, so they are
//! validated once, on construction: 1 to 64 characters from `[A-Za-z0-9._-]`, not starting with a
//! dot or a dash, so that `..`, `/`, `\`, spaces and control characters never reach a path.

use std::fmt;

/// Why a string is not a valid identifier.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum IdError {
    /// The string is empty.
    #[error("{kind} id is empty")]
    Empty {
        /// "site" or "session".
        kind: &'static str,
    },
    /// The string is longer than [`MAX_ID_LEN`].
    #[error("{kind} id {value:?} is longer than {MAX_ID_LEN} characters")]
    TooLong {
        /// "site" or "session".
        kind: &'static str,
        /// The rejected value.
        value: String,
    },
    /// The string holds a character outside `[A-Za-z0-9._-]` or starts with `.` or `-`.
    #[error(
        "{kind} id {value:?} is not allowed: use letters, digits, '.', '_' and '-', not starting with '.' or '-'"
    )]
    BadCharacter {
        /// "site" or "session".
        kind: &'static str,
        /// The rejected value.
        value: String,
    },
}

/// Longest identifier accepted.
pub const MAX_ID_LEN: usize = 64;

fn validate(kind: &'static str, value: &str) -> Result<(), IdError> {
    if value.is_empty() {
        return Err(IdError::Empty { kind });
    }
    if value.len() > MAX_ID_LEN {
        return Err(IdError::TooLong {
            kind,
            value: value.to_owned(),
        });
    }
    let ok_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-');
    let first_ok = !value.starts_with('.') && !value.starts_with('-');
    if !first_ok || !value.chars().all(ok_char) {
        return Err(IdError::BadCharacter {
            kind,
            value: value.to_owned(),
        });
    }
    Ok(())
}

macro_rules! id_type {
    ($name:ident, $kind:literal, $doc:literal) => {
        #[doc = $doc]
        #[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
        #[serde(transparent)]
        pub struct $name(String);

        impl $name {
            /// Validates `value` and wraps it.
            pub fn new(value: impl Into<String>) -> Result<Self, IdError> {
                let value = value.into();
                validate($kind, &value)?;
                Ok(Self(value))
            }

            /// The identifier as a string slice.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl std::str::FromStr for $name {
            type Err = IdError;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Self::new(s)
            }
        }

        impl<'de> serde::Deserialize<'de> for $name {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let s = String::deserialize(d)?;
                Self::new(s).map_err(serde::de::Error::custom)
            }
        }
    };
}

id_type!(
    SiteId,
    "site",
    "A validated site identifier (one place that is recorded many times)."
);
id_type!(
    SessionId,
    "session",
    "A validated session identifier (one recording of a site at one date)."
);

id_type!(
    ModelId,
    "model",
    "A validated model identifier (a trained network whose predictions the lake keeps)."
);

id_type!(
    JobId,
    "job",
    "A validated job identifier (a sharded job planned into the lake: `_lts/jobs/<job>`)."
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_ordinary_names() {
        for s in ["lincoln", "2024-03-01", "s_01.a", "A9"] {
            assert!(SessionId::new(s).is_ok(), "{s}");
        }
    }

    #[test]
    fn rejects_traversal_and_separators() {
        for s in [
            "", "../x", "..", ".hidden", "-rf", "a/b", "a\\b", "a b", "é", "a\0b",
        ] {
            assert!(SessionId::new(s).is_err(), "{s:?} should be rejected");
        }
        assert!(SiteId::new("x".repeat(65)).is_err());
    }

    #[test]
    fn error_names_the_kind_and_value() {
        let e = SiteId::new("../x").unwrap_err().to_string();
        assert!(e.contains("site") && e.contains("../x"), "{e}");
    }
}
