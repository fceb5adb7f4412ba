//! A PLY file, any format (ascii, binary little and big endian).
//!
//! `cargo +nightly fuzz run ply` (see ../README.md). The decode must not panic, hang or
//! allocate what the input only claims; errors are fine.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = lts_formats::exercise::ply(data);
});
