//! ROS 2 recordings in MCAP files: listing topics, reading poses, transforms and point clouds,
//! and writing clouds and poses that ROS 2 tools, Foxglove and the Rerun viewer read.
//!
//! Files are memory-mapped and read by a bounds-checked record reader of this crate (`read.rs`;
//! the `mcap` crate's readers trust lengths read from the file); zstd and lz4 chunks are
//! decompressed one at a time, checked against their announced size and CRC. Clouds are
//! streamed: one message is decoded at a time, in place, so memory stays at one decompressed
//! chunk plus one cloud. Only the `cdr` message encoding is read. Recordings are written with
//! the `mcap` crate.
//!
//! Written files are deterministic (same calls, same bytes), zstd-compressed in chunks, with a
//! summary, and appear atomically: they are written under a temporary name beside the target,
//! fsynced, and renamed by [`McapRos2Writer::finish`].

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use lts_core::{Pose, Scan, StampedPose};
use mcap::records::MessageHeader;
use memmap2::Mmap;

use crate::ros2::msgs::{self, Ros2Message};
use crate::ros2::pointcloud2::xyzi_cloud;
use crate::ros2::{
    Odometry, POINTCLOUD2_SCHEMA, POSE_STAMPED_SCHEMA, PointCloud2, PoseMsg, PoseStamped, TfBuffer,
    TfMessage, Time, cloud_to_scan,
};
use crate::{FormatError, Result};

/// One topic of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic name (`/lidar/points`).
    pub name: String,
    /// Schema name (`sensor_msgs/msg/PointCloud2`); empty for a channel without schema.
    pub schema_name: String,
    /// Message encoding (`cdr` for ROS 2).
    pub message_encoding: String,
    /// Number of messages on the topic.
    pub message_count: u64,
}

/// A channel as lts needs it.
#[derive(Debug, Clone)]
struct ChannelInfo {
    topic: String,
    schema_name: String,
    message_encoding: String,
    metadata: BTreeMap<String, String>,
    message_count: u64,
}

/// A pose topic read whole.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseSeries {
    /// The topic.
    pub topic: String,
    /// The fixed frame (header frame of the first message).
    pub frame_id: String,
    /// The moving frame: `child_frame_id` of Odometry; empty for PoseStamped, which has none.
    pub child_frame_id: String,
    /// frame_from_child per message, in file order.
    pub poses: Vec<StampedPose>,
}

/// One decoded PointCloud2 message.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudMessage {
    /// The points; `stamp_ns` is the header stamp, or the log time when the header stamp is 0.
    pub scan: Scan,
    /// The message's log time, nanoseconds.
    pub log_time_ns: i64,
    /// Size of the serialised message (CDR bytes) in the recording.
    pub data_bytes: u64,
    /// Index of the message on its topic, from 0.
    pub index: u64,
}

/// The bytes of a recording: memory-mapped from a file, or owned.
enum Data {
    Mapped(Mmap),
    Owned(Vec<u8>),
}

impl Data {
    fn bytes(&self) -> &[u8] {
        match self {
            Data::Mapped(m) => m,
            Data::Owned(v) => v,
        }
    }
}

/// An MCAP file, memory-mapped (or held in memory, see [`McapFile::from_bytes`]).
///
/// Reading never trusts the file: every record, string and chunk length is checked against the
/// bytes that follow it before anything is sliced or allocated (see `read.rs`), so a corrupt or
/// hostile recording gives an error naming the file, never a panic or an allocation of a claimed
/// size.
pub struct McapFile {
    path: PathBuf,
    data: Data,
    summary: Option<read::Summary>,
}

impl fmt::Debug for McapFile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("McapFile")
            .field("path", &self.path)
            .field("size_bytes", &self.data.bytes().len())
            .field("has_summary", &self.summary.is_some())
            .finish()
    }
}

fn ns_of(t: u64) -> i64 {
    i64::try_from(t).unwrap_or(i64::MAX)
}

