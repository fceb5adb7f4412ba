//! LZF, the small LZ77 variant that PCD `binary_compressed` files use.
//!
//! A stream is a sequence of chunks, each starting with a control byte `c`:
//!
//! - `c < 32`: a literal run; the next `c + 1` bytes are copied to the output.
//! - otherwise a back-reference: `len = c >> 5` (when 7, one more byte is added to it), then one
//!   byte `lo`; `len + 2` bytes are copied from `((c & 31) << 8) + lo + 1` bytes back in the
//!   output (the source may overlap the bytes being written, which repeats them).
//!
//! [`decompress`] checks every length and offset against the input and the expected output size,
//! so corrupt input gives an [`LzfError`], never a panic or an oversized allocation.

/// Why an LZF stream could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LzfError {
    /// A literal run needs more bytes than the input has left.
    #[error("LZF literal run at input byte {at} needs {needed} bytes but only {left} remain")]
    TruncatedLiteral {
        /// Offset of the control byte in the input.
        at: usize,
        /// Bytes the run announces.
        needed: usize,
        /// Bytes left after the control byte.
        left: usize,
    },
    /// A back-reference is cut off by the end of the input.
    #[error("LZF back-reference at input byte {at} is cut off by the end of the input")]
    TruncatedBackReference {
        /// Offset of the control byte in the input.
        at: usize,
    },
    /// A back-reference points before the start of the output.
    #[error(
        "LZF back-reference at input byte {at} reaches {offset} bytes back but only {written} bytes were decoded"
    )]
    BackReferenceBeforeStart {
        /// Offset of the control byte in the input.
        at: usize,
        /// How far back it points.
        offset: usize,
        /// Output bytes decoded so far.
        written: usize,
    },
    /// The output would be longer than announced.
    #[error("LZF output exceeds the expected {expected} bytes (at input byte {at})")]
    OutputOverflow {
        /// Offset of the control byte in the input.
        at: usize,
        /// The announced output size.
        expected: usize,
    },
    /// The input ended before the output reached its announced size.
    #[error("LZF output is {got} bytes, expected {expected}")]
    ShortOutput {
        /// Bytes decoded.
        got: usize,
        /// The announced output size.
        expected: usize,
    },
}

/// Longest back-reference offset (13 bits, plus one).
const MAX_OFFSET: usize = 1 << 13;
/// Longest back-reference (7 + 255, plus two).
const MAX_MATCH: usize = 7 + 255 + 2;
/// Longest literal run.
const MAX_LITERAL: usize = 32;
/// Bits of the compressor's hash table.
const HASH_BITS: u32 = 14;

/// Decodes an LZF stream whose decoded size is `expected_len` bytes.
///
/// Returns exactly `expected_len` bytes, or an error when the stream is corrupt, would decode to
/// more bytes, or ends before that many.
pub fn decompress(input: &[u8], expected_len: usize) -> Result<Vec<u8>, LzfError> {
    // A 3-byte back-reference decodes to at most 264 bytes, so the output cannot be more than
    // about 88 times the input: do not trust `expected_len` beyond that for the allocation.
    let mut out: Vec<u8> = Vec::with_capacity(expected_len.min(input.len().saturating_mul(90)));
    let mut ip = 0usize;
    while let Some(&ctrl) = input.get(ip) {
        let at = ip;
        ip += 1;
        let ctrl = usize::from(ctrl);
        if ctrl < 32 {
            let len = ctrl + 1;
            let left = input.len() - ip;
            let lit = input.get(ip..ip + len).ok_or(LzfError::TruncatedLiteral {
                at,
                needed: len,
                left,
            })?;
            if out.len() + len > expected_len {
                return Err(LzfError::OutputOverflow {
                    at,
                    expected: expected_len,
                });
            }
            out.extend_from_slice(lit);
            ip += len;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                let extra = input
                    .get(ip)
                    .ok_or(LzfError::TruncatedBackReference { at })?;
                len += usize::from(*extra);
                ip += 1;
            }
            let lo = input
                .get(ip)
                .ok_or(LzfError::TruncatedBackReference { at })?;
            ip += 1;
            let offset = ((ctrl & 0x1f) << 8) + usize::from(*lo) + 1;
            let len = len + 2;
            let written = out.len();
            if offset > written {
                return Err(LzfError::BackReferenceBeforeStart {
                    at,
                    offset,
                    written,
                });
            }
            if written + len > expected_len {
                return Err(LzfError::OutputOverflow {
                    at,
                    expected: expected_len,
                });
            }
            let start = written - offset;
            if offset >= len {
                out.extend_from_within(start..start + len);
            } else {
                // Overlapping copy: each byte may be one this copy just wrote.
                for k in start..start + len {
                    let b = out.get(k).copied().unwrap_or(0);
                    out.push(b);
                }
            }
        }
    }
    if out.len() != expected_len {
        return Err(LzfError::ShortOutput {
            got: out.len(),
            expected: expected_len,
        });
    }
    Ok(out)
}

