//! Point Cloud Library `.pcd` files: `DATA ascii`, `binary` and `binary_compressed`.
//!
//! The header is text, one keyword a line (`VERSION`, `FIELDS`, `SIZE`, `TYPE`, `COUNT`, `WIDTH`,
//! `HEIGHT`, `VIEWPOINT`, `POINTS`, `DATA`), `#` starting a comment. After `DATA`:
//!
//! - `ascii`: one point a line, the values of every field (each `COUNT` times) separated by spaces;
//! - `binary`: the points one after the other (row-major), little-endian;
//! - `binary_compressed`: a `u32` compressed size, a `u32` uncompressed size, then the
//!   [`lzf`]-compressed data laid out field by field (all x, then all y...).
//!
//! The reader keeps x, y, z as coordinates and every other field as a [`ScalarField`] of its kind
//! (the first element when `COUNT` > 1; `_` padding fields are skipped), and drops points whose
//! coordinates are not finite (organised clouds mark missing returns with NaN).

use std::io::Write;
use std::path::Path;

use lts_core::pose::pose_from_parts;
use lts_core::{PointSet, Pose, ScalarField, ScalarKind};

use crate::{FormatError, Result, lzf};

/// How `DATA` is encoded in a PCD file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PcdEncoding {
    /// Text, one point a line.
    Ascii,
    /// Little-endian records, one point after the other.
    Binary,
    /// Field-by-field columns, LZF-compressed.
    BinaryCompressed,
}

/// A PCD file as read: its points, and the header's viewpoint and organisation.
#[derive(Debug, Clone, PartialEq)]
pub struct Pcd {
    /// Points with finite coordinates, in file order, with every non-padding field as a scalar.
    pub points: PointSet,
    /// The header's `VIEWPOINT` (sensor pose in the cloud's frame; identity when absent).
    pub viewpoint: Pose,
    /// The header's `WIDTH` (points per row of an organised cloud; the point count otherwise).
    pub width: u32,
    /// The header's `HEIGHT` (rows of an organised cloud; 1 otherwise).
    pub height: u32,
}

/// Coordinates are written as float32 unless one of them is farther than this from zero.
const F32_LIMIT: f64 = 10_000.0;

#[derive(Debug, Clone)]
struct Field {
    name: String,
    kind: ScalarKind,
    count: usize,
}

impl Field {
    fn bytes(&self) -> usize {
        self.kind.size() * self.count
    }
}

#[derive(Debug, Clone)]
struct Header {
    fields: Vec<Field>,
    width: u32,
    height: u32,
    points: u64,
    viewpoint: Pose,
    encoding: PcdEncoding,
    /// Byte offset of the data.
    data_offset: usize,
    /// Number of header lines (for ascii line numbers).
    lines: usize,
}

/// Reads a PCD file.
pub fn read_pcd(path: &Path) -> Result<Pcd> {
    let bytes = crate::read_file(path)?;
    parse_pcd(&bytes, path)
}

/// The points of a binary PCD file a chunk at a time, read from a memory map of the file: what a
/// map of tens of millions of points is read with, in memory that follows the chunk rather than
/// the file. The header and the data's size are checked as [`read_pcd`] checks them (with the
/// same errors) before the first chunk; the chunks hold, in order, exactly the points of
/// [`read_pcd`].
#[derive(Debug)]
pub struct PcdChunks {
    file: crate::MappedFile,
    header: Header,
    rows: crate::ChunkRows,
}

/// [`PcdChunks`] of `path`, `rows` points a chunk; `None` where the file is not read in chunks
/// (`ascii` and `binary_compressed` data): read it with [`read_pcd`].
pub fn pcd_chunks(path: &Path, rows: usize) -> Result<Option<PcdChunks>> {
    let file = crate::MappedFile::open(path, "PCD")?;
    let header = parse_header(&file.map, path)?;
    if header.encoding != PcdEncoding::Binary {
        return Ok(None);
    }
    let data = file.map.get(header.data_offset..).unwrap_or_default();
    check_data_size(&header, data.len() as u64, path, "")?;
    usize::try_from(header.points)
        .map_err(|_| FormatError::invalid(path, "PCD POINTS too large for this machine"))?;
    Ok(Some(PcdChunks {
        file,
        rows: crate::ChunkRows::new(header.points, rows),
        header,
    }))
}

impl PcdChunks {
    /// The header's `VIEWPOINT` (identity when absent), as [`Pcd::viewpoint`].
    pub fn viewpoint(&self) -> Pose {
        self.header.viewpoint
    }
}

impl Iterator for PcdChunks {
    type Item = Result<PointSet>;

    fn next(&mut self) -> Option<Result<PointSet>> {
        let (first, rows) = self.rows.take()?;
        let data = self.file.map.get(self.header.data_offset..);
        // Both fit a usize: POINTS does (checked when the chunks were made).
        let range = (first as usize, rows as usize);
        let (header, path) = (&self.header, &self.file.path);
        Some(decode_points(
            data.unwrap_or_default(),
            header,
            false,
            range,
            path,
        ))
    }
}

/// Parses the bytes of a PCD file; `path` only names the file in errors.
pub fn parse_pcd(bytes: &[u8], path: &Path) -> Result<Pcd> {
    if bytes.is_empty() {
        return Err(FormatError::invalid(path, "empty file, not a PCD"));
    }
    let header = parse_header(bytes, path)?;
    let data = bytes.get(header.data_offset..).unwrap_or_default();
    let points = match header.encoding {
        PcdEncoding::Ascii => decode_ascii(data, &header, path)?,
        PcdEncoding::Binary => {
            check_data_size(&header, data.len() as u64, path, "")?;
            decode_binary(data, &header, false, path)?
        }
        PcdEncoding::BinaryCompressed => {
            let raw = decompress_data(data, &header, path)?;
            decode_binary(&raw, &header, true, path)?
        }
    };
    Ok(Pcd {
        points,
        viewpoint: header.viewpoint,
        width: header.width,
        height: header.height,
    })
}

fn kind_of(ty: &str, size: usize) -> Option<ScalarKind> {
    Some(match (ty, size) {
        ("F", 4) => ScalarKind::F32,
        ("F", 8) => ScalarKind::F64,
        ("I", 1) => ScalarKind::I8,
        ("I", 2) => ScalarKind::I16,
        ("I", 4) => ScalarKind::I32,
        ("U", 1) => ScalarKind::U8,
        ("U", 2) => ScalarKind::U16,
        ("U", 4) => ScalarKind::U32,
        _ => return None,
    })
}