fn is_static_channel(topic: &str, metadata: &BTreeMap<String, String>) -> bool {
    if topic == "/tf_static" || topic == "tf_static" {
        return true;
    }
    metadata.iter().any(|(k, v)| {
        let (k, v) = (k.to_ascii_lowercase(), v.to_ascii_lowercase());
        match k.as_str() {
            "latching" | "latched" => v == "1" || v == "true",
            "durability" => v.contains("transient_local") || v.trim() == "1",
            "offered_qos_profiles" => {
                v.contains("transient_local")
                    || v.lines().any(|l| {
                        let l = l.trim().trim_start_matches("- ");
                        l == "durability: 1"
                    })
            }
            _ => false,
        }
    })
}

impl McapFile {
    /// Opens and maps `path`; an empty or non-MCAP file is an error naming it.
    ///
    /// A file without a (readable) summary opens: its topics are found by scanning, and a
    /// truncated file reports an error where its data stops.
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| FormatError::io(path, e))?;
        let len = file.metadata().map_err(|e| FormatError::io(path, e))?.len();
        if len == 0 {
            return Err(FormatError::invalid(
                path,
                "empty file, not an MCAP recording",
            ));
        }
        if len < read::MAGIC.len() as u64 {
            return Err(FormatError::invalid(
                path,
                format!("not an MCAP file: {len} bytes, shorter than the MCAP magic"),
            ));
        }
        let map = crate::map_file(&file).map_err(|e| FormatError::io(path, e))?;
        Self::from_data(Data::Mapped(map), path)
    }

    /// A recording held in memory (fuzzing, tests, data that is not a file); `path` only names
    /// it in errors. Checks the same as [`McapFile::open`].
    pub fn from_bytes(bytes: Vec<u8>, path: &Path) -> Result<Self> {
        if bytes.is_empty() {
            return Err(FormatError::invalid(
                path,
                "empty file, not an MCAP recording",
            ));
        }
        Self::from_data(Data::Owned(bytes), path)
    }

    fn from_data(data: Data, path: &Path) -> Result<Self> {
        let bytes = data.bytes();
        if !bytes.starts_with(read::MAGIC) {
            let message = if bytes.len() < read::MAGIC.len() {
                format!(
                    "not an MCAP file: {} bytes, shorter than the MCAP magic",
                    bytes.len()
                )
            } else {
                "not an MCAP file (it does not start with the MCAP magic bytes)".to_owned()
            };
            return Err(FormatError::invalid(path, message));
        }
        let summary = match read::read_summary(bytes) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(
                    path = %path.display(),
                    error = %e,
                    "MCAP summary unreadable (truncated or corrupt file?); scanning instead"
                );
                None
            }
        };
        Ok(Self {
            path: path.to_path_buf(),
            data,
            summary,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file in bytes.
    pub fn size_bytes(&self) -> u64 {
        self.data.bytes().len() as u64
    }

    /// True when the file has a summary section (else topics are found by scanning).
    pub fn has_summary(&self) -> bool {
        self.summary.is_some()
    }

    fn corrupt(&self, e: impl fmt::Display, context: &str) -> FormatError {
        FormatError::invalid(
            &self.path,
            format!("corrupt or truncated MCAP {context}: {e}"),
        )
    }

    fn channel_info(registry: &read::Registry, c: &read::ChannelRec, count: u64) -> ChannelInfo {
        ChannelInfo {
            topic: c.topic.clone(),
            schema_name: registry.schema_name(c).to_owned(),
            message_encoding: c.message_encoding.clone(),
            metadata: c.metadata.clone(),
            message_count: count,
        }
    }

    /// Channels by id, from the summary when it has statistics, else by scanning the file.
    fn channels(&self) -> Result<BTreeMap<u16, ChannelInfo>> {
        if let Some(s) = &self.summary
            && let Some(counts) = &s.message_counts
        {
            return Ok(s
                .registry
                .channels
                .iter()
                .map(|(&id, c)| {
                    let n = counts.get(&id).copied().unwrap_or(0);
                    (id, Self::channel_info(&s.registry, c, n))
                })
                .collect());
        }
        self.scan_channels()
    }

    fn scan_channels(&self) -> Result<BTreeMap<u16, ChannelInfo>> {
        let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
        let mut total = 0u64;
        let mut reader =
            read::DataReader::new(self.data.bytes()).map_err(|e| self.corrupt(e, "at start"))?;
        while let Some(m) = reader.next_message() {
            let m = m.map_err(|e| self.corrupt(e, &format!("after {total} messages")))?;
            *counts.entry(m.channel.id).or_insert(0) += 1;
            total += 1;
        }
        let registry = reader.registry();
        Ok(registry
            .channels
            .iter()
            .map(|(&id, c)| {
                let n = counts.get(&id).copied().unwrap_or(0);
                (id, Self::channel_info(registry, c, n))
            })
            .collect())
    }

    /// The topics, sorted by name; channels sharing a topic, schema and encoding are merged.
    pub fn topics(&self) -> Result<Vec<TopicInfo>> {
        let mut merged: BTreeMap<(String, String, String), u64> = BTreeMap::new();
        for c in self.channels()?.into_values() {
            let n = merged
                .entry((c.topic, c.schema_name, c.message_encoding))
                .or_insert(0);
            *n = n.saturating_add(c.message_count);
        }
        Ok(merged
            .into_iter()
            .map(
                |((name, schema_name, message_encoding), message_count)| TopicInfo {
                    name,
                    schema_name,
                    message_encoding,
                    message_count,
                },
            )
            .collect())
    }

    /// The channels of `topic`, checked to be CDR with one of the `expected` schemas; returns
    /// the schema name and the message count.
    fn topic_of(&self, topic: &str, expected: &[&str]) -> Result<(String, u64)> {
        let chans: Vec<ChannelInfo> = self
            .channels()?
            .into_values()
            .filter(|c| c.topic == topic)
            .collect();
        let Some(first) = chans.first() else {
            let all: BTreeSet<String> = self.channels()?.into_values().map(|c| c.topic).collect();
            let all: Vec<String> = all.into_iter().collect();
            return Err(FormatError::invalid(
                &self.path,
                format!("no topic {topic} (topics: {})", all.join(", ")),
            ));
        };
        let mut count = 0u64;
        for c in &chans {
            if c.message_encoding != "cdr" {
                return Err(FormatError::unsupported(
                    &self.path,
                    format!(
                        "topic {topic} has message encoding {:?}; only cdr (ROS 2) is read",
                        c.message_encoding
                    ),
                ));
            }
            if !expected.iter().any(|t| msgs::is_type(&c.schema_name, t)) {
                return Err(FormatError::unsupported(
                    &self.path,
                    format!(
                        "topic {topic} has schema {:?}, expected {}",
                        c.schema_name,
                        expected.join(" or ")
                    ),
                ));
            }
            count = count.saturating_add(c.message_count);
        }
        Ok((first.schema_name.clone(), count))
    }

    /// Messages of `topic` in file order, each with its index on the topic.
    fn messages<'a>(&'a self, topic: &str) -> Result<TopicMessages<'a>> {
        let reader =
            read::DataReader::new(self.data.bytes()).map_err(|e| self.corrupt(e, "at start"))?;
        Ok(TopicMessages {
            file: self,
            reader,
            topic: topic.to_owned(),
            index: 0,
        })
    }

    fn bad_message(&self, index: u64, topic: &str, e: impl fmt::Display) -> FormatError {
        FormatError::invalid(&self.path, format!("message {index} on {topic}: {e}"))
    }

    /// Reads a pose topic of `geometry_msgs/msg/PoseStamped` or `nav_msgs/msg/Odometry`.
    ///
    /// A message's stamp is its header stamp, or its log time when the header stamp is 0. An
    /// empty topic, a message that does not decode or a pose with an invalid rotation is an
    /// error.
    pub fn read_poses(&self, topic: &str) -> Result<PoseSeries> {
        let (schema, _) = self.topic_of(topic, &[PoseStamped::TYPE_NAME, Odometry::TYPE_NAME])?;
        let odom = msgs::is_type(&schema, Odometry::TYPE_NAME);
        let mut series = PoseSeries {
            topic: topic.to_owned(),
            frame_id: String::new(),
            child_frame_id: String::new(),
            poses: Vec::new(),
        };
        let mut messages = self.messages(topic)?;
        while let Some(r) = messages.next_with(|i, m| {
            let (header, child, pose): (msgs::Header, String, PoseMsg) = if odom {
                let o = Odometry::from_cdr(m.data).map_err(|e| self.bad_message(i, topic, e))?;
                (o.header, o.child_frame_id, o.pose.pose)
            } else {
                let p = PoseStamped::from_cdr(m.data).map_err(|e| self.bad_message(i, topic, e))?;
                (p.header, String::new(), p.pose)
            };
            let pose = pose.to_pose().ok_or_else(|| {
                self.bad_message(
                    i,
                    topic,
                    "pose has a zero or non-finite quaternion or position",
                )
            })?;
            let stamp_ns = if header.stamp.is_zero() {
                ns_of(m.log_time)
            } else {
                header.stamp.to_ns()
            };
            Ok((i, header.frame_id, child, StampedPose { stamp_ns, pose }))
        }) {
            let (i, frame_id, child, pose) = r?;
            if i == 0 {
                series.frame_id = frame_id;
                series.child_frame_id = child;
            }
            series.poses.push(pose);
        }
        if series.poses.is_empty() {
            return Err(FormatError::invalid(
                &self.path,
                format!("pose topic {topic} has no messages"),
            ));
        }
        Ok(series)
    }

    /// A transform buffer from every `tf2_msgs/msg/TFMessage` topic.
    ///
    /// `/tf_static`, and channels whose metadata says transient-local durability or latching,
    /// are static; others dynamic. A file without transforms gives an empty buffer.
    pub fn read_tf(&self) -> Result<TfBuffer> {
        let mut topics: BTreeMap<String, bool> = BTreeMap::new();
        for c in self.channels()?.into_values() {
            if msgs::is_type(&c.schema_name, TfMessage::TYPE_NAME) {
                let st = is_static_channel(&c.topic, &c.metadata);
                let e = topics.entry(c.topic.clone()).or_insert(st);
                *e |= st;
            }
        }
        let mut b = TfBuffer::builder();
        for (topic, is_static) in &topics {
            self.topic_of(topic, &[TfMessage::TYPE_NAME])?;
            let mut messages = self.messages(topic)?;
            while let Some(r) = messages.next_with(|i, m| {
                TfMessage::from_cdr(m.data).map_err(|e| self.bad_message(i, topic, e))
            }) {
                b.add_message(&r?, *is_static);
            }
        }
        if b.skipped() > 0 {
            tracing::warn!(
                path = %self.path.display(),
                skipped = b.skipped(),
                "transforms with an invalid rotation or frame names skipped"
            );
        }
        Ok(b.build())
    }

    /// Streams the clouds of a `sensor_msgs/msg/PointCloud2` topic, one decoded at a time.
    ///
    /// The topic is checked first (it exists, is CDR, has the PointCloud2 schema). Each item is
    /// a cloud or the error of that message (which names its index and the topic); after an
    /// error in the file itself (truncation, bad chunk) the iterator ends.
    pub fn clouds<'a>(
        &'a self,
        topic: &str,
    ) -> Result<impl Iterator<Item = Result<CloudMessage>> + 'a> {
        self.topic_of(topic, &[PointCloud2::TYPE_NAME])?;
        let topic_name = topic.to_owned();
        let mut messages = self.messages(topic)?;
        Ok(std::iter::from_fn(move || {
            messages.next_with(|index, m| {
                let cloud = PointCloud2::from_cdr(m.data)
                    .map_err(|e| self.bad_message(index, &topic_name, e))?;
                let mut scan =
                    cloud_to_scan(&cloud).map_err(|e| self.bad_message(index, &topic_name, e))?;
                let log_time_ns = ns_of(m.log_time);
                if cloud.header.stamp.is_zero() {
                    scan.stamp_ns = log_time_ns;
                }
                Ok(CloudMessage {
                    scan,
                    log_time_ns,
                    data_bytes: m.data.len() as u64,
                    index,
                })
            })
        }))
    }
}

