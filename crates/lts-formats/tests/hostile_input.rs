//! Hostile input: every reader of lts-formats, fed thousands of mutations of valid inputs, must
//! return `Ok` or a clean `Err`, never panic, finish in bounded time, and never allocate what a
//! header claims instead of what the input holds.
//!
//! - `mutations_of_valid_inputs_*`: for each reader, valid seeds (written by the crate's own
//!   writers, the fixtures, and hand-built bytes) are mutated by a seeded xorshift generator (bit
//!   flips, byte overwrites, truncation, insertion, deletion, duplication, length and count fields
//!   set to 0 / 2^31 / 2^32 - 1 / 10^12 / 2^64 - 1, floats set to NaN / inf, numbers of text
//!   headers replaced by 10^12, -1, 2^64, NaN...), each decode runs under `catch_unwind`, with a
//!   time limit and an allocation tracker. A failure names the target, the case's seed and its
//!   mutations, and saves the input under the temporary directory for the regression corpus.
//!   `LTS_FUZZ_ITERS` sets the cases per reader (default [`DEFAULT_ITERS`]).
//! - `huge_claims_are_refused_without_allocating_them`: headers that claim 10^12 points (and
//!   other absurd sizes), with a few bytes of data, give an error naming the problem, quickly, and
//!   with no large allocation.
//! - `regression_corpus_never_panics`: every file of `fuzz/regressions/<target>/` through its
//!   reader.

#![allow(unsafe_code)] // The allocation tracker below is a `GlobalAlloc`.
#![allow(clippy::unwrap_used)] // Test helpers (seeds, corpus) outside `#[test]` functions.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::io::Write as _;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use lts_core::rng::Xorshift64Star;
use lts_core::{PointSet, Pose, ScalarKind, Scan};
use lts_formats::exercise;
use lts_formats::kitti::{write_kitti_bin, write_kitti_poses};
use lts_formats::lzf;
use lts_formats::mcap_ros2::{McapRos2Writer, Ros2Kind};
use lts_formats::pcd::{PcdEncoding, write_pcd};
use lts_formats::ply::{PlyEncoding, PlyWriteOptions, write_ply};
use lts_formats::ros2::{
    Header, Odometry, PointCloud2, PointField, PoseMsg, PoseStamped, Ros2Message, TfMessage, Time,
    TransformMsg, TransformStamped,
};
use nalgebra::{Isometry3, Vector3};

/// Mutated cases per reader unless `LTS_FUZZ_ITERS` says otherwise.
const DEFAULT_ITERS: usize = 50_000;
/// Longest a single decode may take (a debug build, on a loaded machine).
const CASE_LIMIT: Duration = Duration::from_secs(3);
/// Any single allocation larger than this is refused: with inputs of kilobytes only a reader
/// trusting a claimed size asks for it. The process then aborts, after naming the case.
const HARD_LIMIT: usize = 1 << 30;

// ---------------------------------------------------------------------------------------------
// Allocation tracking

thread_local! {
    /// Largest single allocation (or reallocation) of this thread since the last reset.
    static PEAK: Cell<usize> = const { Cell::new(0) };
    /// The case this thread runs, printed when it asks for more than [`HARD_LIMIT`].
    static CASE: RefCell<String> = const { RefCell::new(String::new()) };
}

/// Records `size`; false when it is above [`HARD_LIMIT`] (after saying so on stderr).
fn note_alloc(size: usize) -> bool {
    let _ = PEAK.try_with(|p| {
        if size > p.get() {
            p.set(size);
        }
    });
    if size <= HARD_LIMIT {
        return true;
    }
    // No allocation here: the message is written from existing buffers.
    let mut digits = [0u8; 20];
    let mut i = digits.len();
    let mut v = size;
    loop {
        i -= 1;
        digits[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    let mut err = std::io::stderr().lock();
    let _ = err.write_all(b"\nhostile_input: a reader asked for ");
    let _ = err.write_all(&digits[i..]);
    let _ = err.write_all(b" bytes at once, while running: ");
    let _ = CASE.try_with(|c| {
        if let Ok(c) = c.try_borrow() {
            let _ = err.write_all(c.as_bytes());
        }
    });
    let _ = err.write_all(b"\n");
    false
}

struct Tracking;

// SAFETY: every call is forwarded to the system allocator unchanged, or answered with null (an
// allocation failure, which callers handle) when the size is above the limit.
unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if note_alloc(layout.size()) {
            // SAFETY: same contract as the caller's.
            unsafe { System.alloc(layout) }
        } else {
            std::ptr::null_mut()
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if note_alloc(layout.size()) {
            // SAFETY: same contract as the caller's.
            unsafe { System.alloc_zeroed(layout) }
        } else {
            std::ptr::null_mut()
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if note_alloc(new_size) {
            // SAFETY: same contract as the caller's.
            unsafe { System.realloc(ptr, layout, new_size) }
        } else {
            std::ptr::null_mut()
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Tracking = Tracking;

/// The largest single allocation a decode of `len` input bytes may make: decoders legitimately
/// expand (8-byte floats from 1-byte values, LZF and zstd decompression), never to a claim.
fn allocation_bound(target: &str, len: usize) -> usize {
    let factor = match target {
        // LZF expands up to ~88x, then 1-byte values become 8 or 24 bytes; zstd expands more.
        "mcap" | "pcd" | "lzf" => 2048,
        _ => 64,
    };
    (1 << 20) + factor * len
}

// ---------------------------------------------------------------------------------------------
// One guarded decode

/// What went wrong with one decode.
enum Failure {
    Panic(String),
    Slow(Duration),
    Allocation { peak: usize, bound: usize },
}

impl std::fmt::Debug for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Failure::Panic(m) => write!(f, "PANIC: {m}"),
            Failure::Slow(d) => write!(f, "too slow: {d:?} (limit {CASE_LIMIT:?})"),
            Failure::Allocation { peak, bound } => write!(
                f,
                "allocated {peak} bytes at once, more than the input justifies ({bound})"
            ),
        }
    }
}

/// Runs the reader of `target` over `bytes` under `catch_unwind`, timing it and tracking its
/// largest allocation; `describe` names the case (for a refused allocation).
fn guarded(
    target: &str,
    bytes: &[u8],
    describe: &dyn Fn() -> String,
) -> Result<Result<usize, String>, Failure> {
    let _ = CASE.try_with(|c| *c.borrow_mut() = describe());
    PEAK.with(|p| p.set(0));
    let start = Instant::now();
    let r = catch_unwind(AssertUnwindSafe(|| exercise::run(target, bytes)));
    let elapsed = start.elapsed();
    let peak = PEAK.with(Cell::get);
    let r = match r {
        Ok(Some(r)) => r,
        Ok(None) => return Err(Failure::Panic(format!("unknown target {target}"))),
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_owned()))
                .unwrap_or_else(|| "(no message)".to_owned());
            return Err(Failure::Panic(msg));
        }
    };
    if elapsed > CASE_LIMIT {
        return Err(Failure::Slow(elapsed));
    }
    let bound = allocation_bound(target, bytes.len());
    if peak > bound {
        return Err(Failure::Allocation { peak, bound });
    }
    Ok(r)
}

