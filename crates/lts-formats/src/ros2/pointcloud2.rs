//! `sensor_msgs/msg/PointCloud2` to [`Scan`], and [`Scan`]-like points to PointCloud2.
//!
//! A point's field is read at `row * row_step + col * point_step + offset`, in the datatype the
//! field declares, in the byte order of `is_bigendian`. Fields may come in any order, with
//! padding between them (PCL's XYZI points are 32 bytes); organised clouds (`height > 1`) may pad
//! their rows. Points whose x, y or z is not finite (the holes of organised clouds) are dropped.

use lts_core::Scan;

use super::msgs::{Header, PointCloud2, PointField, Time};

/// Names under which a cloud's intensity is looked for, in this order.
pub const INTENSITY_FIELDS: [&str; 3] = ["intensity", "i", "reflectivity"];

/// Why a PointCloud2 cannot be read as a scan.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CloudError {
    /// No field of this name (x, y and z are required).
    #[error("no field {0} (fields: {1})")]
    MissingField(&'static str, String),
    /// A field's datatype is not one of the eight PointField datatypes.
    #[error("field {name} has unknown datatype {datatype}")]
    UnknownDatatype {
        /// The field.
        name: String,
        /// Its datatype.
        datatype: u8,
    },
    /// A field extends past the end of a point.
    #[error("field {name} at offset {offset} ({bytes} bytes) does not fit point_step {point_step}")]
    FieldOutsidePoint {
        /// The field.
        name: String,
        /// Its offset.
        offset: u32,
        /// Its size times its count.
        bytes: u64,
        /// The point size.
        point_step: u32,
    },
    /// A row is shorter than its points.
    #[error("row_step {row_step} is less than width {width} x point_step {point_step}")]
    RowTooShort {
        /// Bytes per row.
        row_step: u32,
        /// Points per row.
        width: u32,
        /// Bytes per point.
        point_step: u32,
    },
    /// The data does not hold all rows.
    #[error("data has {len} bytes, less than height {height} x row_step {row_step}")]
    DataTooShort {
        /// Bytes of data.
        len: usize,
        /// Rows.
        height: u32,
        /// Bytes per row.
        row_step: u32,
    },
    /// The cloud's size does not fit in memory addresses.
    #[error("cloud dimensions {height} x {width} overflow")]
    TooLarge {
        /// Rows.
        height: u32,
        /// Points per row.
        width: u32,
    },
}

#[derive(Debug, Clone, Copy)]
struct Reader {
    offset: usize,
    datatype: u8,
}

impl Reader {
    /// Reads the field of the point that starts at `p` (`p + offset + size <= data.len()` has
    /// been checked by the caller through the layout validation).
    #[inline]
    fn get(&self, point: &[u8], big_endian: bool) -> f64 {
        let b = &point[self.offset..];
        macro_rules! num {
            ($t:ty) => {{
                const N: usize = std::mem::size_of::<$t>();
                let mut a = [0u8; N];
                a.copy_from_slice(&b[..N]);
                if big_endian {
                    <$t>::from_be_bytes(a) as f64
                } else {
                    <$t>::from_le_bytes(a) as f64
                }
            }};
        }
        match self.datatype {
            PointField::INT8 => num!(i8),
            PointField::UINT8 => num!(u8),
            PointField::INT16 => num!(i16),
            PointField::UINT16 => num!(u16),
            PointField::INT32 => num!(i32),
            PointField::UINT32 => num!(u32),
            PointField::FLOAT32 => num!(f32),
            _ => num!(f64),
        }
    }
}

fn field_names(msg: &PointCloud2) -> String {
    let names: Vec<&str> = msg.fields.iter().map(|f| f.name.as_str()).collect();
    names.join(", ")
}

