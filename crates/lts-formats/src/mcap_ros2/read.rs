//! A bounds-checked reader of the MCAP records lts needs: schemas, channels, messages (at the top
//! level or inside chunks) and the summary (schemas, channels, statistics).
//!
//! The `mcap` crate is used to write recordings, not to read them: its readers trust lengths read
//! from the file (a record length near 2^64 overflows, an attachment shorter than its header or a
//! record running past the end of its chunk panics, a string length of 4 GiB is reserved before
//! it is checked). Here every length is checked against the bytes that actually follow before
//! anything is sliced or allocated:
//!
//! - a record's length against the bytes left in the file (or in its chunk);
//! - a string's, map's or byte array's length against the bytes left in its record;
//! - a chunk's compressed size against its record, its uncompressed size against
//!   [`MAX_CHUNK_BYTES`]; decompression grows its buffer only as bytes come out and stops one byte
//!   past the announced size, so a chunk that lies about its size is an error, never an
//!   allocation of the claimed size;
//! - chunk and summary CRCs, when not zero.
//!
//! Errors are one line naming the byte offset and what is wrong; the caller adds the file name.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Read;

use super::ahead::Ahead;

/// The MCAP magic, at the start and at the end of a file.
pub(crate) const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Largest uncompressed chunk read (a larger claim is refused before decompressing).
pub(crate) const MAX_CHUNK_BYTES: u64 = 1 << 33;

/// Record opcodes.
pub(super) mod op {
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const STATISTICS: u8 = 0x0B;
    pub const DATA_END: u8 = 0x0F;
}

/// Opcode and length of a record.
const RECORD_HEAD: usize = 1 + 8;
/// Channel id, sequence, log time and publish time of a message record.
const MESSAGE_HEAD: usize = 2 + 4 + 8 + 8;
/// Footer record: opcode, length, summary_start, summary_offset_start, summary_crc.
const FOOTER_RECORD: usize = RECORD_HEAD + 8 + 8 + 4;

/// Why an MCAP file could not be read: one line, with the byte offset.
pub(crate) type ReadError = String;

/// A little-endian cursor over one record body; every read is checked.
struct Cur<'a, 'w> {
    b: &'a [u8],
    pos: usize,
    /// What is being read, for errors ("channel record at byte 123").
    what: &'w str,
}

impl<'a, 'w> Cur<'a, 'w> {
    fn new(b: &'a [u8], what: &'w str) -> Self {
        Self { b, pos: 0, what }
    }

    fn left(&self) -> usize {
        self.b.len().saturating_sub(self.pos)
    }

    fn take(&mut self, n: u64, field: &str) -> Result<&'a [u8], ReadError> {
        let left = self.left();
        let end = usize::try_from(n)
            .ok()
            .filter(|&n| n <= left)
            .and_then(|n| self.pos.checked_add(n));
        match end.and_then(|end| self.b.get(self.pos..end).map(|s| (s, end))) {
            Some((s, end)) => {
                self.pos = end;
                Ok(s)
            }
            None => Err(format!(
                "{}: {field} needs {n} bytes but only {left} are left in the record",
                self.what
            )),
        }
    }

    fn array<const N: usize>(&mut self, field: &str) -> Result<[u8; N], ReadError> {
        let s = self.take(N as u64, field)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn u16(&mut self, field: &str) -> Result<u16, ReadError> {
        self.array(field).map(u16::from_le_bytes)
    }

    fn u32(&mut self, field: &str) -> Result<u32, ReadError> {
        self.array(field).map(u32::from_le_bytes)
    }

    fn u64(&mut self, field: &str) -> Result<u64, ReadError> {
        self.array(field).map(u64::from_le_bytes)
    }

    /// A `u32` length, then that many bytes of UTF-8.
    fn string(&mut self, field: &str) -> Result<String, ReadError> {
        let n = self.u32(field)?;
        let raw = self.take(u64::from(n), field)?;
        std::str::from_utf8(raw)
            .map(str::to_owned)
            .map_err(|_| format!("{}: {field} is not UTF-8", self.what))
    }

    /// A map of strings: a `u32` byte length, then key/value string pairs.
    fn string_map(&mut self, field: &str) -> Result<BTreeMap<String, String>, ReadError> {
        let n = self.u32(field)?;
        let body = self.take(u64::from(n), field)?;
        let mut c = Cur::new(body, self.what);
        let mut out = BTreeMap::new();
        while c.left() > 0 {
            let k = c.string(field)?;
            let v = c.string(field)?;
            if out.insert(k, v).is_some() {
                return Err(format!("{}: {field} has a key twice", self.what));
            }
        }
        Ok(out)
    }

    fn rest(&mut self) -> &'a [u8] {
        let s = self.b.get(self.pos..).unwrap_or_default();
        self.pos = self.b.len();
        s
    }
}