/// Saves a failing input where a developer can pick it up for `fuzz/regressions/`.
fn save_failure(target: &str, name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join("lts-hostile-input").join(target);
    let _ = std::fs::create_dir_all(&dir);
    let p = dir.join(name);
    let _ = std::fs::write(&p, bytes);
    p
}

/// Runs `body` on its own thread and fails when it does not finish in `limit` (a hang), naming
/// the case it was on.
fn with_watchdog(
    what: &str,
    limit: Duration,
    body: impl FnOnce(Arc<Mutex<String>>) + Send + 'static,
) {
    let current = Arc::new(Mutex::new(String::from("(starting)")));
    let (tx, rx) = mpsc::channel();
    let cur = current.clone();
    let handle = std::thread::Builder::new()
        .name(what.to_owned())
        .spawn(move || {
            let r = catch_unwind(AssertUnwindSafe(|| body(cur)));
            let _ = tx.send(r);
        })
        .unwrap();
    match rx.recv_timeout(limit) {
        Ok(Ok(())) => {
            handle.join().unwrap();
        }
        Ok(Err(p)) => std::panic::resume_unwind(p),
        Err(_) => panic!(
            "{what}: no result after {limit:?} (a hang?); it was running {}",
            current.lock().map(|c| c.clone()).unwrap_or_default()
        ),
    }
}

// ---------------------------------------------------------------------------------------------
// The mutator: lts-core's xorshift64* ([`Xorshift64Star::from_splitmix`]: small, seeded,
// reproducible), integers below `n` as `bits % n`.

/// Integers that break size arithmetic: zero, sign bits, type maxima, 10^12, 2^64 - small.
const NASTY_INTS: [u64; 16] = [
    0,
    1,
    0x7F,
    0x80,
    0xFF,
    0xFFFF,
    0x7FFF_FFFF,
    0x8000_0000,
    0xFFFF_FFFF,
    0x1_0000_0000,
    1_000_000_000_000,
    0x7FFF_FFFF_FFFF_FFFF,
    0x8000_0000_0000_0000,
    u64::MAX - 8,
    u64::MAX - 3,
    u64::MAX,
];

/// Float bit patterns: NaN, infinities, extremes, subnormal, negative zero.
const NASTY_F32: [u32; 7] = [
    0x7FC0_0000, // NaN
    0xFFC0_0000, // -NaN
    0x7F80_0000, // inf
    0xFF80_0000, // -inf
    0x7F7F_FFFF, // f32::MAX
    0x0000_0001, // smallest subnormal
    0x8000_0000, // -0
];

/// Replacements for the numbers of text headers and text data.
const NASTY_TEXT: [&str; 20] = [
    "1000000000000",
    "-1",
    "0",
    "-0",
    "4294967295",
    "4294967296",
    "2147483648",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999999",
    "1048577",
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "1e308",
    "1e-320",
    "0.5",
    "",
];

/// A valid input to mutate.
struct Seed {
    name: String,
    bytes: Vec<u8>,
    /// The file has text (a header, or all of it): numbers in it may be replaced.
    text: bool,
    /// (offset, width) of length and count fields worth hitting with [`NASTY_INTS`].
    fields: Vec<(usize, usize)>,
}

impl Seed {
    fn binary(name: &str, bytes: Vec<u8>) -> Self {
        Self {
            name: name.to_owned(),
            bytes,
            text: false,
            fields: Vec::new(),
        }
    }

    fn text(name: &str, bytes: Vec<u8>) -> Self {
        Self {
            text: true,
            ..Self::binary(name, bytes)
        }
    }
}

/// Byte ranges of the ASCII numbers of `b` (digits with signs, dots and exponents).
fn number_tokens(b: &[u8]) -> Vec<(usize, usize)> {
    let is_num = |c: u8| c.is_ascii_digit() || matches!(c, b'.' | b'-' | b'+' | b'e' | b'E');
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() && (i == 0 || !b[i - 1].is_ascii_alphanumeric()) {
            let mut s = i;
            if s > 0 && b[s - 1] == b'-' {
                s -= 1;
            }
            let mut e = i;
            while e < b.len() && is_num(b[e]) {
                e += 1;
            }
            out.push((s, e));
            i = e;
        } else {
            i += 1;
        }
    }
    out
}

/// Applies 1 to 4 random mutations to `seed`; returns the bytes and what was done.
fn mutate(rng: &mut Xorshift64Star, seed: &Seed) -> (Vec<u8>, Vec<String>) {
    let mut b = seed.bytes.clone();
    let mut done = Vec::new();
    let n = 1 + rng.below_mod(4);
    for _ in 0..n {
        let kinds = 10;
        let len = b.len();
        match rng.below_mod(kinds) {
            0 if len > 0 => {
                let (i, bit) = (rng.below_mod(len), rng.below_mod(8));
                b[i] ^= 1 << bit;
                done.push(format!("flip bit {bit} of byte {i}"));
            }
            1 if len > 0 => {
                let i = rng.below_mod(len);
                let v = match rng.below_mod(3) {
                    0 => 0,
                    1 => 0xFF,
                    _ => rng.next_u64() as u8,
                };
                b[i] = v;
                done.push(format!("byte {i} = {v:#04x}"));
            }
            2 => {
                let cut = rng.below_mod(len + 1);
                b.truncate(cut);
                done.push(format!("truncate to {cut} bytes"));
            }
            3 => {
                let at = rng.below_mod(len + 1);
                let k = 1 + rng.below_mod(16);
                let ins: Vec<u8> = if seed.text && rng.below_mod(2) == 0 {
                    (0..k)
                        .map(|_| b" \n\r-0123456789.e#\t"[rng.below_mod(18)])
                        .collect()
                } else {
                    (0..k).map(|_| rng.next_u64() as u8).collect()
                };
                b.splice(at..at, ins);
                done.push(format!("insert {k} bytes at {at}"));
            }
            4 if len > 0 => {
                let at = rng.below_mod(len);
                let k = (1 + rng.below_mod(32)).min(len - at);
                b.drain(at..at + k);
                done.push(format!("delete {k} bytes at {at}"));
            }
            5 if len > 0 => {
                let width = [1, 2, 4, 8][rng.below_mod(4)];
                let at = rng.below_mod(len);
                let v = NASTY_INTS[rng.below_mod(NASTY_INTS.len())];
                let be = rng.below_mod(4) == 0;
                put_int(&mut b, at, width, v, be);
                done.push(format!(
                    "{width}-byte {} {v:#x} at {at}",
                    if be { "big-endian" } else { "little-endian" }
                ));
            }
            6 if len > 1 => {
                let from = rng.below_mod(len);
                let k = (1 + rng.below_mod(64)).min(len - from);
                let at = rng.below_mod(len + 1);
                let piece = b[from..from + k].to_vec();
                b.splice(at..at, piece);
                done.push(format!("copy {k} bytes from {from} to {at}"));
            }
            7 if len >= 4 => {
                // Aligned words: CDR fields, float coordinates.
                let at = rng.below_mod(len / 4) * 4;
                if rng.below_mod(2) == 0 {
                    let v = NASTY_INTS[rng.below_mod(NASTY_INTS.len())] as u32;
                    put_int(&mut b, at, 4, u64::from(v), false);
                    done.push(format!("aligned u32 {v:#x} at {at}"));
                } else {
                    let v = NASTY_F32[rng.below_mod(NASTY_F32.len())];
                    put_int(&mut b, at, 4, u64::from(v), false);
                    done.push(format!("aligned f32 bits {v:#x} at {at}"));
                }
            }
            8 if !seed.fields.is_empty() => {
                let (at, width) = seed.fields[rng.below_mod(seed.fields.len())];
                let v = NASTY_INTS[rng.below_mod(NASTY_INTS.len())];
                put_int(&mut b, at, width, v, false);
                done.push(format!("length field at {at} ({width} bytes) = {v:#x}"));
            }
            9 if seed.text => {
                let toks = number_tokens(&b);
                if !toks.is_empty() {
                    let (s, e) = toks[rng.below_mod(toks.len())];
                    let t = NASTY_TEXT[rng.below_mod(NASTY_TEXT.len())];
                    let old = String::from_utf8_lossy(&b[s..e]).into_owned();
                    b.splice(s..e, t.bytes());
                    done.push(format!("number {old:?} at {s} -> {t:?}"));
                }
            }
            _ => {}
        }
    }
    (b, done)
}