/// Checks that a used field fits a point and returns how to read it.
fn reader_for(f: &PointField, point_step: u32) -> Result<Reader, CloudError> {
    let size =
        PointField::datatype_size(f.datatype).ok_or_else(|| CloudError::UnknownDatatype {
            name: f.name.clone(),
            datatype: f.datatype,
        })?;
    let bytes = size as u64 * u64::from(f.count.max(1));
    if u64::from(f.offset) + bytes > u64::from(point_step) {
        return Err(CloudError::FieldOutsidePoint {
            name: f.name.clone(),
            offset: f.offset,
            bytes,
            point_step,
        });
    }
    Ok(Reader {
        offset: f.offset as usize,
        datatype: f.datatype,
    })
}

/// Checks the layout of a cloud: every field (of a known datatype) within a point, rows long
/// enough for their points, data long enough for its rows.
pub fn validate_layout(msg: &PointCloud2) -> Result<(), CloudError> {
    for f in &msg.fields {
        if PointField::datatype_size(f.datatype).is_some() {
            reader_for(f, msg.point_step)?;
        }
    }
    let row_min = u64::from(msg.width) * u64::from(msg.point_step);
    if msg.height > 0 && u64::from(msg.row_step) < row_min {
        return Err(CloudError::RowTooShort {
            row_step: msg.row_step,
            width: msg.width,
            point_step: msg.point_step,
        });
    }
    let need = u64::from(msg.height) * u64::from(msg.row_step);
    if (msg.data.len() as u64) < need {
        return Err(CloudError::DataTooShort {
            len: msg.data.len(),
            height: msg.height,
            row_step: msg.row_step,
        });
    }
    Ok(())
}

/// Reads a PointCloud2 as a scan: x, y, z (any numeric datatype) and, when present, intensity
/// (a field named `intensity`, `i` or `reflectivity`, any numeric datatype, as `f32`).
///
/// Points with a non-finite coordinate are dropped. `stamp_ns` is the header stamp and
/// `frame_id` the header frame.
pub fn cloud_to_scan(msg: &PointCloud2) -> Result<Scan, CloudError> {
    let find = |name: &'static str| -> Result<Reader, CloudError> {
        let f = msg
            .fields
            .iter()
            .find(|f| f.name == name)
            .ok_or_else(|| CloudError::MissingField(name, field_names(msg)))?;
        reader_for(f, msg.point_step)
    };
    let (x, y, z) = (find("x")?, find("y")?, find("z")?);
    let intensity = INTENSITY_FIELDS
        .iter()
        .find_map(|n| msg.fields.iter().find(|f| f.name == *n))
        .map(|f| reader_for(f, msg.point_step))
        .transpose()?;
    validate_layout(msg)?;

    let (height, width) = (msg.height as usize, msg.width as usize);
    height.checked_mul(width).ok_or(CloudError::TooLarge {
        height: msg.height,
        width: msg.width,
    })?;
    let be = msg.is_bigendian;
    // Most drivers publish little-endian FLOAT32 fields: read those without choosing the
    // datatype at every point.
    let all_f32 = !be
        && [x, y, z]
            .iter()
            .chain(intensity.as_ref())
            .all(|r| r.datatype == PointField::FLOAT32);
    let (points, inten) = if all_f32 {
        read_points(msg, (height, width), [x, y, z], intensity, |r, point| {
            let b = &point[r.offset..r.offset + 4];
            f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        })
    } else {
        read_points(msg, (height, width), [x, y, z], intensity, |r, point| {
            r.get(point, be)
        })
    };
    Ok(Scan {
        stamp_ns: msg.header.stamp.to_ns(),
        frame_id: msg.header.frame_id.clone(),
        points,
        intensity: inten,
    })
}

