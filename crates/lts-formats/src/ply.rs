//! Stanford PLY files: `ascii`, `binary_little_endian` and `binary_big_endian`.
//!
//! The header declares elements (`element NAME COUNT`), each with properties, scalar
//! (`property TYPE NAME`) or list (`property list COUNT_TYPE ITEM_TYPE NAME`); the data holds the
//! elements in header order. The reader returns the `vertex` element: x, y, z (any numeric type,
//! any order) as coordinates and every other scalar property as a [`ScalarField`] of its kind.
//! Other elements (faces...) are skipped, lists included; points with non-finite coordinates are
//! dropped.

use std::io::Write;
use std::path::Path;

use lts_core::{PointSet, ScalarField, ScalarKind};

use crate::pcd::{check_writable, decode_value, encode_value, format_value, parse_value};
use crate::{FormatError, Result};

/// How the data of a PLY file is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyEncoding {
    /// Text, one element a line.
    Ascii,
    /// Binary, little-endian.
    BinaryLittleEndian,
    /// Binary, big-endian.
    BinaryBigEndian,
}

/// How [`write_ply`] writes a point set.
#[derive(Debug, Clone, PartialEq)]
pub struct PlyWriteOptions {
    /// Data encoding.
    pub encoding: PlyEncoding,
    /// Storage of x, y, z: [`ScalarKind::F32`] or [`ScalarKind::F64`].
    pub xyz_kind: ScalarKind,
}

impl Default for PlyWriteOptions {
    /// Binary little-endian, float32 coordinates.
    fn default() -> Self {
        Self {
            encoding: PlyEncoding::BinaryLittleEndian,
            xyz_kind: ScalarKind::F32,
        }
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar {
        name: String,
        kind: ScalarKind,
    },
    List {
        name: String,
        count: ScalarKind,
        item: ScalarKind,
    },
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    properties: Vec<Property>,
}

impl Element {
    /// Bytes of one row when it has no list property.
    fn fixed_row_size(&self) -> Option<u64> {
        self.properties
            .iter()
            .map(|p| match p {
                Property::Scalar { kind, .. } => Some(kind.size() as u64),
                Property::List { .. } => None,
            })
            .sum()
    }

    /// Smallest possible row, in bytes (lists empty).
    fn min_row_size(&self) -> u64 {
        self.properties
            .iter()
            .map(|p| match p {
                Property::Scalar { kind, .. } => kind.size() as u64,
                Property::List { count, .. } => count.size() as u64,
            })
            .sum()
    }
}

struct Header {
    encoding: PlyEncoding,
    elements: Vec<Element>,
    data_offset: usize,
    lines: usize,
}

/// Reads the vertices of a PLY file.
pub fn read_ply(path: &Path) -> Result<PointSet> {
    let bytes = crate::read_file(path)?;
    parse_ply(&bytes, path)
}

/// Parses the bytes of a PLY file and returns its vertices; `path` only names the file in errors.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<PointSet> {
    if bytes.is_empty() {
        return Err(FormatError::invalid(path, "empty file, not a PLY"));
    }
    let header = parse_header(bytes, path)?;
    let data = bytes.get(header.data_offset..).unwrap_or_default();
    let (vi, xyz_idx) = vertex_of(&header, path)?;
    match header.encoding {
        PlyEncoding::Ascii => read_ascii(data, &header, vi, xyz_idx, path),
        PlyEncoding::BinaryLittleEndian => read_binary(data, &header, vi, xyz_idx, false, path),
        PlyEncoding::BinaryBigEndian => read_binary(data, &header, vi, xyz_idx, true, path),
    }
}

/// The vertex element's position among the header's elements, and the positions of its x, y and
/// z properties.
fn vertex_of(header: &Header, path: &Path) -> Result<(usize, [usize; 3])> {
    let vi = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| FormatError::invalid(path, "PLY header has no vertex element"))?;
    let vertex = header
        .elements
        .get(vi)
        .ok_or_else(|| FormatError::invalid(path, "no vertex"))?;
    let mut xyz_idx = [0usize; 3];
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        xyz_idx[k] = vertex
            .properties
            .iter()
            .position(|p| matches!(p, Property::Scalar { name, .. } if name == axis))
            .ok_or_else(|| {
                FormatError::invalid(
                    path,
                    format!("PLY vertex element has no scalar {axis} property"),
                )
            })?;
    }
    Ok((vi, xyz_idx))
}

/// The vertices of a binary PLY file a chunk of rows at a time, read from a memory map of the
/// file: what a map of tens of millions of points is read with, in memory that follows the chunk
/// rather than the file. The file is checked as [`read_ply`] checks it (every element's size, with
/// the same errors) before the first chunk; the chunks hold, in order, exactly the points
/// [`read_ply`] returns.
#[derive(Debug)]
pub struct PlyChunks {
    file: crate::MappedFile,
    vertex: Element,
    xyz_idx: [usize; 3],
    big_endian: bool,
    /// Where the data begins in the map, and where the next row begins in the data.
    data_offset: usize,
    pos: usize,
    rows: crate::ChunkRows,
}

