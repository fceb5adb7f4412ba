//! One CDR message: the first byte picks PointCloud2 (then cloud_to_scan), PoseStamped, Odometry or TFMessage (then a TfBuffer lookup).
//!
//! `cargo +nightly fuzz run cdr_pointcloud2` (see ../README.md). The decode must not panic, hang or
//! allocate what the input only claims; errors are fine.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = lts_formats::exercise::cdr_pointcloud2(data);
});
