//! Errors of the lake.

use lts_core::{SessionId, SiteId};

/// Something the lake could not do.
#[derive(Debug, thiserror::Error)]
pub enum LakeError {
    /// The lake location is not a usable URL or path.
    #[error("lake location {location:?}: {message}")]
    Location {
        /// As given.
        location: String,
        /// What is wrong.
        message: String,
    },
    /// Delta Lake refused or failed an operation on a table.
    #[error("lake table {table}: {source}")]
    Delta {
        /// Table name.
        table: String,
        /// The error from delta-rs.
        #[source]
        source: Box<deltalake::DeltaTableError>,
    },
    /// A data file could not be read or decoded.
    #[error("lake table {table}, file {file}: {message}")]
    DataFile {
        /// Table name.
        table: String,
        /// File path inside the table.
        file: String,
        /// What went wrong.
        message: String,
    },
    /// A data file's bytes are not the ones written: its SHA-256 differs from the one its name
    /// records. Nothing is computed or committed from it; `lts verify --repair` rebuilds it where
    /// the lake can.
    #[error("lake table {table}, file {file}: damaged: {message} (run `lts verify --repair`)")]
    Damaged {
        /// Table name.
        table: String,
        /// File path inside the table.
        file: String,
        /// What differs.
        message: String,
    },
    /// A commit lost a race against another writer more times than it retries.
    #[error(
        "lake table {table}: gave up after {attempts} conflicting concurrent commits: {message}"
    )]
    Conflict {
        /// Table name.
        table: String,
        /// Attempts made.
        attempts: usize,
        /// The last conflict.
        message: String,
    },
    /// The session is already in the lake.
    #[error("session {session} of site {site} already exists (use --replace to replace it)")]
    SessionExists {
        /// Site.
        site: SiteId,
        /// Session.
        session: SessionId,
    },
    /// The session is not in the lake.
    #[error("session {session} of site {site} is not in the lake")]
    SessionNotFound {
        /// Site.
        site: SiteId,
        /// Session.
        session: SessionId,
    },
    /// Another process holds the site's write lock for longer than we wait.
    #[error(
        "site {site} is being written by another lts process ({holder}); try again when it is done"
    )]
    Locked {
        /// Site.
        site: SiteId,
        /// What the lock file says about its holder.
        holder: String,
    },
    /// A stored value does not make sense (corrupt catalog row...).
    #[error("lake table {table}: {message}")]
    Corrupt {
        /// Table name.
        table: String,
        /// What is wrong.
        message: String,
    },
    /// The operating system refused.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

impl LakeError {
    pub(crate) fn delta(table: &str, source: deltalake::DeltaTableError) -> Self {
        LakeError::Delta {
            table: table.to_owned(),
            source: Box::new(source),
        }
    }

    pub(crate) fn corrupt(table: &str, message: impl Into<String>) -> Self {
        LakeError::Corrupt {
            table: table.to_owned(),
            message: message.into(),
        }
    }

    pub(crate) fn arrow(table: &str, e: arrow::error::ArrowError) -> Self {
        LakeError::Corrupt {
            table: table.to_owned(),
            message: format!("arrow: {e}"),
        }
    }
}

/// Result of this crate.
pub type Result<T, E = LakeError> = std::result::Result<T, E>;