/// A schema record (its data is not kept).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SchemaRec {
    pub id: u16,
    pub name: String,
    pub encoding: String,
}

/// A channel record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ChannelRec {
    pub id: u16,
    pub schema_id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

/// A message record, borrowed from the file or from its decompressed chunk.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MessageRec<'r> {
    pub channel: &'r ChannelRec,
    pub log_time: u64,
    pub data: &'r [u8],
}

fn parse_schema(body: &[u8], what: &str) -> Result<SchemaRec, ReadError> {
    let mut c = Cur::new(body, what);
    let id = c.u16("schema id")?;
    let name = c.string("schema name")?;
    let encoding = c.string("schema encoding")?;
    let n = c.u32("schema data")?;
    c.take(u64::from(n), "schema data")?;
    if id == 0 {
        return Err(format!("{what}: schema id 0 is reserved"));
    }
    Ok(SchemaRec { id, name, encoding })
}

fn parse_channel(body: &[u8], what: &str) -> Result<ChannelRec, ReadError> {
    let mut c = Cur::new(body, what);
    Ok(ChannelRec {
        id: c.u16("channel id")?,
        schema_id: c.u16("schema id")?,
        topic: c.string("topic")?,
        message_encoding: c.string("message encoding")?,
        metadata: c.string_map("metadata")?,
    })
}

/// Channel id, log time and data of a message record.
fn parse_message<'b>(body: &'b [u8], what: &str) -> Result<(u16, u64, &'b [u8]), ReadError> {
    let mut c = Cur::new(body, what);
    let channel = c.u16("channel id")?;
    c.u32("sequence")?;
    let log_time = c.u64("log time")?;
    c.u64("publish time")?;
    Ok((channel, log_time, c.rest()))
}

/// Message counts per channel of a statistics record.
fn parse_statistics(body: &[u8], what: &str) -> Result<BTreeMap<u16, u64>, ReadError> {
    let mut c = Cur::new(body, what);
    c.u64("message count")?;
    c.u16("schema count")?;
    c.u32("channel count")?;
    c.u32("attachment count")?;
    c.u32("metadata count")?;
    c.u32("chunk count")?;
    c.u64("message start time")?;
    c.u64("message end time")?;
    let n = c.u32("channel message counts")?;
    let map = c.take(u64::from(n), "channel message counts")?;
    if map.len() % 10 != 0 {
        return Err(format!(
            "{what}: channel message counts of {} bytes, not a multiple of 10",
            map.len()
        ));
    }
    let mut m = Cur::new(map, what);
    let mut out = BTreeMap::new();
    while m.left() > 0 {
        let id = m.u16("channel id")?;
        let count = m.u64("message count")?;
        out.insert(id, count);
    }
    Ok(out)
}

/// Decompresses `input` as `compression`, expecting exactly `size` bytes out.
fn decompress(
    compression: &str,
    input: &[u8],
    size: u64,
    what: &str,
) -> Result<Vec<u8>, ReadError> {
    // Grow with the output: start from what the input plausibly holds, not from the claim.
    let start = size.min((input.len() as u64).saturating_mul(4).max(1 << 16));
    let mut out = Vec::with_capacity(usize::try_from(start).unwrap_or(0));
    let limit = size.saturating_add(1);
    let res = match compression {
        "zstd" => zstd::stream::read::Decoder::with_buffer(input)
            .and_then(|d| d.take(limit).read_to_end(&mut out)),
        "lz4" => lz4::Decoder::new(input).and_then(|d| d.take(limit).read_to_end(&mut out)),
        other => {
            return Err(format!(
                "{what}: unsupported chunk compression {other:?} (lts reads zstd, lz4 and none)"
            ));
        }
    };
    res.map_err(|e| format!("{what}: {compression} data does not decompress: {e}"))?;
    if out.len() as u64 != size {
        let got = if out.len() as u64 > size {
            "more".to_owned()
        } else {
            out.len().to_string()
        };
        return Err(format!(
            "{what}: chunk decompresses to {got} bytes but its header says {size}"
        ));
    }
    Ok(out)
}

