//! A PCD file, any DATA encoding (ascii, binary, binary_compressed).
//!
//! `cargo +nightly fuzz run pcd` (see ../README.md). The decode must not panic, hang or
//! allocate what the input only claims; errors are fine.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = lts_formats::exercise::pcd(data);
});
