//! ROS 2 messages as recordings hold them: CDR encoding, the message types lts reads, PointCloud2
//! decoding into [`lts_core::Scan`], and a transform buffer for `/tf`.
//!
//! - [`cdr`]: plain CDR reader (bounds-checked, never panics) and little-endian writer.
//! - [`msgs`]: `std_msgs/Header`, `sensor_msgs/PointCloud2`, `geometry_msgs/PoseStamped`,
//!   `nav_msgs/Odometry`, `tf2_msgs/TFMessage`, and `ros2msg` schema texts.
//! - [`pointcloud2`]: [`cloud_to_scan`], honouring field layout, datatypes, byte order and
//!   organised clouds.
//! - [`tf`]: [`TfBuffer`], target_from_source lookups through static and interpolated edges.

pub mod cdr;
pub mod msgs;
pub mod pointcloud2;
pub mod tf;

pub use cdr::{CdrError, CdrReader, CdrWriter};
pub use msgs::{
    Header, Odometry, POINTCLOUD2_SCHEMA, POSE_STAMPED_SCHEMA, PointCloud2, PointField, PoseMsg,
    PoseStamped, Ros2Message, TfMessage, Time, TransformMsg, TransformStamped,
};
pub use pointcloud2::{CloudError, cloud_to_scan};
pub use tf::{TfBuffer, TfBufferBuilder};