/// The records (uncompressed) of the chunk record `body` at file offset `at`.
pub(super) fn chunk_records(body: &[u8], at: usize) -> Result<Cow<'_, [u8]>, ReadError> {
    let what = format!("chunk at byte {at}");
    let mut c = Cur::new(body, &what);
    c.u64("message start time")?;
    c.u64("message end time")?;
    let size = c.u64("uncompressed size")?;
    let crc = c.u32("uncompressed crc")?;
    let compression = c.string("compression")?;
    let compressed = c.u64("records length")?;
    let records = c.take(compressed, "records")?;
    if size > MAX_CHUNK_BYTES {
        return Err(format!(
            "{what}: uncompressed size {size} is more than the {MAX_CHUNK_BYTES} bytes lts reads"
        ));
    }
    let data = if compression.is_empty() {
        if size != compressed {
            return Err(format!(
                "{what}: uncompressed chunk of {compressed} bytes says its size is {size}"
            ));
        }
        Cow::Borrowed(records)
    } else {
        Cow::Owned(decompress(&compression, records, size, &what)?)
    };
    if crc != 0 {
        let got = crc32fast::hash(&data);
        if got != crc {
            return Err(format!(
                "{what}: CRC of the records is {got:#010x}, the chunk says {crc:#010x}"
            ));
        }
    }
    Ok(data)
}

/// The next record of `buf` at `pos`: (opcode, body range), checked to fit; `what` names `buf`
/// in errors (only called then).
pub(super) fn record_at(
    buf: &[u8],
    pos: usize,
    what: impl Fn() -> String,
) -> Result<(u8, usize, usize), ReadError> {
    let left = buf.len().saturating_sub(pos);
    let head = buf
        .get(pos..)
        .and_then(|b| b.first_chunk::<RECORD_HEAD>())
        .ok_or_else(|| {
            format!(
                "{} ends inside the header of the record at byte {pos} ({left} bytes left)",
                what()
            )
        })?;
    let opcode = head[0];
    let mut len = [0u8; 8];
    len.copy_from_slice(&head[1..]);
    let len = u64::from_le_bytes(len);
    let start = pos + RECORD_HEAD;
    let end = usize::try_from(len)
        .ok()
        .and_then(|l| start.checked_add(l))
        .filter(|&e| e <= buf.len())
        .ok_or_else(|| {
            format!(
                "record at byte {pos} of the {} (opcode {opcode:#04x}) claims {len} bytes but \
                 only {} follow",
                what(),
                left - RECORD_HEAD
            )
        })?;
    Ok((opcode, start, end))
}

/// Schemas and channels seen so far, checked for consistency as the mcap specification asks.
#[derive(Debug, Default)]
pub(crate) struct Registry {
    pub schemas: BTreeMap<u16, SchemaRec>,
    pub channels: BTreeMap<u16, ChannelRec>,
}

impl Registry {
    fn add_schema(&mut self, s: SchemaRec, what: &str) -> Result<(), ReadError> {
        match self.schemas.get(&s.id) {
            Some(old) if *old != s => Err(format!(
                "{what}: schema {} redefined ({:?}, was {:?})",
                s.id, s.name, old.name
            )),
            Some(_) => Ok(()),
            None => {
                self.schemas.insert(s.id, s);
                Ok(())
            }
        }
    }

    fn add_channel(&mut self, c: ChannelRec, what: &str) -> Result<(), ReadError> {
        if c.schema_id != 0 && !self.schemas.contains_key(&c.schema_id) {
            return Err(format!(
                "{what}: channel {} ({}) refers to schema {}, which has no schema record before it",
                c.id, c.topic, c.schema_id
            ));
        }
        match self.channels.get(&c.id) {
            Some(old) if *old != c => Err(format!(
                "{what}: channel {} redefined ({}, was {})",
                c.id, c.topic, old.topic
            )),
            Some(_) => Ok(()),
            None => {
                self.channels.insert(c.id, c);
                Ok(())
            }
        }
    }

    /// The schema name of a channel; empty when it has none.
    pub fn schema_name(&self, c: &ChannelRec) -> &str {
        self.schemas
            .get(&c.schema_id)
            .map_or("", |s| s.name.as_str())
    }
}

/// Where the current record comes from.
#[derive(Debug, Clone, Copy)]
enum Src {
    File,
    Chunk,
}

/// A record found by [`DataReader::next_raw`]: its opcode, where its body lies, and what to call
/// it in errors.
struct RawRecord {
    opcode: u8,
    src: Src,
    start: usize,
    end: usize,
    /// Offset of the record in its buffer, and the file offset of its chunk.
    at: usize,
    chunk_at: Option<usize>,
}