fn put_int(b: &mut [u8], at: usize, width: usize, v: u64, big_endian: bool) {
    let bytes = if big_endian {
        v.to_be_bytes()[8 - width..].to_vec()
    } else {
        v.to_le_bytes()[..width].to_vec()
    };
    for (k, x) in bytes.into_iter().enumerate() {
        if let Some(slot) = b.get_mut(at + k) {
            *slot = x;
        }
    }
}

/// Cases per reader.
fn iterations() -> usize {
    std::env::var("LTS_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(DEFAULT_ITERS)
}

/// Mutates the seeds of `target` [`iterations`] times and checks every decode; the seeds
/// themselves must decode `Ok`.
fn fuzz_target(target: &'static str, seeds: Vec<Seed>) {
    assert!(!seeds.is_empty());
    let iters = iterations();
    // Hang detection: generous, scaled with the work.
    let limit = Duration::from_secs(120) + CASE_LIMIT * (iters as u32 / 200);
    with_watchdog(target, limit, move |current| {
        for s in &seeds {
            let r = guarded(target, &s.bytes, &|| format!("{target} seed {}", s.name));
            match r {
                Ok(Ok(_)) => {}
                other => panic!("{target}: seed {} does not read: {other:?}", s.name),
            }
        }
        let target_no = exercise::TARGETS
            .iter()
            .position(|t| *t == target)
            .unwrap_or(99) as u64;
        let mut failures: Vec<String> = Vec::new();
        let mut outcomes: BTreeMap<&str, usize> = BTreeMap::new();
        for case in 0..iters {
            let case_seed = (target_no << 40) ^ case as u64;
            let mut rng = Xorshift64Star::from_splitmix(case_seed);
            let seed = &seeds[rng.below_mod(seeds.len())];
            let (bytes, muts) = mutate(&mut rng, seed);
            let describe = || {
                format!(
                    "{target} case {case} (case seed {case_seed:#x}), seed input {}, mutations [{}]",
                    seed.name,
                    muts.join("; ")
                )
            };
            if let Ok(mut c) = current.lock() {
                *c = describe();
            }
            match guarded(target, &bytes, &describe) {
                Ok(Ok(_)) => *outcomes.entry("ok").or_default() += 1,
                Ok(Err(_)) => *outcomes.entry("error").or_default() += 1,
                Err(f) => {
                    let saved = save_failure(target, &format!("case-{case_seed:x}"), &bytes);
                    failures.push(format!(
                        "{}: {f:?} (input saved to {})",
                        describe(),
                        saved.display()
                    ));
                }
            }
        }
        eprintln!("{target}: {iters} mutated cases: {outcomes:?}");
        assert!(
            failures.is_empty(),
            "{target}: {} of {iters} cases failed; the first ones:\n{}",
            failures.len(),
            failures
                .iter()
                .take(10)
                .cloned()
                .collect::<Vec<_>>()
                .join("\n")
        );
    });
}

// ---------------------------------------------------------------------------------------------
// Seeds

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../fixtures/formats")
            .join(name),
    )
    .unwrap()
}

fn yaw(t: [f64; 3], deg: f64) -> Pose {
    Isometry3::new(Vector3::from(t), Vector3::z() * deg.to_radians())
}

/// A point set with scalar fields of several kinds.
fn sample_points(n: usize) -> PointSet {
    let xyz = (0..n)
        .map(|i| {
            let t = i as f64;
            [t * 0.25, -t * 1.5, (t * 0.7).sin()]
        })
        .collect();
    let mut p = PointSet {
        xyz,
        scalars: Vec::new(),
    };
    p.set_scalar(
        "intensity",
        ScalarKind::U8,
        (0..n).map(|i| (i % 256) as f64).collect(),
    );
    p.set_scalar(
        "ring",
        ScalarKind::U16,
        (0..n).map(|i| (i % 32) as f64).collect(),
    );
    p.set_scalar(
        "t",
        ScalarKind::F64,
        (0..n).map(|i| i as f64 * 1e-3).collect(),
    );
    p.set_scalar(
        "c",
        ScalarKind::I8,
        (0..n).map(|i| (i % 7) as f64 - 3.0).collect(),
    );
    p
}

fn pcd_seeds() -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let mut out = Vec::new();
    for enc in [
        PcdEncoding::Ascii,
        PcdEncoding::Binary,
        PcdEncoding::BinaryCompressed,
    ] {
        let f = dir.path().join("s.pcd");
        write_pcd(&f, &sample_points(24), enc).unwrap();
        out.push(Seed::text(
            &format!("write_pcd {enc:?}"),
            std::fs::read(&f).unwrap(),
        ));
    }
    for name in [
        "xyzi_count_padding_ascii.pcd",
        "organised_xyzrgb_binary.pcd",
        "xyzi_ring_time_binary_compressed.pcd",
    ] {
        out.push(Seed::text(name, fixture(name)));
    }
    out
}

