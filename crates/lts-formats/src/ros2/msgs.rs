//! The ROS 2 messages lts reads and writes, with their CDR encoding.
//!
//! Each message implements [`Ros2Message`]: `from_cdr` decodes a whole CDR buffer (header
//! included), `to_cdr` encodes one as little-endian CDR. The field layout follows the `.msg`
//! definitions of ROS 2 (Humble to Jazzy); the `ros2msg` schema texts for the messages lts writes
//! are [`POINTCLOUD2_SCHEMA`] and [`POSE_STAMPED_SCHEMA`].

use lts_core::Pose;

use super::cdr::{CdrReader, CdrResult, CdrWriter};

/// A ROS 2 message with a CDR encoding.
pub trait Ros2Message: Sized {
    /// The ROS 2 type name, e.g. `sensor_msgs/msg/PointCloud2`.
    const TYPE_NAME: &'static str;

    /// Decodes the message's fields from `r`.
    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self>;

    /// Encodes the message's fields into `w`.
    fn encode(&self, w: &mut CdrWriter);

    /// Decodes a whole CDR buffer (encapsulation header included).
    fn from_cdr(bytes: &[u8]) -> CdrResult<Self> {
        let mut r = CdrReader::new(bytes)?;
        Self::decode(&mut r)
    }

    /// Encodes the message as little-endian CDR (encapsulation header included).
    fn to_cdr(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.encode(&mut w);
        w.finish()
    }
}

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the epoch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second, 0 to 999 999 999.
    pub nanosec: u32,
}