/// [`PlyChunks`] of `path`, `rows` vertex rows a chunk; `None` where the file is not read in
/// chunks (ASCII, or vertices with a list property): read it with [`read_ply`].
pub fn ply_chunks(path: &Path, rows: usize) -> Result<Option<PlyChunks>> {
    let file = crate::MappedFile::open(path, "PLY")?;
    let header = parse_header(&file.map, path)?;
    let big_endian = match header.encoding {
        PlyEncoding::Ascii => return Ok(None),
        PlyEncoding::BinaryLittleEndian => false,
        PlyEncoding::BinaryBigEndian => true,
    };
    let (vi, xyz_idx) = vertex_of(&header, path)?;
    let vertex = header.elements[vi].clone();
    let vertex_rows = vertex.count;
    let Some(row_size) = vertex.fixed_row_size() else {
        return Ok(None);
    };
    let data = file.map.get(header.data_offset..).unwrap_or_default();
    let mut start = 0;
    walk_binary(data, &header, vi, big_endian, path, |pos, el| {
        start = *pos;
        *pos += to_usize(el.count * row_size, path)?;
        Ok(())
    })?;
    Ok(Some(PlyChunks {
        data_offset: header.data_offset,
        pos: start,
        file,
        vertex,
        xyz_idx,
        big_endian,
        rows: crate::ChunkRows::new(vertex_rows, rows),
    }))
}

impl Iterator for PlyChunks {
    type Item = Result<PointSet>;

    fn next(&mut self) -> Option<Result<PointSet>> {
        let (first, rows) = self.rows.take()?;
        let data = self.file.map.get(self.data_offset..).unwrap_or_default();
        Some(read_binary_vertices(
            data,
            &mut self.pos,
            &self.vertex,
            self.xyz_idx,
            self.big_endian,
            (first, rows),
            &self.file.path,
        ))
    }
}

fn kind_of(name: &str) -> Option<ScalarKind> {
    Some(match name {
        "char" | "int8" => ScalarKind::I8,
        "uchar" | "uint8" => ScalarKind::U8,
        "short" | "int16" => ScalarKind::I16,
        "ushort" | "uint16" => ScalarKind::U16,
        "int" | "int32" => ScalarKind::I32,
        "uint" | "uint32" => ScalarKind::U32,
        "float" | "float32" => ScalarKind::F32,
        "double" | "float64" => ScalarKind::F64,
        _ => return None,
    })
}

fn type_name(kind: ScalarKind) -> &'static str {
    match kind {
        ScalarKind::I8 => "char",
        ScalarKind::U8 => "uchar",
        ScalarKind::I16 => "short",
        ScalarKind::U16 => "ushort",
        ScalarKind::I32 => "int",
        ScalarKind::U32 => "uint",
        ScalarKind::F32 => "float",
        ScalarKind::F64 => "double",
    }
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Header> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        if pos >= bytes.len() {
            return Err(FormatError::invalid(
                path,
                "PLY header has no end_header line (file ends in the header)",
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
            let what = if line_no == 1 {
                " (not a PLY file)"
            } else {
                ""
            };
            FormatError::invalid(path, format!("PLY header line {line_no} is not text{what}"))
        })?;
        let line = line.trim();
        if line_no == 1 {
            if line != "ply" {
                return Err(FormatError::invalid(
                    path,
                    "not a PLY file: the first line is not \"ply\"",
                ));
            }
            continue;
        }
        let bad =
            |msg: String| FormatError::invalid(path, format!("PLY header line {line_no}: {msg}"));
        let tokens: Vec<&str> = line.split_ascii_whitespace().collect();
        match tokens.as_slice() {
            [] => {}
            ["comment" | "obj_info", ..] => {}
            ["format", f, version] => {
                if *version != "1.0" {
                    tracing::warn!(
                        "{}: PLY format version {version}, reading as 1.0",
                        path.display()
                    );
                }
                encoding = Some(match *f {
                    "ascii" => PlyEncoding::Ascii,
                    "binary_little_endian" => PlyEncoding::BinaryLittleEndian,
                    "binary_big_endian" => PlyEncoding::BinaryBigEndian,
                    other => return Err(bad(format!("unknown format {other:?}"))),
                });
            }
            ["element", name, count] => {
                let count = count.parse::<u64>().map_err(|_| {
                    bad(format!(
                        "element count {count:?} is not a non-negative integer"
                    ))
                })?;
                elements.push(Element {
                    name: (*name).to_owned(),
                    count,
                    properties: Vec::new(),
                });
            }
            ["property", "list", count, item, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element".to_owned()))?;
                let count = kind_of(count)
                    .filter(|k| !matches!(k, ScalarKind::F32 | ScalarKind::F64))
                    .ok_or_else(|| {
                        bad(format!("list count type {count:?} is not an integer type"))
                    })?;
                let item = kind_of(item).ok_or_else(|| bad(format!("unknown type {item:?}")))?;
                el.properties.push(Property::List {
                    name: (*name).to_owned(),
                    count,
                    item,
                });
            }
            ["property", ty, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element".to_owned()))?;
                let kind = kind_of(ty).ok_or_else(|| bad(format!("unknown type {ty:?}")))?;
                el.properties.push(Property::Scalar {
                    name: (*name).to_owned(),
                    kind,
                });
            }
            ["end_header"] => break,
            _ => return Err(bad(format!("cannot read {line:?}"))),
        }
    }
    let encoding =
        encoding.ok_or_else(|| FormatError::invalid(path, "PLY header has no format line"))?;
    Ok(Header {
        encoding,
        elements,
        data_offset: pos,
        lines: line_no,
    })
}