fn ply_seeds() -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let mut out = Vec::new();
    for enc in [
        PlyEncoding::Ascii,
        PlyEncoding::BinaryLittleEndian,
        PlyEncoding::BinaryBigEndian,
    ] {
        let f = dir.path().join("s.ply");
        let opts = PlyWriteOptions {
            encoding: enc,
            xyz_kind: ScalarKind::F32,
        };
        write_ply(&f, &sample_points(16), &opts).unwrap();
        out.push(Seed::text(
            &format!("write_ply {enc:?}"),
            std::fs::read(&f).unwrap(),
        ));
    }
    for name in [
        "vertex_after_face_binary_little_endian.ply",
        "xyz_faces_ascii.ply",
        "xyzi_binary_big_endian.ply",
    ] {
        out.push(Seed::text(name, fixture(name)));
    }
    // Faces (lists) before the vertices, binary.
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
    for face in [[0i32, 1, 1], [1, 0, 0]] {
        b.push(3);
        for v in face {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    for v in [1.0f32, 2.0, 3.0, -1.0, 0.5, 8.0] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    out.push(Seed::text("faces before vertices", b));
    out
}

fn lzf_seed(name: &str, data: &[u8]) -> Seed {
    let mut b = (data.len() as u32).to_le_bytes().to_vec();
    b.extend_from_slice(&lzf::compress(data));
    Seed {
        fields: vec![(0, 4)],
        ..Seed::binary(name, b)
    }
}

fn lzf_seeds() -> Vec<Seed> {
    let text: Vec<u8> = b"the quick brown fox jumps over the lazy dog; "
        .iter()
        .copied()
        .cycle()
        .take(900)
        .collect();
    let floats: Vec<u8> = (0..200)
        .flat_map(|i| ((i / 3) as f32 * 0.5).to_le_bytes())
        .collect();
    let mut rng = Xorshift64Star::from_splitmix(7);
    let noise: Vec<u8> = (0..300).map(|_| rng.next_u64() as u8).collect();
    vec![
        lzf_seed("text", &text),
        lzf_seed("floats", &floats),
        lzf_seed("zeros", &[0u8; 600]),
        lzf_seed("noise", &noise),
        lzf_seed("empty", &[]),
    ]
}

fn kitti_bin_seeds() -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("000000.bin");
    let scan = Scan {
        stamp_ns: 0,
        frame_id: "velodyne".into(),
        points: (0..20)
            .map(|i| [f64::from(i) * 0.5, -f64::from(i), 1.25])
            .collect(),
        intensity: Some((0..20).map(|i| i as f32 / 20.0).collect()),
    };
    write_kitti_bin(&f, &scan).unwrap();
    vec![Seed::binary("write_kitti_bin", std::fs::read(&f).unwrap())]
}

fn kitti_poses_seeds() -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("poses.txt");
    let poses: Vec<Pose> = (0..6)
        .map(|i| yaw([f64::from(i) * 1.5, 0.25, -0.5], f64::from(i) * 17.0))
        .collect();
    write_kitti_poses(&f, &poses).unwrap();
    vec![
        Seed::text("write_kitti_poses", std::fs::read(&f).unwrap()),
        Seed::text(
            "hand-written",
            b"# comment\r\n1 0 0 0 0 1 0 0 0 0 1 0\r\n\r\n  1.000000e+00 9.043680e-12 2.326809e-11 5.551115e-17 9.043683e-12 1.000000e+00 2.392370e-10 3.330669e-16 2.326810e-11 2.392370e-10 9.999999e-01 -4.440892e-16\n".to_vec(),
        ),
    ]
}

/// An organised, big-endian cloud with padding, float64 coordinates and uint16 intensity.
fn organised_cloud() -> PointCloud2 {
    let (h, w, step) = (2u32, 3u32, 32u32);
    let row_step = w * step + 8;
    let mut data = vec![0u8; (row_step * h) as usize];
    for r in 0..h {
        for c in 0..w {
            let base = (r * row_step + c * step) as usize;
            let v = f64::from(r * w + c);
            let x = if r == 1 && c == 1 { f64::NAN } else { v };
            data[base..base + 8].copy_from_slice(&x.to_be_bytes());
            data[base + 8..base + 16].copy_from_slice(&(-v).to_be_bytes());
            data[base + 16..base + 24].copy_from_slice(&(v * 0.5).to_be_bytes());
            data[base + 24..base + 26].copy_from_slice(&((r * 100 + c) as u16).to_be_bytes());
        }
    }
    PointCloud2 {
        header: Header {
            stamp: Time {
                sec: 12,
                nanosec: 5,
            },
            frame_id: "os_sensor".into(),
        },
        height: h,
        width: w,
        fields: vec![
            PointField::new("x", 0, PointField::FLOAT64),
            PointField::new("y", 8, PointField::FLOAT64),
            PointField::new("z", 16, PointField::FLOAT64),
            PointField::new("intensity", 24, PointField::UINT16),
        ],
        is_bigendian: true,
        point_step: step,
        row_step,
        data,
        is_dense: false,
    }
}

fn xyzi(n: usize) -> PointCloud2 {
    let pts: Vec<[f32; 3]> = (0..n).map(|i| [i as f32, 0.5, -(i as f32)]).collect();
    let inten: Vec<f32> = (0..n).map(|i| i as f32 * 2.0).collect();
    lts_formats::ros2::pointcloud2::xyzi_cloud(
        Time {
            sec: 100,
            nanosec: 7,
        },
        "lidar",
        &pts,
        Some(&inten),
    )
}

fn tf_message() -> TfMessage {
    let edge = |parent: &str, child: &str, p: Pose| TransformStamped {
        header: Header {
            stamp: Time { sec: 3, nanosec: 0 },
            frame_id: parent.into(),
        },
        child_frame_id: child.into(),
        transform: TransformMsg::from_pose(&p),
    };
    TfMessage {
        transforms: vec![
            edge("map", "odom", yaw([1.0, 2.0, 0.0], 30.0)),
            edge("odom", "base_link", yaw([0.5, 0.0, 0.0], -10.0)),
            edge("base_link", "lidar", yaw([0.0, 0.0, 1.8], 0.0)),
        ],
    }
}

fn odometry() -> Odometry {
    let mut o = Odometry {
        header: Header {
            stamp: Time {
                sec: 5,
                nanosec: 500,
            },
            frame_id: "odom".into(),
        },
        child_frame_id: "base_link".into(),
        ..Odometry::default()
    };
    o.pose.pose = PoseMsg::from_pose(&yaw([3.0, -1.0, 0.2], 45.0));
    o
}

fn pose_stamped(i: i32) -> PoseStamped {
    PoseStamped {
        header: Header {
            stamp: Time {
                sec: 10 + i,
                nanosec: 0,
            },
            frame_id: "map".into(),
        },
        pose: PoseMsg::from_pose(&yaw([f64::from(i), 0.0, 0.0], f64::from(i) * 5.0)),
    }
}

/// The input of the `cdr_pointcloud2` target: a type byte (see `exercise::CDR_KINDS`), then CDR.
fn typed(kind: u8, cdr: Vec<u8>) -> Vec<u8> {
    let mut b = vec![kind];
    b.extend(cdr);
    b
}

