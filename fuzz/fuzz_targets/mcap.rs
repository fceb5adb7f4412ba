//! An MCAP recording (McapFile::from_bytes): topics, every topic read as clouds and as poses, transforms.
//!
//! `cargo +nightly fuzz run mcap` (see ../README.md). The decode must not panic, hang or
//! allocate what the input only claims; errors are fine.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = lts_formats::exercise::mcap(data);
});