fn type_letter(kind: ScalarKind) -> char {
    match kind {
        ScalarKind::F32 | ScalarKind::F64 => 'F',
        ScalarKind::I8 | ScalarKind::I16 | ScalarKind::I32 => 'I',
        ScalarKind::U8 | ScalarKind::U16 | ScalarKind::U32 => 'U',
    }
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Header> {
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<String>> = None;
    let mut types: Option<Vec<String>> = None;
    let mut counts: Option<Vec<String>> = None;
    let mut width: Option<u32> = None;
    let mut height: Option<u32> = None;
    let mut points: Option<u64> = None;
    let mut viewpoint = Pose::identity();
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let (encoding, data_offset) = loop {
        if pos >= bytes.len() {
            return Err(FormatError::invalid(
                path,
                "PCD header has no DATA line (file ends in the header)",
            ));
        }
        let rest = bytes.get(pos..).unwrap_or_default();
        let (raw, next) = match rest.iter().position(|&b| b == b'\n') {
            Some(i) => (rest.get(..i).unwrap_or_default(), pos + i + 1),
            None => (rest, bytes.len()),
        };
        pos = next;
        line_no += 1;
        let line = std::str::from_utf8(raw).map_err(|_| {
            FormatError::invalid(
                path,
                format!("PCD header line {line_no} is not text (not a PCD file?)"),
            )
        })?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut tokens = line.split_ascii_whitespace();
        let key = tokens.next().unwrap_or_default().to_ascii_uppercase();
        let values: Vec<String> = tokens.map(str::to_owned).collect();
        let one = |what: &str| -> Result<&str> {
            match values.as_slice() {
                [v] => Ok(v.as_str()),
                _ => Err(FormatError::invalid(
                    path,
                    format!(
                        "PCD header line {line_no}: {what} needs one value, found {}",
                        values.len()
                    ),
                )),
            }
        };
        let int = |what: &str| -> Result<u64> {
            let v = one(what)?;
            v.parse::<u64>().map_err(|_| {
                FormatError::invalid(
                    path,
                    format!(
                        "PCD header line {line_no}: {what} {v:?} is not a non-negative integer"
                    ),
                )
            })
        };
        let u32_of = |what: &str| -> Result<u32> {
            let v = int(what)?;
            u32::try_from(v).map_err(|_| {
                FormatError::invalid(
                    path,
                    format!("PCD header line {line_no}: {what} {v} is too large"),
                )
            })
        };
        match key.as_str() {
            "VERSION" => {
                let v = one("VERSION")?;
                if !matches!(v, "0.7" | ".7" | "0.6" | ".6" | "0.5" | ".5") {
                    tracing::warn!(
                        "{}: unknown PCD VERSION {v}, reading as 0.7",
                        path.display()
                    );
                }
            }
            "FIELDS" | "COLUMNS" => names = Some(values),
            "SIZE" => sizes = Some(values),
            "TYPE" => types = Some(values),
            "COUNT" => counts = Some(values),
            "WIDTH" => width = Some(u32_of("WIDTH")?),
            "HEIGHT" => height = Some(u32_of("HEIGHT")?),
            "POINTS" => points = Some(int("POINTS")?),
            "VIEWPOINT" => {
                let nums: Vec<f64> = values.iter().filter_map(|v| v.parse().ok()).collect();
                let vp = match nums.as_slice() {
                    [tx, ty, tz, qw, qx, qy, qz] if values.len() == 7 => {
                        pose_from_parts([*tx, *ty, *tz], [*qx, *qy, *qz, *qw])
                    }
                    _ => None,
                };
                viewpoint = vp.ok_or_else(|| {
                    FormatError::invalid(
                        path,
                        format!(
                            "PCD header line {line_no}: VIEWPOINT needs 7 numbers tx ty tz qw qx qy qz \
                             with a non-zero quaternion, found {:?}",
                            values.join(" ")
                        ),
                    )
                })?;
            }
            "DATA" => {
                let enc = match one("DATA")?.to_ascii_lowercase().as_str() {
                    "ascii" => PcdEncoding::Ascii,
                    "binary" => PcdEncoding::Binary,
                    "binary_compressed" => PcdEncoding::BinaryCompressed,
                    other => {
                        return Err(FormatError::unsupported(
                            path,
                            format!(
                                "PCD DATA {other:?} (expected ascii, binary or binary_compressed)"
                            ),
                        ));
                    }
                };
                break (enc, pos);
            }
            other => {
                let message = if line_no == 1 {
                    format!("not a PCD file: first line starts with {other:?}")
                } else {
                    format!("PCD header line {line_no}: unknown keyword {other:?}")
                };
                return Err(FormatError::invalid(path, message));
            }
        }
    };

    let names = names.ok_or_else(|| FormatError::invalid(path, "PCD header has no FIELDS line"))?;
    if names.is_empty() {
        return Err(FormatError::invalid(path, "PCD FIELDS line is empty"));
    }
    let n_fields = names.len();
    let check_len = |what: &str, v: &Option<Vec<String>>| -> Result<()> {
        match v {
            Some(v) if v.len() != n_fields => Err(FormatError::invalid(
                path,
                format!(
                    "PCD {what} has {} entries but FIELDS has {n_fields}",
                    v.len()
                ),
            )),
            _ => Ok(()),
        }
    };
    check_len("SIZE", &sizes)?;
    check_len("TYPE", &types)?;
    check_len("COUNT", &counts)?;
    let mut fields = Vec::with_capacity(n_fields);
    for (i, name) in names.iter().enumerate() {
        let size_s = sizes
            .as_ref()
            .and_then(|v| v.get(i))
            .map_or("4", String::as_str);
        let ty = types
            .as_ref()
            .and_then(|v| v.get(i))
            .map_or("F", String::as_str);
        let count_s = counts
            .as_ref()
            .and_then(|v| v.get(i))
            .map_or("1", String::as_str);
        let size: usize = size_s.parse().map_err(|_| {
            FormatError::invalid(
                path,
                format!("PCD SIZE {size_s:?} of field {name:?} is not a number"),
            )
        })?;
        let count: usize = count_s
            .parse()
            .ok()
            .filter(|c| (1..=1 << 20).contains(c))
            .ok_or_else(|| {
                FormatError::invalid(
                    path,
                    format!(
                        "PCD COUNT {count_s:?} of field {name:?} is not a number from 1 to 2^20"
                    ),
                )
            })?;
        let kind = kind_of(&ty.to_ascii_uppercase(), size).ok_or_else(|| {
            if matches!(ty, "I" | "U" | "i" | "u") && size == 8 {
                FormatError::unsupported(
                    path,
                    format!("field {name:?} is a 64-bit integer (TYPE {ty} SIZE 8)"),
                )
            } else {
                FormatError::invalid(
                    path,
                    format!("field {name:?} has TYPE {ty} SIZE {size}, which PCD does not define"),
                )
            }
        })?;
        fields.push(Field {
            name: name.clone(),
            kind,
            count,
        });
    }
    for axis in ["x", "y", "z"] {
        if !fields.iter().any(|f| f.name == axis) {
            return Err(FormatError::invalid(
                path,
                format!("PCD has no {axis} field (FIELDS {})", names.join(" ")),
            ));
        }
    }
    let (width, height, points) = match (width, height, points) {
        (Some(w), h, p) => {
            let h = h.unwrap_or(1);
            let wh = u64::from(w) * u64::from(h);
            let p = p.unwrap_or(wh);
            if p != wh {
                return Err(FormatError::invalid(
                    path,
                    format!("PCD POINTS {p} is not WIDTH * HEIGHT = {w} * {h} = {wh}"),
                ));
            }
            (w, h, p)
        }
        (None, h, Some(p)) => {
            let w = u32::try_from(p).map_err(|_| {
                FormatError::invalid(path, format!("PCD POINTS {p} is too large without WIDTH"))
            })?;
            if h.is_some_and(|h| h != 1) {
                return Err(FormatError::invalid(
                    path,
                    "PCD header has HEIGHT but no WIDTH",
                ));
            }
            (w, 1, p)
        }
        (None, _, None) => {
            return Err(FormatError::invalid(
                path,
                "PCD header has neither WIDTH nor POINTS",
            ));
        }
    };
    Ok(Header {
        fields,
        width,
        height,
        points,
        viewpoint,
        encoding,
        data_offset,
        lines: line_no,
    })
}

fn point_size(header: &Header) -> u64 {
    header.fields.iter().map(|f| f.bytes() as u64).sum()
}

/// Checks that `available` bytes hold the header's points; `what` qualifies the data.
fn check_data_size(header: &Header, available: u64, path: &Path, what: &str) -> Result<()> {
    let size = point_size(header);
    let needed = header.points.checked_mul(size);
    match needed {
        Some(needed) if needed <= available => {
            if needed < available && what.is_empty() {
                tracing::debug!(
                    "{}: {} bytes after the PCD data ignored",
                    path.display(),
                    available - needed
                );
            }
            Ok(())
        }
        _ => Err(FormatError::invalid(
            path,
            format!(
                "PCD header says {} points of {size} bytes ({} bytes) but the file holds only \
                 {available} bytes of {what}data",
                header.points,
                needed.map_or_else(|| "more than 2^64".to_owned(), |n| n.to_string()),
            ),
        )),
    }
}

fn decompress_data(data: &[u8], header: &Header, path: &Path) -> Result<Vec<u8>> {
    let word = |i: usize| -> Option<u32> {
        let b: [u8; 4] = data.get(i..i + 4)?.try_into().ok()?;
        Some(u32::from_le_bytes(b))
    };
    let (Some(compressed), Some(uncompressed)) = (word(0), word(4)) else {
        return Err(FormatError::invalid(
            path,
            format!(
                "PCD binary_compressed data is {} bytes, too short for its two size words",
                data.len()
            ),
        ));
    };
    let body = data.get(8..).unwrap_or_default();
    let stream = body.get(..compressed as usize).ok_or_else(|| {
        FormatError::invalid(
            path,
            format!(
                "PCD binary_compressed block says {compressed} compressed bytes but the file holds \
                 only {} after the size words",
                body.len()
            ),
        )
    })?;
    check_data_size(header, u64::from(uncompressed), path, "uncompressed ")?;
    let expected = point_size(header) * header.points;
    if expected != u64::from(uncompressed) {
        return Err(FormatError::invalid(
            path,
            format!(
                "PCD binary_compressed block says {uncompressed} uncompressed bytes but the header's \
                 {} points of {} bytes make {expected}",
                header.points,
                point_size(header)
            ),
        ));
    }
    lzf::decompress(stream, uncompressed as usize)
        .map_err(|e| FormatError::invalid(path, format!("PCD binary_compressed data: {e}")))
}

/// Decodes one value of `kind` from the start of `b`; `None` when `b` is too short.
pub(crate) fn decode_value(kind: ScalarKind, b: &[u8], big_endian: bool) -> Option<f64> {
    macro_rules! get {
        ($t:ty) => {{
            let a: [u8; std::mem::size_of::<$t>()] =
                b.get(..std::mem::size_of::<$t>())?.try_into().ok()?;
            if big_endian {
                <$t>::from_be_bytes(a)
            } else {
                <$t>::from_le_bytes(a)
            }
        }};
    }
    Some(match kind {
        ScalarKind::I8 => f64::from(get!(i8)),
        ScalarKind::U8 => f64::from(get!(u8)),
        ScalarKind::I16 => f64::from(get!(i16)),
        ScalarKind::U16 => f64::from(get!(u16)),
        ScalarKind::I32 => f64::from(get!(i32)),
        ScalarKind::U32 => f64::from(get!(u32)),
        ScalarKind::F32 => f64::from(get!(f32)),
        ScalarKind::F64 => get!(f64),
    })
}

/// Appends `v` stored as `kind` (integers rounded and saturated) to `out`.
pub(crate) fn encode_value(out: &mut Vec<u8>, kind: ScalarKind, v: f64, big_endian: bool) {
    macro_rules! put {
        ($x:expr) => {{
            let x = $x;
            if big_endian {
                out.extend_from_slice(&x.to_be_bytes())
            } else {
                out.extend_from_slice(&x.to_le_bytes())
            }
        }};
    }
    match kind {
        ScalarKind::I8 => put!(v.round() as i8),
        ScalarKind::U8 => put!(v.round() as u8),
        ScalarKind::I16 => put!(v.round() as i16),
        ScalarKind::U16 => put!(v.round() as u16),
        ScalarKind::I32 => put!(v.round() as i32),
        ScalarKind::U32 => put!(v.round() as u32),
        ScalarKind::F32 => put!(v as f32),
        ScalarKind::F64 => put!(v),
    }
}

/// Parses a text value of a field stored as `kind`: float32 fields are rounded to float32, so that
/// text and binary files of the same points read the same.
pub(crate) fn parse_value(kind: ScalarKind, t: &str) -> Option<f64> {
    match kind {
        ScalarKind::F32 => t.parse::<f32>().ok().map(f64::from),
        _ => t.parse::<f64>().ok(),
    }
}

/// Appends `v` stored as `kind` as text that parses back to the same stored value.
pub(crate) fn format_value(out: &mut String, kind: ScalarKind, v: f64) {
    use std::fmt::Write as _;
    let _ = match kind {
        ScalarKind::I8 => write!(out, "{}", v.round() as i8),
        ScalarKind::U8 => write!(out, "{}", v.round() as u8),
        ScalarKind::I16 => write!(out, "{}", v.round() as i16),
        ScalarKind::U16 => write!(out, "{}", v.round() as u16),
        ScalarKind::I32 => write!(out, "{}", v.round() as i32),
        ScalarKind::U32 => write!(out, "{}", v.round() as u32),
        ScalarKind::F32 => write!(out, "{}", v as f32),
        ScalarKind::F64 => write!(out, "{v}"),
    };
}

/// The value `v` becomes once stored as `kind` (what a reader gets back).
#[cfg(test)]
pub(crate) fn stored(kind: ScalarKind, v: f64) -> f64 {
    let mut b = Vec::new();
    encode_value(&mut b, kind, v, false);
    decode_value(kind, &b, false).unwrap_or(f64::NAN)
}

/// The kind coordinates are written in: float32 unless a finite one is beyond ±10 km.
pub(crate) fn default_xyz_kind(points: &PointSet) -> ScalarKind {
    let far = points
        .xyz
        .iter()
        .flatten()
        .any(|v| v.is_finite() && v.abs() > F32_LIMIT);
    if far {
        ScalarKind::F64
    } else {
        ScalarKind::F32
    }
}

/// Checks that a point set can be written: fields as long as the points, names that are single
/// words and not x, y or z, no name twice.
pub(crate) fn check_writable(points: &PointSet, path: &Path) -> Result<()> {
    for (i, f) in points.scalars.iter().enumerate() {
        if f.values.len() != points.len() {
            return Err(FormatError::invalid(
                path,
                format!(
                    "cannot write field {:?}: {} values for {} points",
                    f.name,
                    f.values.len(),
                    points.len()
                ),
            ));
        }
        let bad_name = f.name.is_empty()
            || !f.name.chars().all(|c| c.is_ascii_graphic())
            || matches!(f.name.as_str(), "x" | "y" | "z");
        if bad_name {
            return Err(FormatError::invalid(
                path,
                format!(
                    "cannot write field {:?}: names must be printable ASCII words other than x, y, z",
                    f.name
                ),
            ));
        }
        if points.scalars.iter().take(i).any(|g| g.name == f.name) {
            return Err(FormatError::invalid(
                path,
                format!("cannot write field {:?} twice", f.name),
            ));
        }
    }
    Ok(())
}

/// Indices of the x, y, z fields and of the fields kept as scalars.
fn field_roles(fields: &[Field]) -> ([usize; 3], Vec<usize>) {
    let find = |n: &str| fields.iter().position(|f| f.name == n).unwrap_or(0);
    let xyz = [find("x"), find("y"), find("z")];
    let mut scalars = Vec::new();
    for (i, f) in fields.iter().enumerate() {
        let dup = fields.iter().take(i).any(|g| g.name == f.name);
        if !dup && !matches!(f.name.as_str(), "x" | "y" | "z" | "_") {
            scalars.push(i);
        }
    }
    (xyz, scalars)
}

fn build(
    fields: &[Field],
    scalar_idx: &[usize],
    xyz: Vec<[f64; 3]>,
    cols: Vec<Vec<f64>>,
) -> PointSet {
    let scalars = scalar_idx
        .iter()
        .zip(cols)
        .filter_map(|(&i, values)| {
            fields.get(i).map(|f| ScalarField {
                name: f.name.clone(),
                kind: f.kind,
                values,
            })
        })
        .collect();
    PointSet { xyz, scalars }
}

/// Decodes binary data, row-major or (`columns`) field by field; sizes were checked.
fn decode_binary(data: &[u8], header: &Header, columns: bool, path: &Path) -> Result<PointSet> {
    let n = usize::try_from(header.points)
        .map_err(|_| FormatError::invalid(path, "PCD POINTS too large for this machine"))?;
    decode_points(data, header, columns, (0, n), path)
}

/// Points `first..first + rows` of binary data (point after point, or field after field with
/// `columns`, as `binary_compressed` holds them once decompressed).
fn decode_points(
    data: &[u8],
    header: &Header,
    columns: bool,
    (first, rows): (usize, usize),
    path: &Path,
) -> Result<PointSet> {
    let n = usize::try_from(header.points)
        .map_err(|_| FormatError::invalid(path, "PCD POINTS too large for this machine"))?;
    let fields = &header.fields;
    let psize = point_size(header) as usize;
    let mut offsets = Vec::with_capacity(fields.len());
    let mut acc = 0usize;
    for f in fields {
        offsets.push(acc);
        acc += f.bytes();
    }
    let locate = |fi: usize, p: usize| -> Option<(ScalarKind, &[u8])> {
        let f = fields.get(fi)?;
        let off = *offsets.get(fi)?;
        let start = if columns {
            n.checked_mul(off)?.checked_add(p.checked_mul(f.bytes())?)?
        } else {
            p.checked_mul(psize)?.checked_add(off)?
        };
        Some((f.kind, data.get(start..start.checked_add(f.kind.size())?)?))
    };
    let value = |fi: usize, p: usize| -> Result<f64> {
        locate(fi, p)
            .and_then(|(k, b)| decode_value(k, b, false))
            .ok_or_else(|| FormatError::invalid(path, format!("PCD data too short at point {p}")))
    };
    let (xyz_idx, scalar_idx) = field_roles(fields);
    let mut xyz = Vec::with_capacity(rows);
    let mut cols: Vec<Vec<f64>> = scalar_idx
        .iter()
        .map(|_| Vec::with_capacity(rows))
        .collect();
    for p in first..first + rows {
        let q = [
            value(xyz_idx[0], p)?,
            value(xyz_idx[1], p)?,
            value(xyz_idx[2], p)?,
        ];
        if !q.iter().all(|v| v.is_finite()) {
            continue;
        }
        xyz.push(q);
        for (col, &fi) in cols.iter_mut().zip(&scalar_idx) {
            col.push(value(fi, p)?);
        }
    }
    Ok(build(fields, &scalar_idx, xyz, cols))
}

fn decode_ascii(data: &[u8], header: &Header, path: &Path) -> Result<PointSet> {
    let fields = &header.fields;
    let n = header.points;
    let mut first_token = Vec::with_capacity(fields.len());
    let mut tokens_per_point = 0usize;
    for f in fields {
        first_token.push(tokens_per_point);
        tokens_per_point += f.count;
    }
    // Each value takes at least two bytes (a digit and a separator): cap the allocation by that.
    let cap = (data.len() / (2 * tokens_per_point).max(1) + 1).min(n as usize);
    let (xyz_idx, scalar_idx) = field_roles(fields);
    let mut xyz = Vec::with_capacity(cap);
    let mut cols: Vec<Vec<f64>> = scalar_idx.iter().map(|_| Vec::with_capacity(cap)).collect();
    let mut read = 0u64;
    // COUNT may claim up to 2^20 values per field: a line cannot hold more tokens than half its
    // bytes, so do not reserve more than the data could fill.
    let mut tokens: Vec<&str> = Vec::with_capacity(tokens_per_point.min(data.len() / 2 + 1));
    for (i, raw) in data.split(|&b| b == b'\n').enumerate() {
        let line_no = header.lines + i + 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| FormatError::invalid(path, format!("PCD line {line_no} is not text")))?
            .trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if read == n {
            tracing::warn!(
                "{}: PCD ascii data has more lines than POINTS {n}; ignoring line {line_no} on",
                path.display()
            );
            break;
        }
        tokens.clear();
        tokens.extend(line.split_ascii_whitespace());
        if tokens.len() != tokens_per_point {
            return Err(FormatError::invalid(
                path,
                format!(
                    "PCD line {line_no}: expected {tokens_per_point} values, found {}",
                    tokens.len()
                ),
            ));
        }
        let value = |fi: usize| -> Result<f64> {
            let (name, kind) = fields
                .get(fi)
                .map_or(("?", ScalarKind::F64), |f| (f.name.as_str(), f.kind));
            let t = first_token
                .get(fi)
                .and_then(|&t| tokens.get(t))
                .copied()
                .unwrap_or_default();
            parse_value(kind, t).ok_or_else(|| {
                FormatError::invalid(
                    path,
                    format!("PCD line {line_no}: {t:?} is not a number (field {name})"),
                )
            })
        };
        read += 1;
        let q = [value(xyz_idx[0])?, value(xyz_idx[1])?, value(xyz_idx[2])?];
        if !q.iter().all(|v| v.is_finite()) {
            continue;
        }
        xyz.push(q);
        for (col, &fi) in cols.iter_mut().zip(&scalar_idx) {
            col.push(value(fi)?);
        }
    }
    if read < n {
        return Err(FormatError::invalid(
            path,
            format!("PCD header says {n} points but the ascii data holds only {read}"),
        ));
    }
    Ok(build(fields, &scalar_idx, xyz, cols))
}