impl RawRecord {
    /// What to call the record in errors ("channel record at byte 30").
    fn desc(&self) -> String {
        let kind = match self.opcode {
            op::SCHEMA => "schema ",
            op::CHANNEL => "channel ",
            op::MESSAGE => "message ",
            _ => "",
        };
        match self.chunk_at {
            Some(c) => format!("{kind}record at byte {} of the chunk at byte {c}", self.at),
            None => format!("{kind}record at byte {}", self.at),
        }
    }
}

/// A message found by [`DataReader::advance`], not yet borrowed.
struct Pending {
    src: Src,
    start: usize,
    end: usize,
    channel_id: u16,
    log_time: u64,
}

/// The data section of a file, record by record, chunks decompressed one at a time.
pub(crate) struct DataReader<'a> {
    file: &'a [u8],
    /// Next top-level record.
    pos: usize,
    /// The chunk being read, its next record, and its file offset.
    chunk: Option<(Cow<'a, [u8]>, usize, usize)>,
    done: bool,
    registry: Registry,
    /// The next chunks, decompressed on a thread of their own.
    ahead: Ahead,
}

impl<'a> DataReader<'a> {
    /// A reader of `file`, which must start with the magic.
    pub fn new(file: &'a [u8]) -> Result<Self, ReadError> {
        if !file.starts_with(MAGIC) {
            return Err("file does not start with the MCAP magic".to_owned());
        }
        Ok(Self {
            file,
            pos: MAGIC.len(),
            chunk: None,
            done: false,
            registry: Registry::default(),
            ahead: Ahead::default(),
        })
    }

    /// Schemas and channels read so far.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// The next raw record; `None` at the end of the data section.
    fn next_raw(&mut self) -> Result<Option<RawRecord>, ReadError> {
        loop {
            if let Some((data, pos, at)) = &mut self.chunk {
                if *pos >= data.len() {
                    self.chunk = None;
                    continue;
                }
                let chunk_at = *at;
                let (opcode, start, end) =
                    record_at(data, *pos, || format!("chunk at byte {chunk_at}"))?;
                let record_at = *pos;
                *pos = end;
                return Ok(Some(RawRecord {
                    opcode,
                    src: Src::Chunk,
                    start,
                    end,
                    at: record_at,
                    chunk_at: Some(chunk_at),
                }));
            }
            if self.pos >= self.file.len() {
                return Err(format!(
                    "the file ends at byte {} without a data end or footer record (truncated)",
                    self.file.len()
                ));
            }
            let at = self.pos;
            let (opcode, start, end) = record_at(self.file, at, || "file".to_owned())?;
            self.pos = end;
            match opcode {
                op::DATA_END | op::FOOTER => return Ok(None),
                op::CHUNK => {
                    // The chunks after this one go to the decompressing thread first.
                    self.ahead.fill(self.file, at);
                    let records = match self.ahead.take(at) {
                        Some(records) => records?,
                        None => chunk_records(self.file.get(start..end).unwrap_or_default(), at)?,
                    };
                    self.chunk = Some((records, 0, at));
                }
                _ => {
                    return Ok(Some(RawRecord {
                        opcode,
                        src: Src::File,
                        start,
                        end,
                        at,
                        chunk_at: None,
                    }));
                }
            }
        }
    }