fn hash3(a: u8, b: u8, c: u8) -> usize {
    let v = (u32::from(a) << 16) | (u32::from(b) << 8) | u32::from(c);
    (v.wrapping_mul(2_654_435_761) >> (32 - HASH_BITS)) as usize
}

fn push_literals(out: &mut Vec<u8>, mut lit: &[u8]) {
    while !lit.is_empty() {
        let n = lit.len().min(MAX_LITERAL);
        let (head, tail) = lit.split_at(n);
        out.push((n - 1) as u8);
        out.extend_from_slice(head);
        lit = tail;
    }
}

fn push_match(out: &mut Vec<u8>, offset: usize, len: usize) {
    debug_assert!((1..=MAX_OFFSET).contains(&offset) && (3..=MAX_MATCH).contains(&len));
    let off = offset - 1;
    let l = len - 2;
    let hi = (off >> 8) as u8;
    if l < 7 {
        out.push(((l as u8) << 5) | hi);
    } else {
        out.push((7 << 5) | hi);
        out.push((l - 7) as u8);
    }
    out.push((off & 0xff) as u8);
}

/// Compresses `input` as an LZF stream (greedy matching through a hash table of the last position
/// of each 3-byte sequence). Any LZF decoder, including [`decompress`], decodes it.
///
/// Incompressible input grows by one byte in 32.
pub fn compress(input: &[u8]) -> Vec<u8> {
    let n = input.len();
    let mut out = Vec::with_capacity(n + n / MAX_LITERAL + 1);
    // Position + 1 of the last occurrence of each hashed 3-byte sequence; 0 when none.
    let mut table = vec![0usize; 1 << HASH_BITS];
    let mut lit_start = 0usize;
    let mut i = 0usize;
    while i + 2 < n {
        let h = hash3(input[i], input[i + 1], input[i + 2]);
        let candidate = table[h];
        table[h] = i + 1;
        if candidate > 0 {
            let r = candidate - 1;
            let offset = i - r;
            if offset <= MAX_OFFSET && input[r..r + 3] == input[i..i + 3] {
                let max_len = MAX_MATCH.min(n - i);
                let mut len = 3;
                while len < max_len && input[r + len] == input[i + len] {
                    len += 1;
                }
                push_literals(&mut out, &input[lit_start..i]);
                push_match(&mut out, offset, len);
                // Remember positions inside the match so later data can refer to them.
                let end = i + len;
                let mut j = i + 1;
                while j < end && j + 2 < n {
                    table[hash3(input[j], input[j + 1], input[j + 2])] = j + 1;
                    j += 1;
                }
                i = end;
                lit_start = i;
                continue;
            }
        }
        i += 1;
    }
    push_literals(&mut out, &input[lit_start..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small xorshift generator, so that the tests need no dependency.
    fn random_bytes(n: usize, mut seed: u64) -> Vec<u8> {
        (0..n)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                (seed >> 24) as u8
            })
            .collect()
    }

    fn round_trip(data: &[u8]) -> Vec<u8> {
        let c = compress(data);
        let d = decompress(&c, data.len()).unwrap();
        assert_eq!(d, data);
        c
    }

    #[test]
    fn round_trips_random_data() {
        for (n, seed) in [
            (0, 1),
            (1, 2),
            (2, 3),
            (3, 4),
            (31, 5),
            (32, 6),
            (33, 7),
            (100_000, 8),
        ] {
            let data = random_bytes(n, seed);
            let c = round_trip(&data);
            assert!(c.len() <= n + n / 32 + 1, "{n}: {}", c.len());
        }
    }

    #[test]
    fn round_trips_and_shrinks_repetitive_data() {
        let zeros = vec![0u8; 100_000];
        let c = round_trip(&zeros);
        // Matches are at most 264 bytes, 3 bytes each.
        assert!(c.len() <= 3 * 100_000 / 264 + 8, "{}", c.len());

        let text: Vec<u8> = b"the quick brown fox jumps over the lazy dog. "
            .iter()
            .copied()
            .cycle()
            .take(50_000)
            .collect();
        let c = round_trip(&text);
        assert!(c.len() < 1_000, "{}", c.len());

        // Floats of a slowly varying signal, like a point cloud column.
        let floats: Vec<u8> = (0..20_000)
            .flat_map(|i| ((i / 7) as f32 * 0.25).to_le_bytes())
            .collect();
        let c = round_trip(&floats);
        assert!(c.len() < floats.len() / 2, "{}", c.len());

        // Mixed: random blocks repeated far apart (offsets near the 8 KiB limit).
        let block = random_bytes(8_000, 9);
        let mut mixed = block.clone();
        mixed.extend_from_slice(&random_bytes(150, 10));
        mixed.extend_from_slice(&block);
        round_trip(&mixed);
    }

    #[test]
    fn decodes_a_hand_written_stream() {
        // "abc" literal, then a back-reference of length 6 at offset 3 (overlapping): "abcabcabc".
        let stream = [2, b'a', b'b', b'c', (4 << 5), 2];
        assert_eq!(decompress(&stream, 9).unwrap(), b"abcabcabc");
        // A long match: length 7 + 10 + 2 = 19 of one byte.
        let stream = [0, b'z', (7 << 5), 10, 0];
        assert_eq!(decompress(&stream, 20).unwrap(), vec![b'z'; 20]);
    }

    #[test]
    fn back_reference_before_start_is_an_error() {
        let stream = [0, b'a', (1 << 5), 5];
        assert!(matches!(
            decompress(&stream, 10),
            Err(LzfError::BackReferenceBeforeStart { offset: 6, .. })
        ));
        // A back-reference as the very first chunk.
        assert!(decompress(&[(1 << 5), 0], 3).is_err());
    }

    #[test]
    fn truncated_literal_run_is_an_error() {
        let stream = [9, b'a', b'b'];
        let e = decompress(&stream, 10).unwrap_err();
        assert!(
            matches!(
                e,
                LzfError::TruncatedLiteral {
                    needed: 10,
                    left: 2,
                    ..
                }
            ),
            "{e}"
        );
        assert!(matches!(
            decompress(&[0, b'a', (7 << 5)], 20),
            Err(LzfError::TruncatedBackReference { .. })
        ));
        assert!(matches!(
            decompress(&[0, b'a', (1 << 5)], 20),
            Err(LzfError::TruncatedBackReference { .. })
        ));
    }

    #[test]
    fn output_overflow_and_short_output_are_errors() {
        let data = random_bytes(1000, 11);
        let c = compress(&data);
        assert!(matches!(
            decompress(&c, 999),
            Err(LzfError::OutputOverflow { expected: 999, .. })
        ));
        assert!(matches!(
            decompress(&c, 1001),
            Err(LzfError::ShortOutput {
                got: 1000,
                expected: 1001
            })
        ));
        let zeros = compress(&[0u8; 1000]);
        assert!(matches!(
            decompress(&zeros, 10),
            Err(LzfError::OutputOverflow { .. })
        ));
        // A huge announced size with a tiny input must not allocate it.
        assert!(matches!(
            decompress(&[0, 1], usize::MAX),
            Err(LzfError::ShortOutput { got: 1, .. })
        ));
    }

    #[test]
    fn never_panics_on_garbage() {
        for seed in 1..200u64 {
            let g = random_bytes((seed as usize * 37) % 500, seed);
            let _ = decompress(&g, 4096);
        }
    }
}