/// Messages of one topic, in file order, each decoded in place (no copy of its bytes).
struct TopicMessages<'a> {
    file: &'a McapFile,
    reader: read::DataReader<'a>,
    topic: String,
    index: u64,
}

impl TopicMessages<'_> {
    /// Applies `f` to the next message of the topic (with its index on the topic); `None` after
    /// the last one, or after an error in the file itself (which is returned once).
    fn next_with<T>(
        &mut self,
        f: impl FnOnce(u64, &read::MessageRec<'_>) -> Result<T>,
    ) -> Option<Result<T>> {
        loop {
            match self.reader.next_message()? {
                Err(e) => {
                    let ctx = format!("while reading message {} on {}", self.index, self.topic);
                    return Some(Err(self.file.corrupt(e, &ctx)));
                }
                Ok(m) if m.channel.topic == self.topic => {
                    let i = self.index;
                    self.index += 1;
                    return Some(f(i, &m));
                }
                Ok(_) => {}
            }
        }
    }
}

/// The message types [`McapRos2Writer`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Ros2Kind {
    /// `sensor_msgs/msg/PointCloud2`.
    PointCloud2,
    /// `geometry_msgs/msg/PoseStamped`.
    PoseStamped,
}

impl Ros2Kind {
    /// The ROS 2 type name.
    pub fn schema_name(self) -> &'static str {
        match self {
            Ros2Kind::PointCloud2 => PointCloud2::TYPE_NAME,
            Ros2Kind::PoseStamped => PoseStamped::TYPE_NAME,
        }
    }

    /// The `ros2msg` schema text.
    pub fn schema_text(self) -> &'static str {
        match self {
            Ros2Kind::PointCloud2 => POINTCLOUD2_SCHEMA,
            Ros2Kind::PoseStamped => POSE_STAMPED_SCHEMA,
        }
    }
}