    /// The next message, after registering the schemas and channels before it; `None` at the end
    /// of the data section. After an error the reader ends.
    pub fn next_message(&mut self) -> Option<Result<MessageRec<'_>, ReadError>> {
        if self.done {
            return None;
        }
        let Pending {
            src,
            start,
            end,
            channel_id,
            log_time,
        } = match self.advance() {
            Ok(Some(m)) => m,
            Ok(None) => {
                self.done = true;
                return None;
            }
            Err(e) => {
                self.done = true;
                return Some(Err(e));
            }
        };
        let this: &Self = self;
        let buf: &[u8] = match (src, &this.chunk) {
            (Src::Chunk, Some((data, _, _))) => data,
            _ => this.file,
        };
        let data = buf
            .get(start..end)
            .and_then(|b| b.get(MESSAGE_HEAD..))
            .unwrap_or_default();
        Some(
            this.registry
                .channels
                .get(&channel_id)
                .map(|channel| MessageRec {
                    channel,
                    log_time,
                    data,
                })
                .ok_or_else(|| format!("message on unknown channel {channel_id}")),
        )
    }

    /// Reads records up to the next message.
    fn advance(&mut self) -> Result<Option<Pending>, ReadError> {
        loop {
            let Some(raw) = self.next_raw()? else {
                return Ok(None);
            };
            let buf: &[u8] = match (raw.src, &self.chunk) {
                (Src::Chunk, Some((data, _, _))) => data,
                _ => self.file,
            };
            let body = buf.get(raw.start..raw.end).unwrap_or_default();
            match raw.opcode {
                op::SCHEMA => {
                    let desc = raw.desc();
                    let s = parse_schema(body, &desc)?;
                    self.registry.add_schema(s, &desc)?;
                }
                op::CHANNEL => {
                    let desc = raw.desc();
                    let c = parse_channel(body, &desc)?;
                    self.registry.add_channel(c, &desc)?;
                }
                op::MESSAGE => {
                    // The common case, without formatting a description.
                    let (channel_id, log_time) = match body.first_chunk::<MESSAGE_HEAD>() {
                        Some(h) => {
                            let mut t = [0u8; 8];
                            t.copy_from_slice(&h[6..14]);
                            (u16::from_le_bytes([h[0], h[1]]), u64::from_le_bytes(t))
                        }
                        None => {
                            let (c, t, _) = parse_message(body, &raw.desc())?;
                            (c, t)
                        }
                    };
                    if !self.registry.channels.contains_key(&channel_id) {
                        return Err(format!(
                            "{}: message on channel {channel_id}, which has no channel record \
                             before it",
                            raw.desc()
                        ));
                    }
                    return Ok(Some(Pending {
                        src: raw.src,
                        start: raw.start,
                        end: raw.end,
                        channel_id,
                        log_time,
                    }));
                }
                _ => {}
            }
        }
    }
}

/// What the summary section holds.
#[derive(Debug, Default)]
pub(crate) struct Summary {
    pub registry: Registry,
    /// Messages per channel, when the summary has a statistics record.
    pub message_counts: Option<BTreeMap<u16, u64>>,
}

/// Reads the summary section through the footer; `Ok(None)` when the file has none.
pub(crate) fn read_summary(file: &[u8]) -> Result<Option<Summary>, ReadError> {
    let len = file.len();
    if len < MAGIC.len() * 2 + FOOTER_RECORD || !file.ends_with(MAGIC) {
        return Err("the file does not end with a footer and the MCAP magic".to_owned());
    }
    let footer_start = len - MAGIC.len() - FOOTER_RECORD;
    let footer = file
        .get(footer_start..footer_start + FOOTER_RECORD)
        .unwrap_or_default();
    let word = |at: usize| -> u64 {
        let mut a = [0u8; 8];
        if let Some(s) = footer.get(at..at + 8) {
            a.copy_from_slice(s);
        }
        u64::from_le_bytes(a)
    };
    if footer.first() != Some(&op::FOOTER) {
        return Err(format!("no footer record at byte {footer_start}"));
    }
    let summary_start = word(9);
    let mut crc = [0u8; 4];
    if let Some(s) = footer.get(25..29) {
        crc.copy_from_slice(s);
    }
    let crc = u32::from_le_bytes(crc);
    if summary_start == 0 {
        return Ok(None);
    }
    let start = usize::try_from(summary_start)
        .ok()
        .filter(|&s| s >= MAGIC.len() && s <= footer_start)
        .ok_or_else(|| {
            format!("footer puts the summary at byte {summary_start}, outside the file")
        })?;
    let section = file.get(start..footer_start).unwrap_or_default();
    if crc != 0 {
        let mut h = crc32fast::Hasher::new();
        h.update(section);
        h.update(footer.get(..25).unwrap_or_default());
        let got = h.finalize();
        if got != crc {
            return Err(format!(
                "summary CRC is {got:#010x}, the footer says {crc:#010x}"
            ));
        }
    }
    let mut out = Summary::default();
    let mut pos = 0;
    while pos < section.len() {
        let (opcode, s, e) = record_at(section, pos, || "summary section".to_owned())?;
        let kind = match opcode {
            op::SCHEMA => "schema",
            op::CHANNEL => "channel",
            _ => "statistics",
        };
        let desc = format!("summary {kind} record at byte {}", start + pos);
        let body = section.get(s..e).unwrap_or_default();
        match opcode {
            op::SCHEMA => out.registry.add_schema(parse_schema(body, &desc)?, &desc)?,
            op::CHANNEL => out
                .registry
                .add_channel(parse_channel(body, &desc)?, &desc)?,
            op::STATISTICS => out.message_counts = Some(parse_statistics(body, &desc)?),
            _ => {}
        }
        pos = e;
    }
    Ok(Some(out))
}