/// The finite points of a cloud of `height` x `width` (its layout validated), and their
/// intensities, each field read by `get`.
fn read_points(
    msg: &PointCloud2,
    (height, width): (usize, usize),
    [x, y, z]: [Reader; 3],
    intensity: Option<Reader>,
    get: impl Fn(&Reader, &[u8]) -> f64,
) -> (Vec<[f64; 3]>, Option<Vec<f32>>) {
    // The layout checks bound height x width by data.len() / point_step (point_step >= 1 since
    // x fits in it).
    let n = height * width;
    let mut points = Vec::with_capacity(n);
    let mut inten = intensity.map(|_| Vec::with_capacity(n));
    let (row_step, point_step) = (msg.row_step as usize, msg.point_step as usize);
    // Rows of no points may be 0 bytes long, so `height` alone is not bounded by the data: a
    // cloud of 2^32 - 1 empty rows would loop for seconds over nothing.
    let rows = if width == 0 { 0 } else { height };
    for row in 0..rows {
        let row_bytes = &msg.data[row * row_step..row * row_step + width * point_step];
        for point in row_bytes.chunks_exact(point_step) {
            let p = [get(&x, point), get(&y, point), get(&z, point)];
            if !p.iter().all(|v| v.is_finite()) {
                continue;
            }
            points.push(p);
            if let (Some(r), Some(out)) = (intensity.as_ref(), inten.as_mut()) {
                out.push(get(r, point) as f32);
            }
        }
    }
    (points, inten)
}