fn cdr_seeds() -> Vec<Seed> {
    vec![
        Seed::binary("xyzi cloud", typed(0, xyzi(5).to_cdr())),
        Seed::binary(
            "organised big-endian cloud",
            typed(0, organised_cloud().to_cdr()),
        ),
        Seed::binary("empty cloud", typed(0, xyzi(0).to_cdr())),
        Seed::binary("PoseStamped", typed(1, pose_stamped(1).to_cdr())),
        Seed::binary("Odometry", typed(2, odometry().to_cdr())),
        Seed::binary("TFMessage", typed(3, tf_message().to_cdr())),
    ]
}

// Hand-built MCAP records (the writers of the mcap crate always put CRCs, which stop most
// mutations before the interesting parts: these have none).

const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

fn mcap_str(s: &str) -> Vec<u8> {
    let mut v = (s.len() as u32).to_le_bytes().to_vec();
    v.extend_from_slice(s.as_bytes());
    v
}

/// A record: opcode, u64 length, body.
fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
    let mut v = vec![opcode];
    v.extend_from_slice(&(body.len() as u64).to_le_bytes());
    v.extend_from_slice(body);
    v
}

fn schema_record(id: u16, name: &str) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend(mcap_str(name));
    b.extend(mcap_str("ros2msg"));
    b.extend(mcap_str("")); // data, as a u32 length too
    record(0x03, &b)
}

fn channel_record(id: u16, schema: u16, topic: &str, meta: &[(&str, &str)]) -> Vec<u8> {
    let mut b = id.to_le_bytes().to_vec();
    b.extend_from_slice(&schema.to_le_bytes());
    b.extend(mcap_str(topic));
    b.extend(mcap_str("cdr"));
    let map: Vec<u8> = meta
        .iter()
        .flat_map(|(k, v)| [mcap_str(k), mcap_str(v)].concat())
        .collect();
    b.extend_from_slice(&(map.len() as u32).to_le_bytes());
    b.extend(map);
    record(0x04, &b)
}

fn message_record(channel: u16, seq: u32, t: u64, data: &[u8]) -> Vec<u8> {
    let mut b = channel.to_le_bytes().to_vec();
    b.extend_from_slice(&seq.to_le_bytes());
    b.extend_from_slice(&t.to_le_bytes());
    b.extend_from_slice(&t.to_le_bytes());
    b.extend_from_slice(data);
    record(0x05, &b)
}

/// A zstd frame holding `data` in raw blocks (no compression, so mutations of `data` survive).
fn zstd_raw_frame(data: &[u8]) -> Vec<u8> {
    let mut f = vec![0x28, 0xB5, 0x2F, 0xFD];
    // Frame header: single segment, 4-byte content size.
    f.push(0xA0);
    f.extend_from_slice(&(data.len() as u32).to_le_bytes());
    let blocks: Vec<&[u8]> = if data.is_empty() {
        vec![&[]]
    } else {
        data.chunks(1 << 16).collect()
    };
    for (i, blk) in blocks.iter().enumerate() {
        let last = u32::from(i + 1 == blocks.len());
        let head = last | ((blk.len() as u32) << 3); // block type 0: raw
        f.extend_from_slice(&head.to_le_bytes()[..3]);
        f.extend_from_slice(blk);
    }
    f
}

/// A chunk record holding `records`, compressed as `compression` ("" or "zstd" raw blocks),
/// CRC 0; also returns the body offsets of its size fields.
fn chunk_record(
    records: &[u8],
    compression: &str,
    claimed: Option<u64>,
) -> (Vec<u8>, Vec<(usize, usize)>) {
    let stored = match compression {
        "zstd" => zstd_raw_frame(records),
        _ => records.to_vec(),
    };
    let mut b = Vec::new();
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(&10u64.to_le_bytes());
    let size_at = b.len();
    b.extend_from_slice(&claimed.unwrap_or(records.len() as u64).to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    let comp_at = b.len();
    b.extend(mcap_str(compression));
    let len_at = b.len();
    b.extend_from_slice(&(stored.len() as u64).to_le_bytes());
    b.extend(stored);
    let fields = vec![(9 + size_at, 8), (9 + comp_at, 4), (9 + len_at, 8)];
    (record(0x06, &b), fields)
}

/// Offsets of the record length fields of a sequence of records starting at `start`.
fn record_length_fields(file: &[u8], start: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut pos = start;
    while pos + 9 <= file.len() {
        out.push((pos + 1, 8));
        let len = u64::from_le_bytes(file[pos + 1..pos + 9].try_into().unwrap());
        match usize::try_from(len)
            .ok()
            .and_then(|l| (pos + 9).checked_add(l))
        {
            Some(next) if next <= file.len() => pos = next,
            _ => break,
        }
    }
    out
}

/// The records lts reads: a cloud, a pose, an odometry and a transform topic.
fn mcap_records() -> Vec<u8> {
    let mut r = Vec::new();
    r.extend(schema_record(1, "sensor_msgs/msg/PointCloud2"));
    r.extend(schema_record(2, "geometry_msgs/msg/PoseStamped"));
    r.extend(schema_record(3, "tf2_msgs/msg/TFMessage"));
    r.extend(schema_record(4, "nav_msgs/msg/Odometry"));
    r.extend(channel_record(1, 1, "/lidar", &[]));
    r.extend(channel_record(2, 2, "/pose", &[]));
    r.extend(channel_record(
        3,
        3,
        "/tf_static",
        &[("durability", "transient_local")],
    ));
    r.extend(channel_record(4, 4, "/odom", &[]));
    r.extend(message_record(3, 0, 1_000, &tf_message().to_cdr()));
    for i in 0..2 {
        r.extend(message_record(
            1,
            i,
            2_000 + u64::from(i),
            &xyzi(3).to_cdr(),
        ));
        r.extend(message_record(
            2,
            i,
            2_000 + u64::from(i),
            &pose_stamped(i as i32).to_cdr(),
        ));
    }
    r.extend(message_record(1, 9, 3_000, &organised_cloud().to_cdr()));
    r.extend(message_record(4, 0, 3_000, &odometry().to_cdr()));
    r
}

/// A file of `body` records: magic, header, body, data end, a footer without summary, magic.
fn mcap_file(body: &[u8]) -> Vec<u8> {
    let mut f = MCAP_MAGIC.to_vec();
    f.extend(record(
        0x01,
        &[mcap_str("ros2"), mcap_str("hostile")].concat(),
    ));
    f.extend_from_slice(body);
    f.extend(record(0x0F, &0u32.to_le_bytes()));
    f.extend(record(0x02, &[0u8; 20]));
    f.extend_from_slice(MCAP_MAGIC);
    f
}

fn mcap_seed(name: &str, file: Vec<u8>, extra: Vec<(usize, usize)>) -> Seed {
    let mut fields = record_length_fields(&file, MCAP_MAGIC.len());
    fields.extend(extra);
    Seed {
        fields,
        ..Seed::binary(name, file)
    }
}

fn mcap_seeds() -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let mut out = Vec::new();

    // The crate's writer: zstd chunks, summary, CRCs.
    let f = dir.path().join("w.mcap");
    let mut w = McapRos2Writer::create(&f).unwrap();
    let lidar = w.add_channel("/lidar", Ros2Kind::PointCloud2).unwrap();
    let pose = w.add_channel("/pose", Ros2Kind::PoseStamped).unwrap();
    for i in 0..3i64 {
        let pts: Vec<[f32; 3]> = (0..4).map(|k| [k as f32, i as f32, 1.0]).collect();
        w.write_cloud(lidar, 1_000 + i, "lidar", &pts, None)
            .unwrap();
        w.write_pose(pose, 1_000 + i, "map", &yaw([i as f64, 0.0, 0.0], 3.0))
            .unwrap();
    }
    w.finish().unwrap();
    let bytes = std::fs::read(&f).unwrap();
    out.push(mcap_seed(
        "McapRos2Writer (zstd chunks, summary)",
        bytes,
        Vec::new(),
    ));

    // The mcap crate's writer, lz4 chunks, with tf and odometry.
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .compression(Some(mcap::Compression::Lz4))
            .create(&mut buf)
            .unwrap();
        let s = w
            .add_schema("tf2_msgs/msg/TFMessage", "ros2msg", b"")
            .unwrap();
        let c = w.add_channel(s, "/tf", "cdr", &Default::default()).unwrap();
        let so = w
            .add_schema("nav_msgs/msg/Odometry", "ros2msg", b"")
            .unwrap();
        let co = w
            .add_channel(so, "/odom", "cdr", &Default::default())
            .unwrap();
        for (seq, (ch, data)) in [(c, tf_message().to_cdr()), (co, odometry().to_cdr())]
            .into_iter()
            .enumerate()
        {
            let header = mcap::records::MessageHeader {
                channel_id: ch,
                sequence: seq as u32,
                log_time: 5,
                publish_time: 5,
            };
            w.write_to_known_channel(&header, &data).unwrap();
        }
        w.finish().unwrap();
    }
    out.push(mcap_seed(
        "mcap crate (lz4 chunks, summary)",
        buf.into_inner(),
        Vec::new(),
    ));

    // Hand-built, no CRCs: records at the top level, in an uncompressed chunk, in a zstd chunk.
    let records = mcap_records();
    out.push(mcap_seed(
        "top-level records",
        mcap_file(&records),
        Vec::new(),
    ));
    let header_len =
        MCAP_MAGIC.len() + record(0x01, &[mcap_str("ros2"), mcap_str("hostile")].concat()).len();
    for comp in ["", "zstd"] {
        let (chunk, fields) = chunk_record(&records, comp, None);
        let mut extra: Vec<(usize, usize)> = fields
            .into_iter()
            .map(|(o, w)| (header_len + o, w))
            .collect();
        if comp.is_empty() {
            // The records inside the chunk: their lengths too.
            let inner_at = header_len + chunk.len() - records.len();
            extra.extend(
                record_length_fields(&records, 0)
                    .into_iter()
                    .map(|(o, w)| (inner_at + o, w)),
            );
        }
        let name = if comp.is_empty() {
            "uncompressed chunk"
        } else {
            "zstd chunk (raw blocks)"
        };
        out.push(mcap_seed(name, mcap_file(&chunk), extra));
    }
    out
}