/// Writes ROS 2 clouds and poses to an MCAP file (see the module documentation).
pub struct McapRos2Writer {
    path: PathBuf,
    tmp: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    /// channel id -> (kind, next sequence number)
    channels: BTreeMap<u16, (Ros2Kind, u32)>,
}

impl fmt::Debug for McapRos2Writer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("McapRos2Writer")
            .field("path", &self.path)
            .field("channels", &self.channels)
            .finish()
    }
}

impl McapRos2Writer {
    /// Starts writing `path` (under a temporary name beside it until [`McapRos2Writer::finish`]).
    pub fn create(path: &Path) -> Result<Self> {
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = path
            .file_name()
            .ok_or_else(|| FormatError::invalid(path, "output path has no file name"))?;
        let tmp = dir.join(format!(
            ".{}.tmp-{}",
            name.to_string_lossy(),
            std::process::id()
        ));
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .map_err(|e| FormatError::io(path, e))?;
        let options = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("lts-formats/", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            // One thread: multi-threaded zstd output depends on the worker count.
            .compression_threads(0);
        let writer = options
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| {
                let _ = fs::remove_file(&tmp);
                FormatError::invalid(path, format!("cannot start MCAP: {e}"))
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            tmp,
            writer: Some(writer),
            channels: BTreeMap::new(),
        })
    }