impl Time {
    /// The time in nanoseconds: `sec * 1e9 + nanosec`.
    pub fn to_ns(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    /// The time of `ns` nanoseconds; `None` when the seconds do not fit an `int32`.
    pub fn from_ns(ns: i64) -> Option<Self> {
        let sec = i32::try_from(ns.div_euclid(1_000_000_000)).ok()?;
        let nanosec = ns.rem_euclid(1_000_000_000) as u32;
        Some(Self { sec, nanosec })
    }

    /// True for the zero time (what publishers that do not stamp leave).
    pub fn is_zero(&self) -> bool {
        self.sec == 0 && self.nanosec == 0
    }

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        Ok(Self {
            sec: r.read_i32()?,
            nanosec: r.read_u32()?,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        w.write_i32(self.sec);
        w.write_u32(self.nanosec);
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// The frame the data is expressed in.
    pub frame_id: String,
}

impl Ros2Message for Header {
    const TYPE_NAME: &'static str = "std_msgs/msg/Header";

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        Ok(Self {
            stamp: Time::decode(r)?,
            frame_id: r.read_string()?,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        self.stamp.encode(w);
        w.write_string(&self.frame_id);
    }
}

/// `sensor_msgs/msg/PointField`: one field of a [`PointCloud2`] point.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointField {
    /// Field name (`x`, `intensity`...).
    pub name: String,
    /// Byte offset of the field within a point.
    pub offset: u32,
    /// One of the `PointField::INT8..FLOAT64` constants.
    pub datatype: u8,
    /// Number of values of the field.
    pub count: u32,
}

impl PointField {
    /// `int8`.
    pub const INT8: u8 = 1;
    /// `uint8`.
    pub const UINT8: u8 = 2;
    /// `int16`.
    pub const INT16: u8 = 3;
    /// `uint16`.
    pub const UINT16: u8 = 4;
    /// `int32`.
    pub const INT32: u8 = 5;
    /// `uint32`.
    pub const UINT32: u8 = 6;
    /// `float32`.
    pub const FLOAT32: u8 = 7;
    /// `float64`.
    pub const FLOAT64: u8 = 8;

    /// A field with one value.
    pub fn new(name: &str, offset: u32, datatype: u8) -> Self {
        Self {
            name: name.to_owned(),
            offset,
            datatype,
            count: 1,
        }
    }

    /// Size in bytes of one value of `datatype`; `None` for an unknown datatype.
    pub fn datatype_size(datatype: u8) -> Option<usize> {
        match datatype {
            Self::INT8 | Self::UINT8 => Some(1),
            Self::INT16 | Self::UINT16 => Some(2),
            Self::INT32 | Self::UINT32 | Self::FLOAT32 => Some(4),
            Self::FLOAT64 => Some(8),
            _ => None,
        }
    }

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        Ok(Self {
            name: r.read_string()?,
            offset: r.read_u32()?,
            datatype: r.read_u8()?,
            count: r.read_u32()?,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        w.write_string(&self.name);
        w.write_u32(self.offset);
        w.write_u8(self.datatype);
        w.write_u32(self.count);
    }
}

/// `sensor_msgs/msg/PointCloud2`: points as rows of fixed-size binary records.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PointCloud2 {
    /// Stamp and frame.
    pub header: Header,
    /// Number of rows (1 for unorganised clouds).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// Layout of one point.
    pub fields: Vec<PointField>,
    /// Byte order of `data`.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row (at least `width * point_step`).
    pub row_step: u32,
    /// `height * row_step` bytes.
    pub data: Vec<u8>,
    /// True when the cloud holds no invalid point.
    pub is_dense: bool,
}

/// Smallest CDR size of a PointField (string length, offset, datatype, count).
const POINT_FIELD_MIN_BYTES: usize = 13;

impl Ros2Message for PointCloud2 {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/PointCloud2";

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        let header = Header::decode(r)?;
        let height = r.read_u32()?;
        let width = r.read_u32()?;
        let n = r.read_len("PointCloud2.fields", POINT_FIELD_MIN_BYTES)?;
        let mut fields = Vec::with_capacity(n);
        for _ in 0..n {
            fields.push(PointField::decode(r)?);
        }
        Ok(Self {
            header,
            height,
            width,
            fields,
            is_bigendian: r.read_bool()?,
            point_step: r.read_u32()?,
            row_step: r.read_u32()?,
            data: r.read_byte_seq()?.to_vec(),
            is_dense: r.read_bool()?,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        self.header.encode(w);
        w.write_u32(self.height);
        w.write_u32(self.width);
        w.write_len(self.fields.len());
        for f in &self.fields {
            f.encode(w);
        }
        w.write_bool(self.is_bigendian);
        w.write_u32(self.point_step);
        w.write_u32(self.row_step);
        w.write_byte_seq(&self.data);
        w.write_bool(self.is_dense);
    }

    fn to_cdr(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(self.data.len() + 64 + 32 * self.fields.len());
        self.encode(&mut w);
        w.finish()
    }
}

/// `geometry_msgs/msg/Vector3` (also the layout of `geometry_msgs/msg/Point`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

impl Vector3 {
    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        Ok(Self {
            x: r.read_f64()?,
            y: r.read_f64()?,
            z: r.read_f64()?,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        w.write_f64_array(&[self.x, self.y, self.z]);
    }
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

impl Quaternion {
    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        let [x, y, z, w] = r.read_f64_array::<4>()?;
        Ok(Self { x, y, z, w })
    }

    fn encode(&self, w: &mut CdrWriter) {
        w.write_f64_array(&[self.x, self.y, self.z, self.w]);
    }
}

fn to_pose(t: &Vector3, q: &Quaternion) -> Option<Pose> {
    lts_core::pose::pose_from_parts([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])
}

fn from_pose(p: &Pose) -> (Vector3, Quaternion) {
    let t = &p.translation.vector;
    let q = p.rotation.quaternion();
    (
        Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    )
}

/// `geometry_msgs/msg/Pose`: a position and an orientation.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PoseMsg {
    /// Position (`geometry_msgs/Point`).
    pub position: Vector3,
    /// Orientation.
    pub orientation: Quaternion,
}

impl PoseMsg {
    /// The pose as an isometry; `None` when the quaternion is zero or a value is not finite.
    pub fn to_pose(&self) -> Option<Pose> {
        to_pose(&self.position, &self.orientation)
    }

    /// The message of a pose.
    pub fn from_pose(p: &Pose) -> Self {
        let (position, orientation) = from_pose(p);
        Self {
            position,
            orientation,
        }
    }

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        Ok(Self {
            position: Vector3::decode(r)?,
            orientation: Quaternion::decode(r)?,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        self.position.encode(w);
        self.orientation.encode(w);
    }
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseStamped {
    /// Stamp and the fixed frame the pose is expressed in.
    pub header: Header,
    /// The pose.
    pub pose: PoseMsg,
}

impl Ros2Message for PoseStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseStamped";

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        Ok(Self {
            header: Header::decode(r)?,
            pose: PoseMsg::decode(r)?,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        self.header.encode(w);
        self.pose.encode(w);
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseWithCovariance {
    /// The pose.
    pub pose: PoseMsg,
    /// Row-major 6x6 covariance (x, y, z, rotation about x, y, z).
    pub covariance: [f64; 36],
}

impl Default for PoseWithCovariance {
    fn default() -> Self {
        Self {
            pose: PoseMsg::default(),
            covariance: [0.0; 36],
        }
    }
}

/// `geometry_msgs/msg/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Twist {
    /// Linear velocity.
    pub linear: Vector3,
    /// Angular velocity.
    pub angular: Vector3,
}

/// `geometry_msgs/msg/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwistWithCovariance {
    /// The twist.
    pub twist: Twist,
    /// Row-major 6x6 covariance.
    pub covariance: [f64; 36],
}

impl Default for TwistWithCovariance {
    fn default() -> Self {
        Self {
            twist: Twist::default(),
            covariance: [0.0; 36],
        }
    }
}

/// `nav_msgs/msg/Odometry`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Odometry {
    /// Stamp and the fixed frame of the pose.
    pub header: Header,
    /// The moving frame.
    pub child_frame_id: String,
    /// Pose of `child_frame_id` in `header.frame_id`.
    pub pose: PoseWithCovariance,
    /// Velocity, in `child_frame_id`.
    pub twist: TwistWithCovariance,
}

impl Ros2Message for Odometry {
    const TYPE_NAME: &'static str = "nav_msgs/msg/Odometry";

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        let header = Header::decode(r)?;
        let child_frame_id = r.read_string()?;
        let pose = PoseWithCovariance {
            pose: PoseMsg::decode(r)?,
            covariance: r.read_f64_array::<36>()?,
        };
        let twist = TwistWithCovariance {
            twist: Twist {
                linear: Vector3::decode(r)?,
                angular: Vector3::decode(r)?,
            },
            covariance: r.read_f64_array::<36>()?,
        };
        Ok(Self {
            header,
            child_frame_id,
            pose,
            twist,
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        self.header.encode(w);
        w.write_string(&self.child_frame_id);
        self.pose.pose.encode(w);
        w.write_f64_array(&self.pose.covariance);
        self.twist.twist.linear.encode(w);
        self.twist.twist.angular.encode(w);
        w.write_f64_array(&self.twist.covariance);
    }
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TransformMsg {
    /// Translation.
    pub translation: Vector3,
    /// Rotation.
    pub rotation: Quaternion,
}

impl TransformMsg {
    /// The transform as an isometry; `None` when the quaternion is zero or a value is not finite.
    pub fn to_pose(&self) -> Option<Pose> {
        to_pose(&self.translation, &self.rotation)
    }

    /// The message of a transform.
    pub fn from_pose(p: &Pose) -> Self {
        let (translation, rotation) = from_pose(p);
        Self {
            translation,
            rotation,
        }
    }
}

/// `geometry_msgs/msg/TransformStamped`: `header.frame_id` (parent) from `child_frame_id`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TransformStamped {
    /// Stamp and the parent frame.
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// parent_from_child.
    pub transform: TransformMsg,
}

impl Ros2Message for TransformStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/TransformStamped";

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        Ok(Self {
            header: Header::decode(r)?,
            child_frame_id: r.read_string()?,
            transform: TransformMsg {
                translation: Vector3::decode(r)?,
                rotation: Quaternion::decode(r)?,
            },
        })
    }

    fn encode(&self, w: &mut CdrWriter) {
        self.header.encode(w);
        w.write_string(&self.child_frame_id);
        self.transform.translation.encode(w);
        self.transform.rotation.encode(w);
    }
}

/// Smallest CDR size of a TransformStamped (time, two string lengths, 7 float64).
const TRANSFORM_STAMPED_MIN_BYTES: usize = 8 + 4 + 4 + 7 * 8;

/// `tf2_msgs/msg/TFMessage`: what `/tf` and `/tf_static` carry.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

impl Ros2Message for TfMessage {
    const TYPE_NAME: &'static str = "tf2_msgs/msg/TFMessage";

    fn decode(r: &mut CdrReader<'_>) -> CdrResult<Self> {
        let n = r.read_len("TFMessage.transforms", TRANSFORM_STAMPED_MIN_BYTES)?;
        let mut transforms = Vec::with_capacity(n);
        for _ in 0..n {
            transforms.push(TransformStamped::decode(r)?);
        }
        Ok(Self { transforms })
    }

    fn encode(&self, w: &mut CdrWriter) {
        w.write_len(self.transforms.len());
        for t in &self.transforms {
            t.encode(w);
        }
    }
}

/// True when `schema_name` names the ROS 2 type `type_name` (`pkg/msg/Type`), also accepting
/// the short form `pkg/Type`.
pub fn is_type(schema_name: &str, type_name: &str) -> bool {
    if schema_name == type_name {
        return true;
    }
    match (schema_name.split_once('/'), type_name.split_once("/msg/")) {
        (Some((pkg, ty)), Some((tpkg, tty))) => pkg == tpkg && ty == tty,
        _ => false,
    }
}

/// `ros2msg` schema text of `sensor_msgs/msg/PointCloud2`, with its dependencies, in the form
/// ROS 2 recorders write it (type names fully qualified, one `MSG:` block per dependency).
pub const POINTCLOUD2_SCHEMA: &str = concat!(
    "std_msgs/Header header\n",
    "uint32 height\n",
    "uint32 width\n",
    "sensor_msgs/PointField[] fields\n",
    "bool is_bigendian\n",
    "uint32 point_step\n",
    "uint32 row_step\n",
    "uint8[] data\n",
    "bool is_dense\n",
    "================================================================================\n",
    "MSG: std_msgs/Header\n",
    "builtin_interfaces/Time stamp\n",
    "string frame_id\n",
    "================================================================================\n",
    "MSG: builtin_interfaces/Time\n",
    "int32 sec\n",
    "uint32 nanosec\n",
    "================================================================================\n",
    "MSG: sensor_msgs/PointField\n",
    "uint8 INT8    = 1\n",
    "uint8 UINT8   = 2\n",
    "uint8 INT16   = 3\n",
    "uint8 UINT16  = 4\n",
    "uint8 INT32   = 5\n",
    "uint8 UINT32  = 6\n",
    "uint8 FLOAT32 = 7\n",
    "uint8 FLOAT64 = 8\n",
    "string name\n",
    "uint32 offset\n",
    "uint8  datatype\n",
    "uint32 count\n",
);

/// `ros2msg` schema text of `geometry_msgs/msg/PoseStamped`, with its dependencies.
pub const POSE_STAMPED_SCHEMA: &str = concat!(
    "std_msgs/Header header\n",
    "geometry_msgs/Pose pose\n",
    "================================================================================\n",
    "MSG: std_msgs/Header\n",
    "builtin_interfaces/Time stamp\n",
    "string frame_id\n",
    "================================================================================\n",
    "MSG: builtin_interfaces/Time\n",
    "int32 sec\n",
    "uint32 nanosec\n",
    "================================================================================\n",
    "MSG: geometry_msgs/Pose\n",
    "geometry_msgs/Point position\n",
    "geometry_msgs/Quaternion orientation\n",
    "================================================================================\n",
    "MSG: geometry_msgs/Point\n",
    "float64 x\n",
    "float64 y\n",
    "float64 z\n",
    "================================================================================\n",
    "MSG: geometry_msgs/Quaternion\n",
    "float64 x 0\n",
    "float64 y 0\n",
    "float64 z 0\n",
    "float64 w 1\n",
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::cdr::CdrError;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    const SEPARATOR: &str =
        "================================================================================\n";

    const HEADER_DEF: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
    const TIME_DEF: &str = "int32 sec\nuint32 nanosec\n";

    #[test]
    fn schemas_hold_their_dependencies() {
        for (schema, deps) in [
            (
                POINTCLOUD2_SCHEMA,
                &[
                    "std_msgs/Header",
                    "builtin_interfaces/Time",
                    "sensor_msgs/PointField",
                ][..],
            ),
            (
                POSE_STAMPED_SCHEMA,
                &[
                    "std_msgs/Header",
                    "builtin_interfaces/Time",
                    "geometry_msgs/Pose",
                    "geometry_msgs/Point",
                    "geometry_msgs/Quaternion",
                ][..],
            ),
        ] {
            let blocks: Vec<&str> = schema.split(SEPARATOR).collect();
            assert_eq!(blocks.len(), deps.len() + 1);
            for (b, d) in blocks[1..].iter().zip(deps) {
                assert!(b.starts_with(&format!("MSG: {d}\n")), "{b}");
            }
        }
        assert!(POINTCLOUD2_SCHEMA.contains(HEADER_DEF) && POINTCLOUD2_SCHEMA.contains(TIME_DEF));
    }

    #[test]
    fn header_big_endian() {
        // sec = 5, nanosec = 7, frame_id = "map", big-endian CDR as a hand-made buffer.
        let mut b = vec![0x00, 0x00, 0x00, 0x00];
        b.extend_from_slice(&5i32.to_be_bytes());
        b.extend_from_slice(&7u32.to_be_bytes());
        b.extend_from_slice(&4u32.to_be_bytes());
        b.extend_from_slice(b"map\0");
        let h = Header::from_cdr(&b).unwrap();
        assert_eq!(h.stamp, Time { sec: 5, nanosec: 7 });
        assert_eq!(h.frame_id, "map");
        assert_eq!(h.stamp.to_ns(), 5_000_000_007);
    }

    #[test]
    fn time_from_ns() {
        let t = Time::from_ns(1_700_000_000_123_456_789).unwrap();
        assert_eq!((t.sec, t.nanosec), (1_700_000_000, 123_456_789));
        assert_eq!(t.to_ns(), 1_700_000_000_123_456_789);
        let t = Time::from_ns(-1).unwrap();
        assert_eq!((t.sec, t.nanosec), (-1, 999_999_999));
        assert_eq!(t.to_ns(), -1);
        assert!(Time::from_ns(i64::MAX).is_none());
    }

    fn header(frame: &str) -> Header {
        Header {
            stamp: Time {
                sec: 12,
                nanosec: 345,
            },
            frame_id: frame.into(),
        }
    }

    #[test]
    fn messages_round_trip() {
        let cloud = PointCloud2 {
            header: header("velodyne"),
            height: 1,
            width: 2,
            fields: vec![
                PointField::new("x", 0, PointField::FLOAT32),
                PointField::new("y", 4, PointField::FLOAT32),
            ],
            is_bigendian: false,
            point_step: 8,
            row_step: 16,
            data: (0..16).collect(),
            is_dense: true,
        };
        assert_eq!(PointCloud2::from_cdr(&cloud.to_cdr()).unwrap(), cloud);

        let pose = PoseStamped {
            header: header("map"),
            pose: PoseMsg {
                position: Vector3 {
                    x: 1.0,
                    y: 2.0,
                    z: 3.0,
                },
                orientation: Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.6,
                    w: 0.8,
                },
            },
        };
        assert_eq!(PoseStamped::from_cdr(&pose.to_cdr()).unwrap(), pose);

        let mut odom = Odometry {
            header: header("odom"),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        odom.pose.pose = pose.pose;
        odom.pose.covariance[7] = 0.5;
        odom.twist.twist.angular.z = 0.25;
        odom.twist.covariance[35] = 2.0;
        assert_eq!(Odometry::from_cdr(&odom.to_cdr()).unwrap(), odom);

        let tf = TfMessage {
            transforms: vec![
                TransformStamped {
                    header: header("odom"),
                    child_frame_id: "base_link".into(),
                    transform: TransformMsg {
                        translation: Vector3 {
                            x: 1.0,
                            y: 0.0,
                            z: 0.0,
                        },
                        rotation: Quaternion::default(),
                    },
                },
                TransformStamped {
                    header: header("base_link"),
                    child_frame_id: "lidar".into(),
                    transform: TransformMsg::default(),
                },
            ],
        };
        assert_eq!(TfMessage::from_cdr(&tf.to_cdr()).unwrap(), tf);
    }

    #[test]
    fn truncated_messages_are_errors() {
        let pose = PoseStamped {
            header: header("map"),
            pose: PoseMsg::default(),
        };
        let b = pose.to_cdr();
        for n in 0..b.len() {
            assert!(PoseStamped::from_cdr(&b[..n]).is_err(), "{n}");
        }
        let mut b = vec![0, 1, 0, 0];
        b.extend_from_slice(&(1u32 << 31).to_le_bytes());
        assert!(matches!(
            TfMessage::from_cdr(&b),
            Err(CdrError::LengthTooLarge { .. })
        ));
    }

    #[test]
    fn type_names() {
        assert!(is_type(
            "sensor_msgs/msg/PointCloud2",
            PointCloud2::TYPE_NAME
        ));
        assert!(is_type("sensor_msgs/PointCloud2", PointCloud2::TYPE_NAME));
        assert!(!is_type(
            "sensor_msgs/msg/PointCloud",
            PointCloud2::TYPE_NAME
        ));
        assert!(!is_type("other/PointCloud2", PointCloud2::TYPE_NAME));
    }

    #[test]
    fn pose_conversion() {
        let p = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 0.5),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
        );
        let back = PoseMsg::from_pose(&p).to_pose().unwrap();
        assert!((back.to_homogeneous() - p.to_homogeneous()).norm() < 1e-12);
        let zero = PoseMsg {
            position: Vector3::default(),
            orientation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 0.0,
            },
        };
        assert!(zero.to_pose().is_none());
    }
}
