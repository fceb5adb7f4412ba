//! An LZF stream: 4 bytes of expected size (u32 little endian), then the stream.
//!
//! `cargo +nightly fuzz run lzf` (see ../README.md). The decode must not panic, hang or
//! allocate what the input only claims; errors are fine.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = lts_formats::exercise::lzf(data);
});
