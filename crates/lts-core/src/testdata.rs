//! Where tests find the real LiDAR samples (kept outside the repository for licence reasons).

use std::path::PathBuf;

/// The folder of real samples: `$LTS_REAL_DATA` if set, else `../shared/data/real` beside the
/// workspace. `None` (and a message on stderr naming the test) when it does not exist, so that
/// tests on real data are skipped, not failed, where the data is absent.
pub fn real_data_dir(test: &str) -> Option<PathBuf> {
    let dir = match std::env::var_os("LTS_REAL_DATA") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/real"),
    };
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "skipping {test}: real data folder {} not found (set LTS_REAL_DATA)",
            dir.display()
        );
        None
    }
}