// ---------------------------------------------------------------------------------------------
// The mutation tests, one per reader (they run in parallel)

#[test]
fn mutations_of_valid_inputs_mcap() {
    fuzz_target("mcap", mcap_seeds());
}

#[test]
fn mutations_of_valid_inputs_cdr_pointcloud2() {
    fuzz_target("cdr_pointcloud2", cdr_seeds());
}

#[test]
fn mutations_of_valid_inputs_pcd() {
    fuzz_target("pcd", pcd_seeds());
}

#[test]
fn mutations_of_valid_inputs_lzf() {
    fuzz_target("lzf", lzf_seeds());
}

#[test]
fn mutations_of_valid_inputs_ply() {
    fuzz_target("ply", ply_seeds());
}

#[test]
fn mutations_of_valid_inputs_kitti_bin() {
    fuzz_target("kitti_bin", kitti_bin_seeds());
}

#[test]
fn mutations_of_valid_inputs_kitti_poses() {
    fuzz_target("kitti_poses", kitti_poses_seeds());
}

// ---------------------------------------------------------------------------------------------
// Claimed sizes far beyond the input

/// A hand-made nasty input: target, name (its file name in the corpus), bytes, and a piece of
/// the error it must give (`None`: `Ok` or any error).
struct Nasty {
    target: &'static str,
    name: &'static str,
    bytes: Vec<u8>,
    error: Option<&'static str>,
}

fn nasty(target: &'static str, name: &'static str, bytes: Vec<u8>, error: &'static str) -> Nasty {
    Nasty {
        target,
        name,
        bytes,
        error: Some(error),
    }
}

const PCD_XYZ: &str = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n";
const PLY_XYZ: &str = "property float x\nproperty float y\nproperty float z\n";

fn pcd_compressed(header: &str, compressed: u32, uncompressed: u32, stream: &[u8]) -> Vec<u8> {
    let mut b = format!("{header}DATA binary_compressed\n").into_bytes();
    b.extend_from_slice(&compressed.to_le_bytes());
    b.extend_from_slice(&uncompressed.to_le_bytes());
    b.extend_from_slice(stream);
    b
}

fn cloud_cdr(edit: impl FnOnce(&mut PointCloud2)) -> Vec<u8> {
    let mut c = xyzi(1);
    edit(&mut c);
    typed(0, c.to_cdr())
}

/// Byte offset (in the CDR buffer, header included) of the `u32` that follows the header and
/// frame id of [`xyzi`]: its height; then width, the fields count...
fn cloud_offsets() -> (usize, usize) {
    // 4 encapsulation + 8 stamp + 4 length + "lidar\0" (6) = 22, aligned to 4 -> 24.
    let height = 24;
    (height, height + 8)
}