/// Builds the cloud lts writes: fields x, y, z, intensity as FLOAT32 at offsets 0, 4, 8, 12,
/// point_step 16, one row, little endian, dense. Intensity is 0 where `intensity` is `None`.
///
/// `intensity`, when given, must have one value per point (checked by the caller).
pub fn xyzi_cloud(
    stamp: Time,
    frame_id: &str,
    points: &[[f32; 3]],
    intensity: Option<&[f32]>,
) -> PointCloud2 {
    let mut data = Vec::with_capacity(points.len() * 16);
    for (k, p) in points.iter().enumerate() {
        let i = intensity.and_then(|v| v.get(k)).copied().unwrap_or(0.0);
        for v in [p[0], p[1], p[2], i] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    let width = u32::try_from(points.len()).unwrap_or(u32::MAX);
    PointCloud2 {
        header: Header {
            stamp,
            frame_id: frame_id.to_owned(),
        },
        height: 1,
        width,
        fields: vec![
            PointField::new("x", 0, PointField::FLOAT32),
            PointField::new("y", 4, PointField::FLOAT32),
            PointField::new("z", 8, PointField::FLOAT32),
            PointField::new("intensity", 12, PointField::FLOAT32),
        ],
        is_bigendian: false,
        point_step: 16,
        row_step: width.saturating_mul(16),
        data,
        is_dense: true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::msgs::Ros2Message;

    /// A value to write into a hand-built point.
    #[derive(Clone, Copy)]
    enum V {
        F32(f32),
        F64(f64),
        U16(u16),
        I16(i16),
        U8(u8),
    }

    fn put(buf: &mut [u8], off: usize, v: V, be: bool) {
        macro_rules! w {
            ($x:expr) => {{
                let b = if be {
                    $x.to_be_bytes()
                } else {
                    $x.to_le_bytes()
                };
                buf[off..off + b.len()].copy_from_slice(&b);
            }};
        }
        match v {
            V::F32(x) => w!(x),
            V::F64(x) => w!(x),
            V::U16(x) => w!(x),
            V::I16(x) => w!(x),
            V::U8(x) => w!(x),
        }
    }

    /// A cloud of `height` x `width` points, each given as (offset, value) pairs.
    fn cloud(
        fields: Vec<PointField>,
        point_step: u32,
        row_step: u32,
        height: u32,
        width: u32,
        be: bool,
        points: &[Vec<(usize, V)>],
    ) -> PointCloud2 {
        let mut data = vec![0xAAu8; (row_step * height) as usize];
        for (k, p) in points.iter().enumerate() {
            let (r, c) = (k / width as usize, k % width as usize);
            let base = r * row_step as usize + c * point_step as usize;
            for &(off, v) in p {
                put(&mut data, base + off, v, be);
            }
        }
        PointCloud2 {
            header: Header {
                stamp: Time {
                    sec: 3,
                    nanosec: 500,
                },
                frame_id: "lidar".into(),
            },
            height,
            width,
            fields,
            is_bigendian: be,
            point_step,
            row_step,
            data,
            is_dense: false,
        }
    }

    fn f(name: &str, offset: u32, dt: u8) -> PointField {
        PointField::new(name, offset, dt)
    }

    #[test]
    fn float64_xyz() {
        let c = cloud(
            vec![
                f("x", 0, PointField::FLOAT64),
                f("y", 8, PointField::FLOAT64),
                f("z", 16, PointField::FLOAT64),
            ],
            24,
            48,
            1,
            2,
            false,
            &[
                vec![
                    (0, V::F64(1.0e6 + 0.125)),
                    (8, V::F64(-2.0)),
                    (16, V::F64(3.0)),
                ],
                vec![(0, V::F64(4.0)), (8, V::F64(5.0)), (16, V::F64(6.0))],
            ],
        );
        let s = cloud_to_scan(&c).unwrap();
        assert_eq!(s.points, vec![[1.0e6 + 0.125, -2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(s.intensity, None);
        assert_eq!(s.stamp_ns, 3_000_000_500);
        assert_eq!(s.frame_id, "lidar");
    }

    #[test]
    fn big_endian_and_reversed_field_order() {
        let c = cloud(
            vec![
                f("z", 0, PointField::FLOAT32),
                f("y", 4, PointField::FLOAT32),
                f("x", 8, PointField::FLOAT32),
                f("intensity", 12, PointField::FLOAT32),
            ],
            16,
            32,
            1,
            2,
            true,
            &[
                vec![
                    (0, V::F32(3.0)),
                    (4, V::F32(2.0)),
                    (8, V::F32(1.0)),
                    (12, V::F32(9.5)),
                ],
                vec![
                    (0, V::F32(-3.0)),
                    (4, V::F32(-2.0)),
                    (8, V::F32(-1.0)),
                    (12, V::F32(0.5)),
                ],
            ],
        );
        let s = cloud_to_scan(&c).unwrap();
        assert_eq!(s.points, vec![[1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]]);
        assert_eq!(s.intensity, Some(vec![9.5, 0.5]));
    }

    #[test]
    fn pcl_xyzi_padding() {
        // PCL PointXYZI: x y z, 4 bytes padding, intensity at 16, 12 bytes padding: 32 bytes.
        let c = cloud(
            vec![
                f("x", 0, PointField::FLOAT32),
                f("y", 4, PointField::FLOAT32),
                f("z", 8, PointField::FLOAT32),
                f("intensity", 16, PointField::FLOAT32),
            ],
            32,
            96,
            1,
            3,
            false,
            &[
                vec![
                    (0, V::F32(1.0)),
                    (4, V::F32(2.0)),
                    (8, V::F32(3.0)),
                    (16, V::F32(10.0)),
                ],
                vec![
                    (0, V::F32(4.0)),
                    (4, V::F32(5.0)),
                    (8, V::F32(6.0)),
                    (16, V::F32(20.0)),
                ],
                vec![
                    (0, V::F32(7.0)),
                    (4, V::F32(8.0)),
                    (8, V::F32(9.0)),
                    (16, V::F32(30.0)),
                ],
            ],
        );
        let s = cloud_to_scan(&c).unwrap();
        assert_eq!(s.points.len(), 3);
        assert_eq!(s.points[2], [7.0, 8.0, 9.0]);
        assert_eq!(s.intensity, Some(vec![10.0, 20.0, 30.0]));
    }

    #[test]
    fn organised_with_nan_and_row_padding_and_u16_intensity() {
        // 2 rows x 3 points, point_step 14 (x y z f32 + u16 intensity), row_step 50 (8 padding).
        let fields = vec![
            f("x", 0, PointField::FLOAT32),
            f("y", 4, PointField::FLOAT32),
            f("z", 8, PointField::FLOAT32),
            f("intensity", 12, PointField::UINT16),
        ];
        let nan = f32::NAN;
        let pts: Vec<Vec<(usize, V)>> = (0..6)
            .map(|k| {
                let x = if k == 1 || k == 5 { nan } else { k as f32 };
                let z = if k == 3 { f32::INFINITY } else { 0.5 };
                vec![
                    (0, V::F32(x)),
                    (4, V::F32(-(k as f32))),
                    (8, V::F32(z)),
                    (12, V::U16(60_000 + k as u16)),
                ]
            })
            .collect();
        let c = cloud(fields, 14, 50, 2, 3, false, &pts);
        let s = cloud_to_scan(&c).unwrap();
        assert_eq!(
            s.points,
            vec![[0.0, 0.0, 0.5], [2.0, -2.0, 0.5], [4.0, -4.0, 0.5]]
        );
        assert_eq!(s.intensity, Some(vec![60_000.0, 60_002.0, 60_004.0]));
    }

    #[test]
    fn integer_coordinates_and_other_intensity_names() {
        let c = cloud(
            vec![
                f("x", 0, PointField::INT16),
                f("y", 2, PointField::INT16),
                f("z", 4, PointField::INT16),
                f("reflectivity", 6, PointField::UINT8),
            ],
            8,
            8,
            1,
            1,
            true,
            &[vec![
                (0, V::I16(-7)),
                (2, V::I16(300)),
                (4, V::I16(1)),
                (6, V::U8(200)),
            ]],
        );
        let s = cloud_to_scan(&c).unwrap();
        assert_eq!(s.points, vec![[-7.0, 300.0, 1.0]]);
        assert_eq!(s.intensity, Some(vec![200.0]));
    }

    fn xyz16() -> PointCloud2 {
        xyzi_cloud(
            Time::default(),
            "l",
            &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
            None,
        )
    }

    #[test]
    fn layout_errors_are_clear() {
        let mut c = xyz16();
        c.fields[3].offset = 14;
        let e = cloud_to_scan(&c).unwrap_err().to_string();
        assert_eq!(
            e,
            "field intensity at offset 14 (4 bytes) does not fit point_step 16"
        );

        let mut c = xyz16();
        c.fields[1].count = 4;
        assert!(matches!(
            cloud_to_scan(&c),
            Err(CloudError::FieldOutsidePoint { bytes: 16, .. })
        ));

        let mut c = xyz16();
        c.row_step = 31;
        let e = cloud_to_scan(&c).unwrap_err().to_string();
        assert!(
            e.contains("row_step 31 is less than width 2 x point_step 16"),
            "{e}"
        );

        let mut c = xyz16();
        c.data.truncate(31);
        let e = cloud_to_scan(&c).unwrap_err().to_string();
        assert!(e.contains("data has 31 bytes"), "{e}");

        let mut c = xyz16();
        c.fields.remove(1);
        let e = cloud_to_scan(&c).unwrap_err().to_string();
        assert!(e.starts_with("no field y"), "{e}");

        let mut c = xyz16();
        c.fields[2].datatype = 42;
        assert!(matches!(
            cloud_to_scan(&c),
            Err(CloudError::UnknownDatatype { datatype: 42, .. })
        ));

        let mut c = xyz16();
        c.point_step = 0;
        c.row_step = 0;
        assert!(cloud_to_scan(&c).is_err());

        let mut c = xyz16();
        c.height = u32::MAX;
        c.width = u32::MAX;
        assert!(cloud_to_scan(&c).is_err());
    }

    #[test]
    fn xyzi_cloud_round_trip() {
        let pts = [[1.5f32, -2.0, 3.25], [0.0, 0.0, -1.0]];
        let c = xyzi_cloud(Time { sec: 1, nanosec: 2 }, "os", &pts, Some(&[7.0, 8.0]));
        let c = PointCloud2::from_cdr(&c.to_cdr()).unwrap();
        let s = cloud_to_scan(&c).unwrap();
        assert_eq!(s.points, vec![[1.5, -2.0, 3.25], [0.0, 0.0, -1.0]]);
        assert_eq!(s.intensity, Some(vec![7.0, 8.0]));
        assert_eq!(s.stamp_ns, 1_000_000_002);
        let empty = xyzi_cloud(Time::default(), "os", &[], None);
        assert!(cloud_to_scan(&empty).unwrap().is_empty());
    }
}