fn to_usize(v: u64, path: &Path) -> Result<usize> {
    usize::try_from(v).map_err(|_| FormatError::invalid(path, format!("PLY count {v} too large")))
}

fn too_short(
    path: &Path,
    el: &Element,
    expected: String,
    found: usize,
    offset: usize,
) -> FormatError {
    FormatError::invalid(
        path,
        format!(
            "PLY header says {} {} elements ({expected} bytes) but the file holds only {found} bytes \
             of data from byte {offset} of the data on",
            el.count, el.name
        ),
    )
}

/// Skips (or, for the vertex element, reads) the elements of a binary file in order.
fn read_binary(
    data: &[u8],
    header: &Header,
    vi: usize,
    xyz_idx: [usize; 3],
    big_endian: bool,
    path: &Path,
) -> Result<PointSet> {
    let mut result = None;
    walk_binary(data, header, vi, big_endian, path, |pos, el| {
        let all = (0, el.count);
        result = Some(read_binary_vertices(
            data, pos, el, xyz_idx, big_endian, all, path,
        )?);
        Ok(())
    })?;
    result.ok_or_else(|| FormatError::invalid(path, "PLY vertex element not found"))
}

/// Walks the elements of a binary file in order, checking that the data holds each, skipping
/// all but the vertex element (`vi`), which `vertex` reads (or skips) from the position it is
/// given, leaving it after the element.
fn walk_binary(
    data: &[u8],
    header: &Header,
    vi: usize,
    big_endian: bool,
    path: &Path,
    mut vertex: impl FnMut(&mut usize, &Element) -> Result<()>,
) -> Result<()> {
    let mut pos = 0usize;
    for (ei, el) in header.elements.iter().enumerate() {
        let left = data.len() - pos.min(data.len());
        if let Some(row) = el.fixed_row_size() {
            let needed = el.count.checked_mul(row);
            match needed {
                Some(needed) if needed <= left as u64 => {}
                _ => {
                    let expected =
                        needed.map_or_else(|| "more than 2^64".to_owned(), |n| n.to_string());
                    return Err(too_short(
                        path,
                        el,
                        format!("{} of {row}: {expected}", el.count),
                        left,
                        pos,
                    ));
                }
            }
        } else {
            let min = el.count.saturating_mul(el.min_row_size());
            if min > left as u64 {
                return Err(too_short(path, el, format!("at least {min}"), left, pos));
            }
        }
        if ei == vi {
            vertex(&mut pos, el)?;
        } else if let Some(row) = el.fixed_row_size() {
            pos += to_usize(el.count * row, path)?;
        } else {
            for r in 0..el.count {
                for p in &el.properties {
                    pos = skip_property(data, pos, p, big_endian)
                        .ok_or_else(|| too_short_at(path, el, r, data.len()))?;
                }
            }
        }
    }
    if pos < data.len() {
        tracing::debug!(
            "{}: {} bytes after the PLY data ignored",
            path.display(),
            data.len() - pos
        );
    }
    Ok(())
}

fn too_short_at(path: &Path, el: &Element, row: u64, len: usize) -> FormatError {
    FormatError::invalid(
        path,
        format!(
            "PLY data ends ({len} bytes) inside {} element {row} of the {} the header declares",
            el.name, el.count
        ),
    )
}

/// The position after property `p` at `pos`, `None` when the data ends first.
fn skip_property(data: &[u8], pos: usize, p: &Property, big_endian: bool) -> Option<usize> {
    match p {
        Property::Scalar { kind, .. } => {
            let end = pos.checked_add(kind.size())?;
            (end <= data.len()).then_some(end)
        }
        Property::List { count, item, .. } => {
            let n = decode_value(*count, data.get(pos..)?, big_endian)?;
            if n < 0.0 {
                return None;
            }
            let end = pos
                .checked_add(count.size())?
                .checked_add((n as usize).checked_mul(item.size())?)?;
            (end <= data.len()).then_some(end)
        }
    }
}

fn scalar_columns(el: &Element) -> Vec<usize> {
    let mut out = Vec::new();
    for (i, p) in el.properties.iter().enumerate() {
        if let Property::Scalar { name, .. } = p {
            let dup = el
                .properties
                .iter()
                .take(i)
                .any(|q| matches!(q, Property::Scalar { name: other, .. } if other == name));
            if !dup && !matches!(name.as_str(), "x" | "y" | "z") {
                out.push(i);
            }
        }
    }
    out
}

fn build(el: &Element, scalar_idx: &[usize], xyz: Vec<[f64; 3]>, cols: Vec<Vec<f64>>) -> PointSet {
    let scalars = scalar_idx
        .iter()
        .zip(cols)
        .filter_map(|(&i, values)| match el.properties.get(i) {
            Some(Property::Scalar { name, kind }) => Some(ScalarField {
                name: name.clone(),
                kind: *kind,
                values,
            }),
            _ => None,
        })
        .collect();
    PointSet { xyz, scalars }
}

