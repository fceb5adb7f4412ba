//! Errors of the model crate.

/// What can go wrong while building, training or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A configuration file is malformed or describes no valid network.
    #[error("{path}: bad model configuration: {message}")]
    Config {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A model folder is incomplete or does not match its configuration.
    #[error("{path}: {message}")]
    ModelDir {
        /// The folder or file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// The training or inference data is unusable.
    #[error("{0}")]
    Data(String),
    /// A tensor operation failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// The lake failed.
    #[error(transparent)]
    Lake(#[from] lts_lake::LakeError),
}

/// Result with [`ModelError`].
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