/// Writes `points` as a PCD file (atomically), `WIDTH` = point count, `HEIGHT` 1.
///
/// x, y, z are float32 unless a coordinate is beyond ±10 km (then float64); every scalar field
/// keeps its kind (integer values are rounded and saturated to it).
pub fn write_pcd(path: &Path, points: &PointSet, encoding: PcdEncoding) -> Result<()> {
    check_writable(points, path)?;
    let xyz_kind = default_xyz_kind(points);
    let n = points.len();
    let mut kinds = vec![xyz_kind; 3];
    kinds.extend(points.scalars.iter().map(|f| f.kind));
    let mut names: Vec<&str> = vec!["x", "y", "z"];
    names.extend(points.scalars.iter().map(|f| f.name.as_str()));
    let join = |f: &dyn Fn(ScalarKind) -> String| -> String {
        kinds.iter().map(|&k| f(k)).collect::<Vec<_>>().join(" ")
    };
    let data_word = match encoding {
        PcdEncoding::Ascii => "ascii",
        PcdEncoding::Binary => "binary",
        PcdEncoding::BinaryCompressed => "binary_compressed",
    };
    let header = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {}\nSIZE {}\nTYPE {}\n\
         COUNT {}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data_word}\n",
        names.join(" "),
        join(&|k| k.size().to_string()),
        join(&|k| type_letter(k).to_string()),
        join(&|_| "1".to_owned()),
    );
    let value = |fi: usize, p: usize| -> f64 {
        match fi {
            0..=2 => points.xyz.get(p).map_or(f64::NAN, |q| q[fi]),
            _ => points
                .scalars
                .get(fi - 3)
                .and_then(|f| f.values.get(p))
                .copied()
                .unwrap_or(f64::NAN),
        }
    };
    let body: Vec<u8> = match encoding {
        PcdEncoding::Ascii => {
            let mut s = String::with_capacity(n * kinds.len() * 8);
            for p in 0..n {
                for (fi, &k) in kinds.iter().enumerate() {
                    if fi > 0 {
                        s.push(' ');
                    }
                    format_value(&mut s, k, value(fi, p));
                }
                s.push('\n');
            }
            s.into_bytes()
        }
        PcdEncoding::Binary => {
            let psize: usize = kinds.iter().map(|k| k.size()).sum();
            let mut b = Vec::with_capacity(n * psize);
            for p in 0..n {
                for (fi, &k) in kinds.iter().enumerate() {
                    encode_value(&mut b, k, value(fi, p), false);
                }
            }
            b
        }
        PcdEncoding::BinaryCompressed => {
            let psize: usize = kinds.iter().map(|k| k.size()).sum();
            let mut raw = Vec::with_capacity(n * psize);
            for (fi, &k) in kinds.iter().enumerate() {
                for p in 0..n {
                    encode_value(&mut raw, k, value(fi, p), false);
                }
            }
            let raw_len = u32::try_from(raw.len()).map_err(|_| {
                FormatError::invalid(
                    path,
                    format!(
                        "{} bytes of points are too many for binary_compressed",
                        raw.len()
                    ),
                )
            })?;
            let c = lzf::compress(&raw);
            let c_len = u32::try_from(c.len()).map_err(|_| {
                FormatError::invalid(
                    path,
                    "compressed points are too large for binary_compressed",
                )
            })?;
            let mut b = Vec::with_capacity(8 + c.len());
            b.extend_from_slice(&c_len.to_le_bytes());
            b.extend_from_slice(&raw_len.to_le_bytes());
            b.extend_from_slice(&c);
            b
        }
    };
    lts_core::atomic::write_atomic(path, |w| {
        w.write_all(header.as_bytes())?;
        w.write_all(&body)
    })
    .map_err(|e| FormatError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    const ALL: [PcdEncoding; 3] = [
        PcdEncoding::Ascii,
        PcdEncoding::Binary,
        PcdEncoding::BinaryCompressed,
    ];

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../fixtures/formats")
            .join(name)
    }

    #[test]
    fn chunks_put_together_are_the_whole_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = sample(300, 1.0);
        p.xyz[5][2] = f64::NAN; // dropped by both
        let mut files = vec![
            fixture("organised_xyzrgb_binary.pcd"),
            fixture("xyzi_count_padding_ascii.pcd"),
            fixture("xyzi_ring_time_binary_compressed.pcd"),
        ];
        for encoding in ALL {
            let f = dir.path().join(format!("{encoding:?}.pcd"));
            write_pcd(&f, &p, encoding).unwrap();
            files.push(f);
        }
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for f in &files {
            let whole = read_pcd(f).unwrap();
            for rows in [1, 2, 7, 299, 300, 1000] {
                let Some(chunks) = pcd_chunks(f, rows).unwrap() else {
                    let text = String::from_utf8_lossy(&std::fs::read(f).unwrap()).into_owned();
                    assert!(!text.contains("DATA binary\n"), "{}", f.display());
                    continue;
                };
                assert_eq!(chunks.viewpoint(), whole.viewpoint);
                let all = crate::concat(chunks);
                let xyz = |v: &[[f64; 3]]| v.iter().flatten().copied().collect::<Vec<_>>();
                assert_eq!(bits(&xyz(&all.xyz)), bits(&xyz(&whole.points.xyz)));
                assert_eq!(all.scalars.len(), whole.points.scalars.len());
                for (a, b) in all.scalars.iter().zip(&whole.points.scalars) {
                    assert_eq!((&a.name, a.kind), (&b.name, b.kind));
                    assert_eq!(bits(&a.values), bits(&b.values), "{}", a.name);
                }
            }
        }
        // Data shorter than the header says fails before any chunk, as read_pcd fails.
        let f = dir.path().join("Binary.pcd");
        let b = std::fs::read(&f).unwrap();
        std::fs::write(&f, &b[..b.len() - 3]).unwrap();
        let want = read_pcd(&f).unwrap_err().to_string();
        assert_eq!(pcd_chunks(&f, 10).unwrap_err().to_string(), want);
    }

    /// A point set with one field of every kind, holding edge values of each.
    fn sample(n: usize, scale: f64) -> PointSet {
        let xyz: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let t = i as f64;
                [t * 0.1 * scale, -t * 1.37 * scale, (t * 0.77).sin() * scale]
            })
            .collect();
        let mut p = PointSet {
            xyz,
            scalars: Vec::new(),
        };
        let kinds = [
            ("i8", ScalarKind::I8, [-128.0, 127.0, 0.0]),
            ("intensity", ScalarKind::U8, [0.0, 255.0, 17.0]),
            ("i16", ScalarKind::I16, [-32768.0, 32767.0, -1.0]),
            ("ring", ScalarKind::U16, [0.0, 65535.0, 127.0]),
            (
                "i32",
                ScalarKind::I32,
                [-2_147_483_648.0, 2_147_483_647.0, 5.0],
            ),
            ("u32", ScalarKind::U32, [0.0, 4_294_967_295.0, 123_456.0]),
            ("f32", ScalarKind::F32, [0.1, -1e30, 3.5]),
            (
                "timestamp",
                ScalarKind::F64,
                [1.0 / 3.0, 1.7e9 + 0.123_456_789, -0.0],
            ),
        ];
        for (name, kind, vals) in kinds {
            let values = (0..n).map(|i| vals[i % 3]).collect();
            p.set_scalar(name, kind, values);
        }
        p
    }

    /// What a reader should give back for `p` written with coordinates as `xyz_kind`.
    fn as_stored(p: &PointSet, xyz_kind: ScalarKind) -> PointSet {
        let mut q = p.clone();
        for v in q.xyz.iter_mut().flatten() {
            *v = stored(xyz_kind, *v);
        }
        for f in &mut q.scalars {
            for v in &mut f.values {
                *v = stored(f.kind, *v);
            }
        }
        q
    }

    fn assert_same(a: &PointSet, b: &PointSet) {
        assert_eq!(a.len(), b.len());
        assert_eq!(a.scalars.len(), b.scalars.len());
        for (p, q) in a.xyz.iter().zip(&b.xyz) {
            for k in 0..3 {
                assert_eq!(p[k].to_bits(), q[k].to_bits(), "{p:?} vs {q:?}");
            }
        }
        for (f, g) in a.scalars.iter().zip(&b.scalars) {
            assert_eq!((&f.name, f.kind), (&g.name, g.kind));
            for (x, y) in f.values.iter().zip(&g.values) {
                assert_eq!(x.to_bits(), y.to_bits(), "{}: {x} vs {y}", f.name);
            }
        }
    }

    fn err(bytes: &[u8]) -> String {
        let e = parse_pcd(bytes, Path::new("bad/cloud.pcd"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cloud.pcd"), "{e}");
        e
    }

    #[test]
    fn round_trips_every_encoding_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let p = sample(500, 1.0);
        for enc in ALL {
            let f = dir.path().join(format!("{enc:?}.pcd"));
            write_pcd(&f, &p, enc).unwrap();
            let r = read_pcd(&f).unwrap();
            assert_same(&r.points, &as_stored(&p, ScalarKind::F32));
            assert_eq!((r.width, r.height), (500, 1));
            assert_eq!(r.viewpoint, Pose::identity());
        }
    }

    #[test]
    fn far_coordinates_are_written_as_float64() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = sample(50, 1.0);
        p.xyz[3] = [512_345.678_901_234, 5_412_345.123_456_789, 12.000_000_001];
        for enc in ALL {
            let f = dir.path().join(format!("{enc:?}.pcd"));
            write_pcd(&f, &p, enc).unwrap();
            let text = std::fs::read(&f).unwrap();
            let head = String::from_utf8_lossy(&text[..200]);
            assert!(head.contains("SIZE 8 8 8 1 1 2 2 4 4 4 8"), "{head}");
            assert_same(
                &read_pcd(&f).unwrap().points,
                &as_stored(&p, ScalarKind::F64),
            );
        }
    }

    #[test]
    fn empty_point_sets_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = PointSet::default();
        p.set_scalar("intensity", ScalarKind::F32, Vec::new());
        for enc in ALL {
            let f = dir.path().join(format!("{enc:?}.pcd"));
            write_pcd(&f, &p, enc).unwrap();
            let r = read_pcd(&f).unwrap();
            assert!(r.points.is_empty());
            assert_eq!(r.points.scalars.len(), 1);
        }
    }

    #[test]
    fn writer_refuses_inconsistent_point_sets() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("w.pcd");
        let mut p = sample(3, 1.0);
        p.scalars[0].values.pop();
        assert!(write_pcd(&f, &p, PcdEncoding::Binary).is_err());
        let mut p = sample(3, 1.0);
        p.scalars[0].name = "two words".into();
        let e = write_pcd(&f, &p, PcdEncoding::Binary)
            .unwrap_err()
            .to_string();
        assert!(e.contains("w.pcd") && e.contains("two words"), "{e}");
        assert!(!f.exists());
    }

    #[test]
    fn reads_ascii_fixture_with_count_and_padding() {
        let r = read_pcd(&fixture("xyzi_count_padding_ascii.pcd")).unwrap();
        let p = &r.points;
        assert_eq!(p.len(), 3, "the NaN point is dropped");
        let names: Vec<_> = p.scalars.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["intensity", "ring", "hist"]);
        assert_eq!(p.xyz[0], [1.5, -2.25, 3.0]);
        assert_eq!(p.xyz[1], [-1.0, 0.0, 1000.0]);
        assert_eq!(p.xyz[2], [0.1f32, 0.2f32, 0.3f32].map(f64::from));
        assert_eq!(p.intensity().unwrap(), [10.0, 255.5, 1.0]);
        let ring = p.scalar("ring").unwrap();
        assert_eq!(
            (ring.kind, ring.values.as_slice()),
            (ScalarKind::U16, &[7.0, 65535.0, 1.0][..])
        );
        assert_eq!(p.scalar("hist").unwrap().values, [0.5, 1.0, 2.0]);
        assert_eq!((r.width, r.height), (4, 1));
    }

    #[test]
    fn reads_organised_binary_fixture_with_viewpoint() {
        let r = read_pcd(&fixture("organised_xyzrgb_binary.pcd")).unwrap();
        assert_eq!((r.width, r.height), (2, 2));
        assert_eq!(
            r.points.xyz,
            [[1.0, 2.0, 3.0], [-4.5, 0.25, 8.0], [0.0, -1.0, 2.5]]
        );
        let rgb = r.points.scalar("rgb").unwrap();
        assert_eq!(rgb.kind, ScalarKind::U32);
        assert_eq!(rgb.values, [16_711_680.0, 65_280.0, 255.0]);
        assert_eq!(r.points.scalars.len(), 1, "padding is not a field");
        let t = r.viewpoint.translation.vector;
        assert_eq!([t.x, t.y, t.z], [1.0, 2.0, 3.0]);
        assert!((r.viewpoint.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn reads_binary_compressed_fixture() {
        let r = read_pcd(&fixture("xyzi_ring_time_binary_compressed.pcd")).unwrap();
        let p = &r.points;
        assert_eq!(
            p.xyz,
            [
                [1.0, 2.0, 3.0],
                [-1.0, -2.0, -3.0],
                [0.125, 0.25, 0.375],
                [100.0, 200.0, -50.0]
            ]
        );
        assert_eq!(p.intensity().unwrap(), [0.5, 12.0, 255.0, 0.0]);
        assert_eq!(p.scalar("ring").unwrap().values, [7.0, 0.0, 127.0, 65535.0]);
        let t = p.scalar("timestamp").unwrap();
        assert_eq!(t.kind, ScalarKind::F64);
        assert_eq!(t.values, [1.5e9, 1.5e9 + 0.1, 2.0, -1.0]);
    }

    const XYZ_HEADER: &str = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n";

    fn binary_file(header_points: &str, points: &[[f32; 3]]) -> Vec<u8> {
        let mut b = format!("{XYZ_HEADER}{header_points}DATA binary\n").into_bytes();
        for p in points {
            for v in p {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b
    }

    #[test]
    fn parses_hand_written_binary_and_ascii() {
        let b = binary_file(
            "WIDTH 2\nHEIGHT 1\nPOINTS 2\n",
            &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]],
        );
        let r = parse_pcd(&b, Path::new("a.pcd")).unwrap();
        assert_eq!(r.points.xyz, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]]);
        assert!(r.points.scalars.is_empty());
        // No WIDTH: POINTS is enough; CRLF line ends and comments are fine; no SIZE/TYPE/COUNT
        // means float32.
        let a = "# a comment\r\nVERSION .6\r\nFIELDS x y z\r\nPOINTS 2\r\nDATA ascii\r\n1 2 3\r\n\r\n4 5 6\r\n";
        let r = parse_pcd(a.as_bytes(), Path::new("a.pcd")).unwrap();
        assert_eq!(r.points.xyz, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!((r.width, r.height), (2, 1));
    }

    #[test]
    fn lying_header_is_an_error_naming_sizes() {
        let b = binary_file(
            "WIDTH 1000\nHEIGHT 1\nPOINTS 1000\n",
            &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        );
        let e = err(&b);
        assert!(
            e.contains(
                "PCD header says 1000 points of 12 bytes (12000 bytes) but the file holds only 24 bytes of data"
            ),
            "{e}"
        );
        // 10^12 points: refused from the sizes alone, without allocating them.
        let b = binary_file(
            "WIDTH 1000000\nHEIGHT 1000000\nPOINTS 1000000000000\n",
            &[[1.0; 3]],
        );
        assert!(err(&b).contains("1000000000000 points"));
        let a = format!("{XYZ_HEADER}WIDTH 1000000\nHEIGHT 1000000\nDATA ascii\n1 2 3\n");
        assert!(err(a.as_bytes()).contains("holds only 1"));
    }

    #[test]
    fn bad_headers_are_errors_naming_the_problem() {
        assert!(err(b"").contains("empty"));
        assert!(err(b"\x00\xff\xfe garbage \x89PNG").contains("not"));
        assert!(err(b"hello world\n").contains("not a PCD"));
        assert!(err(XYZ_HEADER.as_bytes()).contains("no DATA"));
        let e = err(b"FIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nDATA ascii\n1 2\n");
        assert!(e.contains("no z field"), "{e}");
        let e = err(b"FIELDS x y z\nSIZE 4 4 2\nTYPE F F F\nWIDTH 1\nDATA ascii\n1 2 3\n");
        assert!(e.contains("TYPE F SIZE 2"), "{e}");
        let e = err(b"FIELDS x y z\nSIZE 4 4 8\nTYPE F F U\nWIDTH 1\nDATA ascii\n1 2 3\n");
        assert!(e.contains("64-bit"), "{e}");
        let e = err(b"FIELDS x y z\nSIZE 4 4\nWIDTH 1\nDATA ascii\n1 2 3\n");
        assert!(e.contains("SIZE has 2 entries"), "{e}");
        let e = err(format!("{XYZ_HEADER}WIDTH 3\nHEIGHT 2\nPOINTS 5\nDATA ascii\n").as_bytes());
        assert!(
            e.contains("POINTS 5 is not WIDTH * HEIGHT = 3 * 2 = 6"),
            "{e}"
        );
        let e = err(format!("{XYZ_HEADER}WIDTH 1\nDATA lzma\n").as_bytes());
        assert!(e.contains("lzma"), "{e}");
        let e = err(format!("{XYZ_HEADER}WIDTH -1\nDATA ascii\n").as_bytes());
        assert!(e.contains("WIDTH"), "{e}");
        let e = err(
            format!("{XYZ_HEADER}WIDTH 1\nVIEWPOINT 0 0 0 0 0 0 0\nDATA ascii\n1 2 3\n").as_bytes(),
        );
        assert!(e.contains("VIEWPOINT"), "{e}");
    }

    #[test]
    fn bad_ascii_data_names_the_line() {
        let a = format!("{XYZ_HEADER}WIDTH 3\nDATA ascii\n1 2 3\n4 five 6\n7 8 9\n");
        let e = err(a.as_bytes());
        assert!(e.contains("line 9") && e.contains("\"five\""), "{e}");
        let a = format!("{XYZ_HEADER}WIDTH 2\nDATA ascii\n1 2 3\n4 5\n");
        let e = err(a.as_bytes());
        assert!(
            e.contains("line 9") && e.contains("expected 3 values, found 2"),
            "{e}"
        );
    }

    #[test]
    fn bad_compressed_data_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("c.pcd");
        write_pcd(&f, &sample(200, 1.0), PcdEncoding::BinaryCompressed).unwrap();
        let good = std::fs::read(&f).unwrap();
        let data_at = good
            .windows(23)
            .position(|w| w == b"DATA binary_compressed\n")
            .unwrap()
            + 23;
        // Truncated.
        let e = err(&good[..good.len() - 10]);
        assert!(
            e.contains("compressed bytes but the file holds only"),
            "{e}"
        );
        assert!(err(&good[..data_at + 5]).contains("too short"));
        // Uncompressed size that does not match the header.
        let mut b = good.clone();
        b[data_at + 4..data_at + 8].copy_from_slice(&1000u32.to_le_bytes());
        let e = err(&b);
        assert!(
            e.contains("header says 200 points") && e.contains("1000 bytes of uncompressed"),
            "{e}"
        );
        let mut b = good.clone();
        b[data_at + 4..data_at + 8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(err(&b).contains("uncompressed bytes"));
        // Corrupt stream: a back-reference as the first chunk.
        let mut b = good.clone();
        b[data_at + 8] = 0xe0;
        assert!(err(&b).contains("LZF"));
    }

    #[test]
    fn never_panics_on_truncated_or_corrupted_files() {
        let dir = tempfile::tempdir().unwrap();
        for enc in ALL {
            let f = dir.path().join(format!("{enc:?}.pcd"));
            write_pcd(&f, &sample(20, 1.0), enc).unwrap();
            let good = std::fs::read(&f).unwrap();
            for b in crate::damaged(&good, 1, 2000, 0x9e37_79b9) {
                let _ = parse_pcd(&b, &f);
            }
        }
    }

    #[test]
    fn chunks_agree_with_the_whole_read_on_truncated_and_corrupted_files() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("good.pcd");
        write_pcd(&f, &sample(20, 1.0), PcdEncoding::Binary).unwrap();
        let good = std::fs::read(&f).unwrap();
        crate::chunks_agree(
            &dir.path().join("damaged.pcd"),
            crate::damaged(&good, 5, 400, 0x9e37_79b9),
            |f| read_pcd(f).map(|p| p.points.xyz),
            |f| Ok(pcd_chunks(f, 3)?.map(|c| Box::new(c) as Box<dyn Iterator<Item = _>>)),
        );
    }

    #[test]
    fn real_binary_compressed_scans() {
        let Some(dir) = lts_core::testdata::real_data_dir("real_binary_compressed_scans") else {
            return;
        };
        let tmp = tempfile::tempdir().unwrap();
        for name in ["000000.pcd", "000002.pcd"] {
            let path = dir.join("pcd_binary_compressed").join(name);
            let bytes = std::fs::read(&path).unwrap();
            let header = parse_header(&bytes, &path).unwrap();
            assert_eq!(header.encoding, PcdEncoding::BinaryCompressed);
            let n = header.points as usize;
            assert_eq!((header.width, header.height, n), (1875, 128, 240_000));
            let r = parse_pcd(&bytes, &path).unwrap();
            let p = &r.points;
            let names: Vec<_> = p
                .scalars
                .iter()
                .map(|f| (f.name.as_str(), f.kind))
                .collect();
            assert_eq!(
                names,
                [
                    ("timestamp", ScalarKind::F64),
                    ("intensity", ScalarKind::U8),
                    ("ring", ScalarKind::U16),
                    ("azimuth", ScalarKind::F32)
                ]
            );

            // Independent decode of the columns: x at n*0, y at n*4, z at n*8 (float32 each).
            let raw = decompress_data(&bytes[header.data_offset..], &header, &path).unwrap();
            let f32_at =
                |o: usize| f64::from(f32::from_le_bytes(raw[o..o + 4].try_into().unwrap()));
            let finite: Vec<usize> = (0..n)
                .filter(|&i| [0, 4, 8].iter().all(|c| f32_at(c * n + 4 * i).is_finite()))
                .collect();
            assert_eq!(p.len(), finite.len());
            for (k, &i) in finite.iter().enumerate().step_by(9973) {
                assert_eq!(
                    p.xyz[k],
                    [f32_at(4 * i), f32_at(4 * n + 4 * i), f32_at(8 * n + 4 * i)]
                );
                let ring =
                    u16::from_le_bytes(raw[21 * n + 2 * i..21 * n + 2 * i + 2].try_into().unwrap());
                assert_eq!(p.scalar("ring").unwrap().values[k], f64::from(ring));
            }
            assert!(p.len() > n / 4, "{}", p.len());

            let b = lts_core::Aabb::of(p.xyz.iter().copied());
            eprintln!("{name}: header {n} points, {} finite, box {b:?}", p.len());
            assert!(b.min.iter().chain(&b.max).all(|v| v.abs() < 500.0), "{b:?}");
            assert!(
                b.max[0] - b.min[0] > 20.0 && b.max[2] - b.min[2] > 1.0,
                "{b:?}"
            );
            assert!(p.scalar("ring").unwrap().values.iter().all(|&r| r < 128.0));

            assert_eq!(read_pcd(&path).unwrap(), r, "reading twice gives the same");
            for enc in [PcdEncoding::Binary, PcdEncoding::BinaryCompressed] {
                let out = tmp.path().join(format!("{enc:?}-{name}"));
                write_pcd(&out, p, enc).unwrap();
                assert_eq!(&read_pcd(&out).unwrap().points, p);
            }
        }
    }
}