/// Reads `rows` (the first row's number, how many) rows of the vertex element `el` from `pos`,
/// leaving `pos` after them.
fn read_binary_vertices(
    data: &[u8],
    pos: &mut usize,
    el: &Element,
    xyz_idx: [usize; 3],
    big_endian: bool,
    (first, rows): (u64, u64),
    path: &Path,
) -> Result<PointSet> {
    let scalar_idx = scalar_columns(el);
    // The caller checked that the data holds `count` rows of at least `min_row_size` bytes.
    let cap = to_usize(rows, path)?;
    let mut xyz = Vec::with_capacity(cap);
    let mut cols: Vec<Vec<f64>> = scalar_idx.iter().map(|_| Vec::with_capacity(cap)).collect();
    let mut values = vec![0.0f64; el.properties.len()];
    for r in first..first + rows {
        for (slot, p) in values.iter_mut().zip(&el.properties) {
            if let Property::Scalar { kind, .. } = p {
                *slot = data
                    .get(*pos..)
                    .and_then(|b| decode_value(*kind, b, big_endian))
                    .ok_or_else(|| too_short_at(path, el, r, data.len()))?;
            }
            *pos = skip_property(data, *pos, p, big_endian)
                .ok_or_else(|| too_short_at(path, el, r, data.len()))?;
        }
        let get = |i: usize| values.get(i).copied().unwrap_or(f64::NAN);
        let q = [get(xyz_idx[0]), get(xyz_idx[1]), get(xyz_idx[2])];
        if !q.iter().all(|v| v.is_finite()) {
            continue;
        }
        xyz.push(q);
        for (col, &i) in cols.iter_mut().zip(&scalar_idx) {
            col.push(get(i));
        }
    }
    Ok(build(el, &scalar_idx, xyz, cols))
}

fn read_ascii(
    data: &[u8],
    header: &Header,
    vi: usize,
    xyz_idx: [usize; 3],
    path: &Path,
) -> Result<PointSet> {
    let mut lines = data
        .split(|&b| b == b'\n')
        .enumerate()
        .map(|(i, l)| (header.lines + i + 1, l));
    let mut next_row = |el: &Element, r: u64| -> Result<(usize, &str)> {
        for (line_no, raw) in lines.by_ref() {
            let line = std::str::from_utf8(raw)
                .map_err(|_| FormatError::invalid(path, format!("PLY line {line_no} is not text")))?
                .trim();
            if !line.is_empty() {
                return Ok((line_no, line));
            }
        }
        Err(FormatError::invalid(
            path,
            format!(
                "PLY header says {} {} elements but the ascii data ends at element {r}",
                el.count, el.name
            ),
        ))
    };
    let parse = |line_no: usize, t: Option<&str>, what: &str, kind: ScalarKind| -> Result<f64> {
        let t = t.ok_or_else(|| {
            FormatError::invalid(
                path,
                format!("PLY line {line_no}: too few values (missing {what})"),
            )
        })?;
        parse_value(kind, t).ok_or_else(|| {
            FormatError::invalid(
                path,
                format!("PLY line {line_no}: {t:?} is not a number ({what})"),
            )
        })
    };
    for (ei, el) in header.elements.iter().enumerate() {
        if ei != vi {
            // Elements before the vertices are skipped, one line each; those after are not read.
            if ei > vi {
                break;
            }
            for r in 0..el.count {
                next_row(el, r)?;
            }
            continue;
        }
        let scalar_idx = scalar_columns(el);
        let per_row = el.properties.len().max(1);
        let cap =
            (data.len() / (2 * per_row) + 1).min(to_usize(el.count, path).unwrap_or(usize::MAX));
        let mut xyz = Vec::with_capacity(cap);
        let mut cols: Vec<Vec<f64>> = scalar_idx.iter().map(|_| Vec::with_capacity(cap)).collect();
        let mut values = vec![0.0f64; el.properties.len()];
        for r in 0..el.count {
            let (line_no, line) = next_row(el, r)?;
            let mut tokens = line.split_ascii_whitespace();
            for (slot, p) in values.iter_mut().zip(&el.properties) {
                match p {
                    Property::Scalar { name, kind } => {
                        *slot = parse(line_no, tokens.next(), name, *kind)?;
                    }
                    Property::List { name, count, item } => {
                        let n = parse(line_no, tokens.next(), name, *count)?;
                        if n < 0.0 || n.fract() != 0.0 {
                            return Err(FormatError::invalid(
                                path,
                                format!(
                                    "PLY line {line_no}: list length {n} of {name} is not a count"
                                ),
                            ));
                        }
                        for _ in 0..n as u64 {
                            parse(line_no, tokens.next(), name, *item)?;
                        }
                    }
                }
            }
            if tokens.next().is_some() {
                return Err(FormatError::invalid(
                    path,
                    format!(
                        "PLY line {line_no}: more values than the {} properties of {}",
                        el.properties.len(),
                        el.name
                    ),
                ));
            }
            let get = |i: usize| values.get(i).copied().unwrap_or(f64::NAN);
            let q = [get(xyz_idx[0]), get(xyz_idx[1]), get(xyz_idx[2])];
            if !q.iter().all(|v| v.is_finite()) {
                continue;
            }
            xyz.push(q);
            for (col, &i) in cols.iter_mut().zip(&scalar_idx) {
                col.push(get(i));
            }
        }
        return Ok(build(el, &scalar_idx, xyz, cols));
    }
    Err(FormatError::invalid(path, "PLY vertex element not found"))
}