    fn mcap_err(&self, what: &str, e: mcap::McapError) -> FormatError {
        match e {
            mcap::McapError::Io(io) => FormatError::io(&self.path, io),
            e => FormatError::invalid(&self.path, format!("{what}: {e}")),
        }
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>> {
        match self.writer.as_mut() {
            Some(w) => Ok(w),
            None => Err(FormatError::invalid(&self.path, "writer already finished")),
        }
    }

    /// Adds a channel for `topic` carrying `kind` (schema and `cdr` encoding); returns its id.
    pub fn add_channel(&mut self, topic: &str, kind: Ros2Kind) -> Result<u16> {
        if topic.is_empty() {
            return Err(FormatError::invalid(&self.path, "empty topic name"));
        }
        let w = self.writer()?;
        let schema = w
            .add_schema(kind.schema_name(), "ros2msg", kind.schema_text().as_bytes())
            .and_then(|sid| w.add_channel(sid, topic, "cdr", &BTreeMap::new()));
        let id = schema.map_err(|e| self.mcap_err(&format!("adding channel {topic}"), e))?;
        self.channels.entry(id).or_insert((kind, 0));
        Ok(id)
    }

    fn check_channel(&self, channel: u16, kind: Option<Ros2Kind>) -> Result<()> {
        match self.channels.get(&channel) {
            None => Err(FormatError::invalid(
                &self.path,
                format!("no channel {channel} (add it with add_channel)"),
            )),
            Some((k, _)) if kind.is_some_and(|want| want != *k) => Err(FormatError::invalid(
                &self.path,
                format!(
                    "channel {channel} carries {}, not {kind:?}",
                    k.schema_name()
                ),
            )),
            Some(_) => Ok(()),
        }
    }

    fn time_of(&self, stamp_ns: i64) -> Result<(Time, u64)> {
        let t = Time::from_ns(stamp_ns)
            .filter(|_| stamp_ns >= 0)
            .ok_or_else(|| {
                FormatError::invalid(
                    &self.path,
                    format!(
                        "stamp {stamp_ns} ns is before 1970 or past the int32 seconds of ROS 2"
                    ),
                )
            })?;
        Ok((t, stamp_ns as u64))
    }

    fn put(&mut self, channel: u16, log_time: u64, data: &[u8]) -> Result<()> {
        let Some((_, seq)) = self.channels.get_mut(&channel) else {
            return Err(FormatError::invalid(
                &self.path,
                format!("no channel {channel}"),
            ));
        };
        let sequence = *seq;
        *seq = seq.wrapping_add(1);
        let header = MessageHeader {
            channel_id: channel,
            sequence,
            log_time,
            publish_time: log_time,
        };
        let r = self.writer()?.write_to_known_channel(&header, data);
        r.map_err(|e| self.mcap_err("writing message", e))
    }

    /// Writes a cloud of x, y, z, intensity FLOAT32 points (intensity 0 when `None`).
    pub fn write_cloud(
        &mut self,
        channel: u16,
        stamp_ns: i64,
        frame_id: &str,
        points: &[[f32; 3]],
        intensity: Option<&[f32]>,
    ) -> Result<()> {
        self.check_channel(channel, Some(Ros2Kind::PointCloud2))?;
        if let Some(i) = intensity
            && i.len() != points.len()
        {
            return Err(FormatError::invalid(
                &self.path,
                format!("{} intensity values for {} points", i.len(), points.len()),
            ));
        }
        if points.len() > (u32::MAX / 16) as usize {
            return Err(FormatError::invalid(
                &self.path,
                format!("{} points do not fit one PointCloud2", points.len()),
            ));
        }
        let (t, log_time) = self.time_of(stamp_ns)?;
        let cdr = xyzi_cloud(t, frame_id, points, intensity).to_cdr();
        self.put(channel, log_time, &cdr)
    }

    /// Writes a `PoseStamped`: `pose` is frame_id_from_body.
    pub fn write_pose(
        &mut self,
        channel: u16,
        stamp_ns: i64,
        frame_id: &str,
        pose: &Pose,
    ) -> Result<()> {
        self.check_channel(channel, Some(Ros2Kind::PoseStamped))?;
        let (stamp, log_time) = self.time_of(stamp_ns)?;
        let msg = PoseStamped {
            header: msgs::Header {
                stamp,
                frame_id: frame_id.to_owned(),
            },
            pose: PoseMsg::from_pose(pose),
        };
        self.put(channel, log_time, &msg.to_cdr())
    }

    /// Writes CDR bytes as they are (for tests that craft unusual messages).
    pub fn write_raw(&mut self, channel: u16, stamp_ns: i64, cdr_bytes: &[u8]) -> Result<()> {
        self.check_channel(channel, None)?;
        let log_time = u64::try_from(stamp_ns)
            .map_err(|_| FormatError::invalid(&self.path, format!("negative stamp {stamp_ns}")))?;
        self.put(channel, log_time, cdr_bytes)
    }

    /// Writes the summary, fsyncs, and renames the file into place.
    pub fn finish(mut self) -> Result<()> {
        let r = self.finish_inner();
        if r.is_err() {
            let _ = fs::remove_file(&self.tmp);
        }
        r
    }

    fn finish_inner(&mut self) -> Result<()> {
        let Some(mut w) = self.writer.take() else {
            return Err(FormatError::invalid(&self.path, "writer already finished"));
        };
        w.finish().map_err(|e| self.mcap_err("finishing MCAP", e))?;
        let path = self.path.clone();
        let io_err = |e: io::Error| FormatError::io(&path, e);
        let mut file = w
            .into_inner()
            .into_inner()
            .map_err(|e| io_err(e.into_error()))?;
        sort_summary_records(&mut file).map_err(io_err)?;
        file.sync_all().map_err(io_err)?;
        drop(file);
        fs::rename(&self.tmp, &self.path).map_err(io_err)?;
        let dir = match self.path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        lts_core::atomic::sync_dir(dir).map_err(io_err)
    }
}

impl Drop for McapRos2Writer {
    fn drop(&mut self) {
        if let Some(w) = self.writer.take() {
            drop(w);
            let _ = fs::remove_file(&self.tmp);
        }
    }
}

/// CRC-32 (IEEE, reflected), as MCAP uses.
fn crc32(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = !0u32;
    for &b in data {
        c = TABLE[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_FOOTER: u8 = 0x02;
/// Footer record: opcode, length, summary_start, summary_offset_start, summary_crc.
const FOOTER_RECORD_LEN: u64 = 1 + 8 + 8 + 8 + 4;

fn bad_data(msg: &str) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, msg.to_owned())
}

/// The mcap writer emits the summary's schema and channel records in hash-map order; this puts
/// them in id order (same bytes in, same bytes out) and updates the summary CRC. The groups keep
/// their sizes and positions, so the summary offsets stay valid.
fn sort_summary_records(file: &mut File) -> io::Result<()> {
    let len = file.seek(SeekFrom::End(0))?;
    let magic = mcap::MAGIC.len() as u64;
    if len < magic * 2 + FOOTER_RECORD_LEN {
        return Err(bad_data("MCAP written too short"));
    }
    let footer_start = len - magic - FOOTER_RECORD_LEN;
    let mut footer = [0u8; FOOTER_RECORD_LEN as usize];
    file.seek(SeekFrom::Start(footer_start))?;
    file.read_exact(&mut footer)?;
    let u64_at = |b: &[u8], at: usize| -> u64 {
        let mut a = [0u8; 8];
        a.copy_from_slice(&b[at..at + 8]);
        u64::from_le_bytes(a)
    };
    if footer[0] != OP_FOOTER {
        return Err(bad_data("MCAP written without a footer"));
    }
    let summary_start = u64_at(&footer, 9);
    let old_crc = u32::from_le_bytes([footer[25], footer[26], footer[27], footer[28]]);
    if summary_start == 0 || summary_start > footer_start {
        return Ok(());
    }
    let mut section = vec![0u8; (footer_start - summary_start) as usize];
    file.seek(SeekFrom::Start(summary_start))?;
    file.read_exact(&mut section)?;

    // Split into records.
    let mut records: Vec<&[u8]> = Vec::new();
    let mut pos = 0usize;
    while pos < section.len() {
        if pos + 9 > section.len() {
            return Err(bad_data("MCAP summary record cut"));
        }
        let body = u64_at(&section, pos + 1) as usize;
        let end = pos
            .checked_add(9 + body)
            .filter(|&e| e <= section.len())
            .ok_or_else(|| bad_data("MCAP summary record overruns"))?;
        records.push(&section[pos..end]);
        pos = end;
    }
    let id_of = |r: &[u8]| -> u16 {
        if r.len() >= 11 {
            u16::from_le_bytes([r[9], r[10]])
        } else {
            0
        }
    };
    let mut out: Vec<u8> = Vec::with_capacity(section.len());
    let mut i = 0;
    while i < records.len() {
        let op = records[i][0];
        let mut j = i + 1;
        if op == OP_SCHEMA || op == OP_CHANNEL {
            while j < records.len() && records[j][0] == op {
                j += 1;
            }
            let mut run: Vec<&[u8]> = records[i..j].to_vec();
            run.sort_by_key(|r| id_of(r));
            for r in run {
                out.extend_from_slice(r);
            }
        } else {
            out.extend_from_slice(records[i]);
        }
        i = j;
    }
    if old_crc != 0 {
        let mut check = section.clone();
        check.extend_from_slice(&footer[..25]);
        if crc32(&check) != old_crc {
            return Err(bad_data(
                "MCAP summary CRC does not match before reordering",
            ));
        }
    }
    if out == section {
        return Ok(());
    }
    file.seek(SeekFrom::Start(summary_start))?;
    file.write_all(&out)?;
    if old_crc != 0 {
        out.extend_from_slice(&footer[..25]);
        let crc = crc32(&out);
        file.seek(SeekFrom::Start(footer_start + 25))?;
        file.write_all(&crc.to_le_bytes())?;
    }
    file.flush()
}

mod ahead;
mod read;

#[cfg(test)]
mod tests;