fn nasty_inputs() -> Vec<Nasty> {
    let ten = [0u8; 10];
    let mut v = Vec::new();

    // PCD
    let mut b =
        format!("{PCD_XYZ}WIDTH 1000000\nHEIGHT 1000000\nPOINTS 1000000000000\nDATA binary\n")
            .into_bytes();
    b.extend_from_slice(&ten);
    v.push(nasty(
        "pcd",
        "binary_10e12_points_10_bytes.pcd",
        b,
        "1000000000000 points",
    ));
    v.push(nasty(
        "pcd",
        "ascii_10e12_points_one_line.pcd",
        format!("{PCD_XYZ}WIDTH 1000000\nHEIGHT 1000000\nDATA ascii\n1 2 3\n").into_bytes(),
        "holds only 1",
    ));
    v.push(nasty(
        "pcd",
        "compressed_10e12_points.pcd",
        pcd_compressed(
            &format!("{PCD_XYZ}WIDTH 1000000\nHEIGHT 1000000\n"),
            2,
            u32::MAX,
            &[0, 1],
        ),
        "1000000000000 points",
    ));
    v.push(nasty(
        "pcd",
        "compressed_claims_4gib_uncompressed.pcd",
        pcd_compressed(
            "FIELDS x y z\nSIZE 1 1 1\nTYPE I I I\nWIDTH 1431655765\n",
            2,
            u32::MAX,
            &[0, 1],
        ),
        "LZF output is 1 bytes, expected 4294967295",
    ));
    let many: Vec<String> = (0..97).map(|i| format!("f{i}")).collect();
    let counts = vec!["1048576"; 100].join(" ");
    v.push(nasty(
        "pcd",
        "ascii_count_2pow20_on_100_fields.pcd",
        format!(
            "FIELDS x y z {}\nCOUNT {counts}\nWIDTH 1\nDATA ascii\n1 2 3\n",
            many.join(" ")
        )
        .into_bytes(),
        "expected 104857600 values, found 3",
    ));
    v.push(nasty(
        "pcd",
        "width_times_height_overflows_u32.pcd",
        format!("{PCD_XYZ}WIDTH 4294967295\nHEIGHT 4294967295\nDATA binary\n").into_bytes(),
        "18446744065119617025 points",
    ));

    // PLY
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\n{PLY_XYZ}end_header\n"
    )
    .into_bytes();
    b.extend_from_slice(&ten);
    v.push(nasty(
        "ply",
        "binary_10e12_vertices_10_bytes.ply",
        b,
        "1000000000000 vertex elements",
    ));
    v.push(nasty(
        "ply",
        "ascii_10e12_vertices_one_line.ply",
        format!(
            "ply\nformat ascii 1.0\nelement vertex 1000000000000\n{PLY_XYZ}end_header\n1 2 3\n"
        )
        .into_bytes(),
        "ends at element 1",
    ));
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\nelement face 18446744073709551615\nproperty list uint int idx\nelement vertex 1\n{PLY_XYZ}end_header\n"
    )
    .into_bytes();
    b.extend_from_slice(&ten);
    v.push(nasty(
        "ply",
        "faces_2pow64_before_vertices.ply",
        b,
        "18446744073709551615 face elements",
    ));
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex 1\n{PLY_XYZ}property list uint uchar idx\nend_header\n"
    )
    .into_bytes();
    b.extend_from_slice(&[0u8; 12]);
    b.extend_from_slice(&u32::MAX.to_le_bytes());
    v.push(nasty(
        "ply",
        "list_of_4g_items.ply",
        b,
        "ends (16 bytes) inside vertex element 0",
    ));

    // PointCloud2 (CDR)
    v.push(nasty(
        "cdr_pointcloud2",
        "cloud_10e12_points_16_bytes",
        cloud_cdr(|c| {
            c.width = 1_000_000;
            c.height = 1_000_000;
            c.row_step = 16_000_000;
        }),
        "data has 16 bytes, less than height 1000000 x row_step 16000000",
    ));
    v.push(nasty(
        "cdr_pointcloud2",
        "cloud_u32_max_dimensions",
        cloud_cdr(|c| {
            c.width = u32::MAX;
            c.height = u32::MAX;
            c.row_step = u32::MAX;
            c.point_step = 16;
        }),
        "row_step 4294967295 is less than width 4294967295 x point_step 16",
    ));
    v.push(Nasty {
        target: "cdr_pointcloud2",
        name: "cloud_4g_empty_rows",
        bytes: typed(
            0,
            xyzi(0)
                .to_cdr()
                .into_iter()
                .enumerate()
                .map(|(i, b)| if (24..28).contains(&i) { 0xFF } else { b })
                .collect(),
        ),
        error: None,
    });
    let (height_at, fields_at) = cloud_offsets();
    let mut b = xyzi(1).to_cdr();
    assert_eq!(b[height_at..height_at + 4], 1u32.to_le_bytes());
    b[fields_at..fields_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    v.push(nasty(
        "cdr_pointcloud2",
        "cloud_4g_fields",
        typed(0, b),
        "claims 4294967295 elements",
    ));
    let mut b = xyzi(1).to_cdr();
    // The data's length, then its 16 bytes, then is_dense.
    let at = b.len() - 1 - 16 - 4;
    assert_eq!(b[at..at + 4], 16u32.to_le_bytes());
    b[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    v.push(nasty(
        "cdr_pointcloud2",
        "cloud_data_length_4g",
        typed(0, b),
        "uint8[] sequence at byte",
    ));
    let mut b = tf_message().to_cdr();
    b[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
    v.push(nasty(
        "cdr_pointcloud2",
        "tf_4g_transforms",
        typed(3, b),
        "claims 4294967295 elements",
    ));

    // MCAP
    let mut b = mcap_file(&[]);
    let at = b.len() - MCAP_MAGIC.len() - 29 - 13; // the data end record's length
    b[at + 1..at + 9].copy_from_slice(&1_000_000_000_000u64.to_le_bytes());
    v.push(nasty(
        "mcap",
        "record_claims_10e12_bytes.mcap",
        b,
        "claims 1000000000000 bytes",
    ));
    let recs = mcap_records();
    v.push(nasty(
        "mcap",
        "zstd_chunk_claims_10e12_uncompressed.mcap",
        mcap_file(&chunk_record(&recs, "zstd", Some(1_000_000_000_000)).0),
        "uncompressed size 1000000000000 is more than",
    ));
    v.push(nasty(
        "mcap",
        "zstd_chunk_claims_4gib_uncompressed.mcap",
        mcap_file(&chunk_record(&recs, "zstd", Some(1 << 32)).0),
        "but its header says 4294967296",
    ));
    v.push(nasty(
        "mcap",
        "zstd_chunk_says_less_than_it_holds.mcap",
        mcap_file(&chunk_record(&recs, "zstd", Some(100)).0),
        "chunk decompresses to more bytes but its header says 100",
    ));
    let mut inner = schema_record(1, "sensor_msgs/msg/PointCloud2");
    inner.extend(channel_record(1, 1, "/lidar", &[]));
    let mut huge = message_record(1, 0, 1, &xyzi(1).to_cdr());
    huge[1..9].copy_from_slice(&1_000_000_000_000u64.to_le_bytes());
    inner.extend(huge);
    v.push(nasty(
        "mcap",
        "zstd_chunk_record_claims_10e12_bytes.mcap",
        mcap_file(&chunk_record(&inner, "zstd", None).0),
        "claims 1000000000000 bytes",
    ));
    let mut chan = channel_record(1, 0, "/lidar", &[]);
    chan[13..17].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes()); // the topic's length
    v.push(nasty(
        "mcap",
        "topic_length_4gib.mcap",
        mcap_file(&chan),
        "topic needs 4294967280 bytes",
    ));
    let mut chan = channel_record(1, 0, "/l", &[("a", "b")]);
    let at = chan.len() - 14; // the metadata map's byte length
    chan[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    v.push(nasty(
        "mcap",
        "metadata_length_4gib.mcap",
        mcap_file(&chan),
        "metadata needs 4294967295 bytes",
    ));
    let mut sch = schema_record(1, "x");
    let at = sch.len() - 4;
    sch[at..].copy_from_slice(&u32::MAX.to_le_bytes());
    v.push(nasty(
        "mcap",
        "schema_data_length_4gib.mcap",
        mcap_file(&sch),
        "schema data needs 4294967295 bytes",
    ));
    let mut b = mcap_file(&[]);
    b.truncate(b.len() - MCAP_MAGIC.len() - 29 - 2);
    v.push(nasty(
        "mcap",
        "cut_in_data_end.mcap",
        b,
        "claims 4 bytes but only 2 follow",
    ));
    // A summary whose statistics claim a 4 GiB map: the summary is refused, the scan reads.
    let mut f = MCAP_MAGIC.to_vec();
    f.extend(record(
        0x01,
        &[mcap_str("ros2"), mcap_str("hostile")].concat(),
    ));
    f.extend(record(0x0F, &0u32.to_le_bytes()));
    let summary_start = f.len() as u64;
    let mut stats = vec![0u8; 8 + 2 + 4 * 4 + 8 + 8];
    stats.extend_from_slice(&u32::MAX.to_le_bytes());
    f.extend(record(0x0B, &stats));
    let mut footer = summary_start.to_le_bytes().to_vec();
    footer.extend_from_slice(&[0u8; 12]);
    f.extend(record(0x02, &footer));
    f.extend_from_slice(MCAP_MAGIC);
    v.push(Nasty {
        target: "mcap",
        name: "statistics_map_length_4gib.mcap",
        bytes: f,
        error: None,
    });

    // LZF: a 4 GiB announced size, two bytes of stream.
    v.push(nasty(
        "lzf",
        "announces_4gib_from_2_bytes.lzf",
        vec![0xFF, 0xFF, 0xFF, 0xFF, 0, b'a'],
        "LZF output is 1 bytes, expected 4294967295",
    ));
    v.push(nasty(
        "lzf",
        "back_reference_before_start.lzf",
        vec![10, 0, 0, 0, 0xE0, 0xFF, 0xFF],
        "reaches",
    ));

    // KITTI
    v.push(nasty(
        "kitti_bin",
        "17_bytes.bin",
        vec![0u8; 17],
        "not a multiple of 16",
    ));
    let mut nan = Vec::new();
    for x in [f32::NAN, f32::INFINITY, 1.0, 0.5] {
        nan.extend_from_slice(&x.to_le_bytes());
    }
    v.push(Nasty {
        target: "kitti_bin",
        name: "nan_and_inf_point.bin",
        bytes: nan,
        error: None,
    });
    v.push(nasty(
        "kitti_poses",
        "shear_with_determinant_1.txt",
        b"1 1000 0 0 0 1 0 0 0 0 1 0\n".to_vec(),
        "not a rotation",
    ));
    v.push(nasty(
        "kitti_poses",
        "products_overflow_to_nan.txt",
        b"1e200 1e200 0 0 1e200 1e200 0 0 0 0 1 0\n".to_vec(),
        "not a rotation",
    ));
    v.push(nasty(
        "kitti_poses",
        "twenty_thousand_numbers_on_a_line.txt",
        "0 ".repeat(20_000).into_bytes(),
        "20000 numbers",
    ));
    v
}

#[test]
fn huge_claims_are_refused_without_allocating_them() {
    with_watchdog("huge claims", Duration::from_secs(120), |current| {
        let mut failures = Vec::new();
        for n in nasty_inputs() {
            let describe = || format!("{} {}", n.target, n.name);
            if let Ok(mut c) = current.lock() {
                *c = describe();
            }
            PEAK.with(|p| p.set(0));
            let start = Instant::now();
            let r = guarded(n.target, &n.bytes, &describe);
            let elapsed = start.elapsed();
            let peak = PEAK.with(Cell::get);
            // These inputs are tiny: nothing large is allocated.
            let bound = (1 << 20) + 64 * n.bytes.len();
            let ok = match (&r, n.error) {
                (Ok(Err(e)), Some(want)) => e.contains(want),
                (Ok(_), None) => true,
                _ => false,
            };
            if !ok || peak > bound || elapsed > Duration::from_secs(1) {
                failures.push(format!(
                    "{}: {r:?} (want an error containing {:?}), {elapsed:?}, largest allocation {peak} bytes",
                    describe(),
                    n.error
                ));
            }
        }
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    });
}

// ---------------------------------------------------------------------------------------------
// The regression corpus

fn corpus_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/regressions")
}

#[test]
fn regression_corpus_never_panics() {
    with_watchdog("regression corpus", Duration::from_secs(120), |current| {
        let mut failures = Vec::new();
        for target in exercise::TARGETS {
            let dir = corpus_dir().join(target);
            let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
                .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
                .map(|e| e.unwrap().path())
                .filter(|p| p.is_file())
                .collect();
            files.sort();
            assert!(
                !files.is_empty(),
                "no regression input for {target} in {}",
                dir.display()
            );
            for f in files {
                let bytes = std::fs::read(&f).unwrap();
                let describe = || format!("{target} regression {}", f.display());
                if let Ok(mut c) = current.lock() {
                    *c = describe();
                }
                if let Err(e) = guarded(target, &bytes, &describe) {
                    failures.push(format!("{}: {e:?}", describe()));
                }
            }
        }
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    });
}

/// Writes the hand-made nasty inputs into `fuzz/regressions/` (run once with `--ignored` after
/// adding one; the files are committed).
#[test]
#[ignore = "writes the corpus; run by hand"]
fn write_hand_made_corpus() {
    for n in nasty_inputs() {
        let dir = corpus_dir().join(n.target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(n.name), &n.bytes).unwrap();
    }
}

/// Writes the valid seeds of every reader into `fuzz/corpus/<target>/` (ignored by git), a
/// starting corpus for `cargo fuzz run`.
#[test]
#[ignore = "writes the fuzz seed corpus; run by hand"]
fn write_fuzz_seed_corpus() {
    let all = [
        ("mcap", mcap_seeds()),
        ("cdr_pointcloud2", cdr_seeds()),
        ("pcd", pcd_seeds()),
        ("lzf", lzf_seeds()),
        ("ply", ply_seeds()),
        ("kitti_bin", kitti_bin_seeds()),
        ("kitti_poses", kitti_poses_seeds()),
    ];
    for (target, seeds) in all {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../fuzz/corpus")
            .join(target);
        std::fs::create_dir_all(&dir).unwrap();
        for (i, s) in seeds.iter().enumerate() {
            std::fs::write(dir.join(format!("seed-{i}")), &s.bytes).unwrap();
        }
    }
}
