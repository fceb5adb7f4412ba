//! The SHA-256 of each data file, as its name records it, and checking bytes against it.
//!
//! [`crate::writer`] names every file it writes `part-<uuid>.sha256-<64 hex>.zstd.parquet`.
//! Files written before checksums existed have names without the marker: they are
//! unverifiable, never taken as sound.

use crate::error::{LakeError, Result};
use crate::hash::sha256;

/// The add-action tag that carries the same hash for other Delta tools.
pub const TAG: &str = "lts.sha256";

const MARKER: &str = ".sha256-";

/// The name of a data file with id `id` and content hash `sha` (lowercase hex).
pub(crate) fn file_name(id: &str, sha: &str) -> String {
    format!("part-{id}{MARKER}{sha}.zstd.parquet")
}

/// The SHA-256 (lowercase hex) that the name of the file at `path` records, if any.
pub fn recorded(path: &str) -> Option<&str> {
    let name = path.rsplit('/').next().unwrap_or(path);
    let at = name.find(MARKER)? + MARKER.len();
    let sha = name.get(at..at + 64)?;
    sha.bytes()
        .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
        .then_some(sha)
}

/// Refuses `bytes` read from `file` of `table` when the file's name records a hash they do not
/// have. Files without a recorded hash pass (there is nothing to compare with).
pub(crate) fn check(table: &str, file: &str, bytes: &[u8]) -> Result<()> {
    let Some(want) = recorded(file) else {
        return Ok(());
    };
    let got = sha256(bytes);
    if got == want {
        Ok(())
    } else {
        Err(LakeError::Damaged {
            table: table.to_owned(),
            file: file.to_owned(),
            message: format!("its SHA-256 is {got}, it was written as {want}"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        let sha = sha256(b"abc");
        let name = format!("site=a/session=b/{}", file_name("u-1", &sha));
        assert_eq!(recorded(&name), Some(sha.as_str()));
        assert_eq!(
            recorded("site=a/part-00000-c202d5f6-1643-480a-9732-c5f9fb9b2dab-c000.zstd.parquet"),
            None
        );
        assert_eq!(recorded("part-x.sha256-abc.zstd.parquet"), None);
    }

    #[test]
    fn a_changed_byte_is_refused() {
        let data = b"some parquet bytes".to_vec();
        let name = file_name("u", &sha256(&data));
        assert!(check("t", &name, &data).is_ok());
        let mut bad = data.clone();
        bad[3] ^= 1;
        let err = check("t", &name, &bad).unwrap_err().to_string();
        assert!(err.contains("damaged") && err.contains(&name), "{err}");
        assert!(check("t", "part-legacy.zstd.parquet", &bad).is_ok());
    }
}