/// Writes `points` as a PLY file (atomically): one `vertex` element with x, y, z as
/// `options.xyz_kind` and each scalar field as a property of its kind.
pub fn write_ply(path: &Path, points: &PointSet, options: &PlyWriteOptions) -> Result<()> {
    check_writable(points, path)?;
    if !matches!(options.xyz_kind, ScalarKind::F32 | ScalarKind::F64) {
        return Err(FormatError::unsupported(
            path,
            format!("PLY coordinates as {:?} (use F32 or F64)", options.xyz_kind),
        ));
    }
    let n = points.len();
    let format = match options.encoding {
        PlyEncoding::Ascii => "ascii",
        PlyEncoding::BinaryLittleEndian => "binary_little_endian",
        PlyEncoding::BinaryBigEndian => "binary_big_endian",
    };
    let mut header =
        format!("ply\nformat {format} 1.0\ncomment written by lts\nelement vertex {n}\n");
    let xyz_ty = type_name(options.xyz_kind);
    for axis in ["x", "y", "z"] {
        header.push_str(&format!("property {xyz_ty} {axis}\n"));
    }
    for f in &points.scalars {
        header.push_str(&format!("property {} {}\n", type_name(f.kind), f.name));
    }
    header.push_str("end_header\n");
    let mut kinds = vec![options.xyz_kind; 3];
    kinds.extend(points.scalars.iter().map(|f| f.kind));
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
    let body = match options.encoding {
        PlyEncoding::Ascii => {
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
        PlyEncoding::BinaryLittleEndian | PlyEncoding::BinaryBigEndian => {
            let be = options.encoding == PlyEncoding::BinaryBigEndian;
            let psize: usize = kinds.iter().map(|k| k.size()).sum();
            let mut b = Vec::with_capacity(n * psize);
            for p in 0..n {
                for (fi, &k) in kinds.iter().enumerate() {
                    encode_value(&mut b, k, value(fi, p), be);
                }
            }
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
    use crate::pcd::stored;
    use std::path::PathBuf;

    const ALL: [PlyEncoding; 3] = [
        PlyEncoding::Ascii,
        PlyEncoding::BinaryLittleEndian,
        PlyEncoding::BinaryBigEndian,
    ];

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../fixtures/formats")
            .join(name)
    }

    fn sample(n: usize) -> PointSet {
        let xyz = (0..n)
            .map(|i| {
                let t = i as f64;
                [512_000.0 + t * 0.123_456_789, -t * 1.37, (t * 0.77).sin()]
            })
            .collect();
        let mut p = PointSet {
            xyz,
            scalars: Vec::new(),
        };
        let kinds = [
            ("c", ScalarKind::I8, [-128.0, 127.0, 0.0]),
            ("intensity", ScalarKind::U8, [0.0, 255.0, 17.0]),
            ("s", ScalarKind::I16, [-32768.0, 32767.0, -1.0]),
            ("ring", ScalarKind::U16, [0.0, 65535.0, 127.0]),
            (
                "i",
                ScalarKind::I32,
                [-2_147_483_648.0, 2_147_483_647.0, 5.0],
            ),
            ("u", ScalarKind::U32, [0.0, 4_294_967_295.0, 123_456.0]),
            ("class", ScalarKind::F32, [0.1, -1e30, 3.5]),
            (
                "t",
                ScalarKind::F64,
                [1.0 / 3.0, 1.7e9 + 0.123_456_789, -0.0],
            ),
        ];
        for (name, kind, vals) in kinds {
            p.set_scalar(name, kind, (0..n).map(|i| vals[i % 3]).collect());
        }
        p
    }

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

    fn err(bytes: &[u8]) -> String {
        let e = parse_ply(bytes, Path::new("bad/mesh.ply"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("mesh.ply"), "{e}");
        e
    }

    #[test]
    fn round_trips_every_encoding_and_coordinate_kind_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let p = sample(300);
        for encoding in ALL {
            for xyz_kind in [ScalarKind::F32, ScalarKind::F64] {
                let f = dir.path().join(format!("{encoding:?}-{xyz_kind:?}.ply"));
                write_ply(&f, &p, &PlyWriteOptions { encoding, xyz_kind }).unwrap();
                let r = read_ply(&f).unwrap();
                let want = as_stored(&p, xyz_kind);
                assert_eq!(r.len(), want.len());
                for (a, b) in r.xyz.iter().zip(&want.xyz) {
                    assert_eq!(a.map(f64::to_bits), b.map(f64::to_bits));
                }
                for (a, b) in r.scalars.iter().zip(&want.scalars) {
                    assert_eq!((&a.name, a.kind), (&b.name, b.kind));
                    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&a.values), bits(&b.values), "{}", a.name);
                }
                assert_eq!(r.scalars.len(), want.scalars.len());
            }
        }
    }

    /// The chunks of `f`, `rows` at a time, put back together (`None`: not read in chunks).
    fn chunked(f: &Path, rows: usize) -> Option<PointSet> {
        Some(crate::concat(ply_chunks(f, rows).unwrap()?))
    }

    #[test]
    fn chunks_put_together_are_the_whole_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = sample(300);
        p.xyz[17][1] = f64::NAN; // dropped by both
        let mut files = vec![
            fixture("xyzi_binary_big_endian.ply"),
            fixture("vertex_after_face_binary_little_endian.ply"),
        ];
        for encoding in ALL {
            let f = dir.path().join(format!("{encoding:?}.ply"));
            write_ply(
                &f,
                &p,
                &PlyWriteOptions {
                    encoding,
                    xyz_kind: ScalarKind::F32,
                },
            )
            .unwrap();
            files.push(f);
        }
        // No points, one field: a single empty chunk names it.
        let mut empty = PointSet::default();
        empty.set_scalar("intensity", ScalarKind::U8, Vec::new());
        let f = dir.path().join("empty-map.ply");
        write_ply(&f, &empty, &PlyWriteOptions::default()).unwrap();
        files.push(f);
        for f in &files {
            let whole = read_ply(f).unwrap();
            let ascii = std::fs::read(f)
                .unwrap()
                .windows(12)
                .any(|w| w == b"format ascii");
            for rows in [1, 2, 7, 299, 300, 1000] {
                match chunked(f, rows) {
                    Some(c) => {
                        assert!(!ascii);
                        assert_eq!(c.xyz.len(), whole.xyz.len());
                        let bits = |v: &[[f64; 3]]| {
                            v.iter().map(|q| q.map(f64::to_bits)).collect::<Vec<_>>()
                        };
                        assert_eq!(bits(&c.xyz), bits(&whole.xyz), "{} by {rows}", f.display());
                        assert_eq!(c.scalars.len(), whole.scalars.len());
                        for (a, b) in c.scalars.iter().zip(&whole.scalars) {
                            assert_eq!((&a.name, a.kind), (&b.name, b.kind));
                            assert_eq!(a.values.len(), b.values.len());
                            assert!(
                                a.values
                                    .iter()
                                    .zip(&b.values)
                                    .all(|(x, y)| x.to_bits() == y.to_bits())
                            );
                        }
                    }
                    None => assert!(ascii, "{}", f.display()),
                }
            }
        }
        // A file whose data is shorter than its header says fails before any chunk, as
        // read_ply fails.
        let f = dir.path().join("lying.ply");
        std::fs::write(&f, xyz_binary("100", 2, "")).unwrap();
        let want = read_ply(&f).unwrap_err().to_string();
        assert_eq!(ply_chunks(&f, 10).unwrap_err().to_string(), want);
        let f = dir.path().join("empty.ply");
        std::fs::write(&f, b"").unwrap();
        assert!(
            ply_chunks(&f, 10)
                .unwrap_err()
                .to_string()
                .contains("empty")
        );
    }

    #[test]
    fn writer_writes_the_documented_header() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("h.ply");
        let mut p = PointSet {
            xyz: vec![[1.0, 2.0, 3.0]],
            scalars: Vec::new(),
        };
        p.set_scalar("intensity", ScalarKind::U8, vec![9.0]);
        write_ply(&f, &p, &PlyWriteOptions::default()).unwrap();
        let b = std::fs::read(&f).unwrap();
        let want = "ply\nformat binary_little_endian 1.0\ncomment written by lts\nelement vertex 1\n\
                    property float x\nproperty float y\nproperty float z\nproperty uchar intensity\nend_header\n";
        assert_eq!(&b[..want.len()], want.as_bytes());
        assert_eq!(b.len(), want.len() + 13);
        let bad = PlyWriteOptions {
            encoding: PlyEncoding::Ascii,
            xyz_kind: ScalarKind::I32,
        };
        assert!(write_ply(&f, &p, &bad).is_err());
        // Empty sets round trip.
        let empty = PointSet::default();
        write_ply(&f, &empty, &PlyWriteOptions::default()).unwrap();
        assert!(read_ply(&f).unwrap().is_empty());
    }

    #[test]
    fn reads_big_endian_fixture() {
        let p = read_ply(&fixture("xyzi_binary_big_endian.ply")).unwrap();
        assert_eq!(p.xyz, [[1.0, 2.0, 3.0], [-1.5, 0.25, 100.0]]);
        let i = p.scalar("intensity").unwrap();
        assert_eq!(
            (i.kind, i.values.as_slice()),
            (ScalarKind::U8, &[10.0, 255.0][..])
        );
    }

    #[test]
    fn reads_fixture_whose_vertex_element_follows_a_list_element() {
        let p = read_ply(&fixture("vertex_after_face_binary_little_endian.ply")).unwrap();
        assert_eq!(
            p.xyz,
            [[0.5, 1.5, 2.5], [1e6 + 0.125, -2.0, 0.0], [-7.0, 8.0, 9.0]]
        );
        let c = p.scalar("class").unwrap();
        assert_eq!(
            (c.kind, c.values.as_slice()),
            (ScalarKind::I16, &[-3.0, 9.0, 32767.0][..])
        );
        assert_eq!(p.scalars.len(), 1);
    }

    #[test]
    fn reads_ascii_fixture_with_faces() {
        let p = read_ply(&fixture("xyz_faces_ascii.ply")).unwrap();
        assert_eq!(
            p.xyz,
            [
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.5],
                [0.0, 1.0, -0.25]
            ]
        );
        assert_eq!(p.scalar("ring").unwrap().values, [1.0, 2.0, 3.0, 65535.0]);
    }

    #[test]
    fn parses_hand_written_files() {
        // Non-finite points are dropped; type names of both styles; comments and obj_info.
        let a = "ply\r\nformat ascii 1.0\r\ncomment hi\r\nobj_info x\r\nelement vertex 3\r\n\
                 property float64 z\r\nproperty int8 k\r\nproperty double y\r\nproperty float x\r\n\
                 end_header\r\n3 -1 2 1\r\nnan 0 0 0\r\n6 5 inf 4\r\n";
        let p = parse_ply(a.as_bytes(), Path::new("a.ply")).unwrap();
        assert_eq!(p.xyz, [[1.0, 2.0, 3.0]]);
        assert_eq!(p.scalar("k").unwrap().values, [-1.0]);
        // A list property inside the vertex element, binary: skipped correctly.
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\n\
                      property list uchar ushort idx\nproperty float y\nproperty float z\nend_header\n"
            .to_vec();
        for (x, list, y, z) in [
            (1.0f32, &[7u16, 8][..], 2.0f32, 3.0f32),
            (4.0, &[][..], 5.0, 6.0),
        ] {
            b.extend_from_slice(&x.to_le_bytes());
            b.push(list.len() as u8);
            list.iter()
                .for_each(|v| b.extend_from_slice(&v.to_le_bytes()));
            b.extend_from_slice(&y.to_le_bytes());
            b.extend_from_slice(&z.to_le_bytes());
        }
        let p = parse_ply(&b, Path::new("b.ply")).unwrap();
        assert_eq!(p.xyz, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert!(p.scalars.is_empty());
    }

    fn xyz_binary(count: &str, points: usize, extra: &str) -> Vec<u8> {
        let mut b = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {count}\nproperty float x\n\
             property float y\nproperty float z\n{extra}end_header\n"
        )
        .into_bytes();
        for i in 0..points * 3 {
            b.extend_from_slice(&(i as f32).to_le_bytes());
        }
        b
    }

    #[test]
    fn lying_headers_are_errors_naming_sizes() {
        let e = err(&xyz_binary("100", 2, ""));
        assert!(
            e.contains("100 vertex elements") && e.contains("1200") && e.contains("only 24 bytes"),
            "{e}"
        );
        let e = err(&xyz_binary("1000000000000000", 2, ""));
        assert!(e.contains("12000000000000000"), "{e}");
        let e = err(&xyz_binary("18446744073709551615", 2, ""));
        assert!(e.contains("more than 2^64"), "{e}");
        // Faces after the vertices that the data does not hold.
        let e = err(&xyz_binary(
            "2",
            2,
            "element face 5\nproperty list uchar int vertex_indices\n",
        ));
        assert!(
            e.contains("5 face elements") && e.contains("at least 5"),
            "{e}"
        );
        let mut b = xyz_binary(
            "2",
            2,
            "element face 2\nproperty list uchar int vertex_indices\n",
        );
        b.extend_from_slice(&[3, 0, 0, 0, 0, 1, 0]);
        b.extend_from_slice(&[9]);
        let e = err(&b);
        assert!(e.contains("inside face element 0"), "{e}");
        // Ascii with fewer lines than announced.
        let a = "ply\nformat ascii 1.0\nelement vertex 1000000000000\nproperty float x\n\
                 property float y\nproperty float z\nend_header\n1 2 3\n";
        assert!(err(a.as_bytes()).contains("ends at element 1"));
    }

    #[test]
    fn bad_files_are_errors_naming_the_problem() {
        assert!(err(b"").contains("empty"));
        assert!(err(b"\x89PNG\r\n\x1a\n garbage").contains("not a PLY"));
        assert!(err(b"ply\nformat ascii 1.0\nelement vertex 1\n").contains("no end_header"));
        assert!(err(b"ply\nelement vertex 0\nend_header\n").contains("no format"));
        let e = err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n");
        assert!(e.contains("no scalar z property"), "{e}");
        let e = err(b"ply\nformat ascii 1.0\nelement face 1\nproperty float x\nend_header\n1\n");
        assert!(e.contains("no vertex element"), "{e}");
        let e = err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n");
        assert!(e.contains("line 4") && e.contains("\"half\""), "{e}");
        let e = err(b"ply\nformat binary_middle_endian 1.0\nend_header\n");
        assert!(e.contains("binary_middle_endian"), "{e}");
        let e = err(b"ply\nformat ascii 1.0\nproperty float x\nend_header\n");
        assert!(e.contains("before any element"), "{e}");
        let head = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                    property float z\nend_header\n";
        let e = err(format!("{head}1 2 3\n4 x 6\n").as_bytes());
        assert!(e.contains("line 9") && e.contains("\"x\""), "{e}");
        let e = err(format!("{head}1 2 3\n4 5\n").as_bytes());
        assert!(e.contains("line 9") && e.contains("too few"), "{e}");
        let e = err(format!("{head}1 2 3 4\n4 5 6\n").as_bytes());
        assert!(e.contains("line 8") && e.contains("more values"), "{e}");
    }

    #[test]
    fn never_panics_on_truncated_or_corrupted_files() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = sample(10);
        p.scalars.truncate(3);
        for encoding in ALL {
            let f = dir.path().join(format!("{encoding:?}.ply"));
            let options = PlyWriteOptions {
                encoding,
                xyz_kind: ScalarKind::F64,
            };
            write_ply(&f, &p, &options).unwrap();
            let mut good = std::fs::read(&f).unwrap();
            if encoding != PlyEncoding::Ascii {
                // Append a face element with lists, to corrupt list counts too.
                let at = good.windows(11).position(|w| w == b"end_header\n").unwrap();
                good.splice(
                    at..at,
                    b"element face 2\nproperty list uchar int vertex_indices\n"
                        .iter()
                        .copied(),
                );
                good.extend_from_slice(&[1, 0, 0, 0, 0, 2, 1, 0, 0, 0, 2, 0, 0, 0]);
                assert_eq!(parse_ply(&good, &f).unwrap().len(), 10);
            }
            for b in crate::damaged(&good, 1, 3000, 0x2545_f491) {
                let _ = parse_ply(&b, &f);
            }
        }
    }

    #[test]
    fn chunks_agree_with_the_whole_read_on_truncated_and_corrupted_files() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = sample(10);
        p.scalars.truncate(3);
        let f = dir.path().join("good.ply");
        write_ply(&f, &p, &PlyWriteOptions::default()).unwrap();
        let good = std::fs::read(&f).unwrap();
        crate::chunks_agree(
            &dir.path().join("damaged.ply"),
            crate::damaged(&good, 5, 400, 0x2545_f491),
            |f| read_ply(f).map(|s| s.xyz),
            |f| Ok(ply_chunks(f, 3)?.map(|c| Box::new(c) as Box<dyn Iterator<Item = _>>)),
        );
    }

    /// An independent reader for the real files (little-endian, float properties only): the
    /// header's vertex count and property names, and the records decoded by hand.
    fn hand_parse(bytes: &[u8]) -> (usize, Vec<String>, Vec<Vec<f32>>) {
        let end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        let head = std::str::from_utf8(&bytes[..end]).unwrap();
        assert!(head.contains("format binary_little_endian 1.0"));
        let mut count = 0;
        let mut names = Vec::new();
        for line in head.lines() {
            let t: Vec<&str> = line.split(' ').collect();
            match t[..] {
                ["element", "vertex", n] => count = n.parse().unwrap(),
                ["element", ..] => panic!("unexpected element"),
                ["property", "float", name] => names.push(name.to_owned()),
                ["property", ..] => panic!("unexpected property {line}"),
                _ => {}
            }
        }
        let row = 4 * names.len();
        assert_eq!(bytes.len() - end, count * row, "data size");
        let records = bytes[end..]
            .chunks_exact(row)
            .map(|r| {
                r.chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect()
            })
            .collect();
        (count, names, records)
    }

    #[test]
    fn real_ply_files() {
        let Some(dir) = lts_core::testdata::real_data_dir("real_ply_files") else {
            return;
        };
        let files = [
            "semantickitti_frames/seq01_000000.ply",
            "semantickitti_frames/seq01_000001.ply",
            "semantickitti_frames/seq01_000002.ply",
            "semantickitti_frames/demo_000700.ply",
            "semantickitti_frames/demo_000750.ply",
            "av2_sweep_pair/sweep0.ply",
            "av2_sweep_pair/sweep1.ply",
            "small_gicp_pair/source.ply",
            "small_gicp_pair/target.ply",
            "ouster_os1_128_street/frame0.ply",
            "ouster_os1_128_street/frame1.ply",
            "ouster_os1_128_street/frame2.ply",
            "ouster_os1_128_street/slam_map.ply",
        ];
        for name in files {
            let path = dir.join(name);
            let bytes = std::fs::read(&path).unwrap();
            let p = parse_ply(&bytes, &path).unwrap();
            let (count, names, records) = hand_parse(&bytes);
            let pos = |n: &str| names.iter().position(|m| m == n).unwrap();
            let (xi, yi, zi) = (pos("x"), pos("y"), pos("z"));
            let finite: Vec<&Vec<f32>> = records
                .iter()
                .filter(|r| r[xi].is_finite() && r[yi].is_finite() && r[zi].is_finite())
                .collect();
            eprintln!(
                "{name}: header {count} vertices, {} finite, fields {names:?}",
                p.len()
            );
            assert_eq!(p.len(), finite.len(), "{name}");
            let others: Vec<&String> = names
                .iter()
                .filter(|n| !["x", "y", "z"].contains(&n.as_str()))
                .collect();
            assert_eq!(p.scalars.len(), others.len());
            for k in [0, 1, p.len() / 2, p.len() - 1] {
                let r = finite[k];
                let want = [r[xi], r[yi], r[zi]].map(f64::from);
                assert_eq!(p.xyz[k], want, "{name} point {k}");
                for f in &p.scalars {
                    assert_eq!(f.kind, ScalarKind::F32);
                    assert_eq!(
                        f.values[k],
                        f64::from(r[pos(&f.name)]),
                        "{name} {} {k}",
                        f.name
                    );
                }
            }
            let b = lts_core::Aabb::of(p.xyz.iter().copied());
            assert!(
                b.min.iter().chain(&b.max).all(|v| v.abs() < 1000.0),
                "{name} {b:?}"
            );
            assert!(b.max[0] - b.min[0] > 10.0, "{name} {b:?}");
            if name.starts_with("semantickitti") {
                let class = p.scalar("class").unwrap();
                assert!(
                    class
                        .values
                        .iter()
                        .all(|&c| (0.0..=19.0).contains(&c) && c.fract() == 0.0)
                );
            }
            assert_eq!(read_ply(&path).unwrap(), p, "reading twice gives the same");
        }
    }
}
