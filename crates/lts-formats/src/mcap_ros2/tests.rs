use super::*;
use crate::ros2::msgs::{Header, PointField, TransformMsg, TransformStamped};
use nalgebra::{Isometry3, Vector3};

fn yaw(t: [f64; 3], deg: f64) -> Pose {
    Isometry3::new(Vector3::from(t), Vector3::z() * deg.to_radians())
}

fn close(a: &Pose, b: &Pose) -> f64 {
    (a.to_homogeneous() - b.to_homogeneous()).norm()
}

const T0: i64 = 1_700_000_000_000_000_000;
const MS: i64 = 1_000_000;

fn points(k: usize, n: usize) -> (Vec<[f32; 3]>, Vec<f32>) {
    let p = (0..n)
        .map(|i| {
            [
                i as f32 * 0.5 + k as f32,
                -(i as f32),
                1.0 / (i as f32 + 1.0),
            ]
        })
        .collect();
    let inten = (0..n).map(|i| (i * 7 % 255) as f32).collect();
    (p, inten)
}

/// Writes 3 clouds on /lidar and 4 poses on /pose.
fn write_sample(path: &Path) {
    let mut w = McapRos2Writer::create(path).unwrap();
    let lidar = w.add_channel("/lidar", Ros2Kind::PointCloud2).unwrap();
    let pose = w.add_channel("/pose", Ros2Kind::PoseStamped).unwrap();
    for k in 0..4 {
        w.write_pose(
            pose,
            T0 + k * 50 * MS,
            "map",
            &yaw([k as f64, 2.0, 0.5], 10.0 * k as f64),
        )
        .unwrap();
        if k < 3 {
            let (p, i) = points(k as usize, 100 + k as usize);
            let inten = (k != 1).then_some(i.as_slice());
            w.write_cloud(lidar, T0 + k * 100 * MS, "velodyne", &p, inten)
                .unwrap();
        }
    }
    w.finish().unwrap();
}

#[test]
fn round_trip_clouds_and_poses() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rec.mcap");
    write_sample(&path);
    // Only the final file remains.
    assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);

    let f = McapFile::open(&path).unwrap();
    assert!(f.has_summary());
    assert_eq!(f.path(), path);
    assert_eq!(f.size_bytes(), fs::metadata(&path).unwrap().len());
    let topics = f.topics().unwrap();
    assert_eq!(
        topics,
        vec![
            TopicInfo {
                name: "/lidar".into(),
                schema_name: "sensor_msgs/msg/PointCloud2".into(),
                message_encoding: "cdr".into(),
                message_count: 3,
            },
            TopicInfo {
                name: "/pose".into(),
                schema_name: "geometry_msgs/msg/PoseStamped".into(),
                message_encoding: "cdr".into(),
                message_count: 4,
            },
        ]
    );
    // The scan finds the same counts as the summary.
    let scanned: Vec<(String, u64)> = f
        .scan_channels()
        .unwrap()
        .into_values()
        .map(|c| (c.topic, c.message_count))
        .collect();
    assert_eq!(scanned, vec![("/lidar".into(), 3), ("/pose".into(), 4)]);

    let clouds: Vec<CloudMessage> = f.clouds("/lidar").unwrap().map(|c| c.unwrap()).collect();
    assert_eq!(clouds.len(), 3);
    for (k, c) in clouds.iter().enumerate() {
        let (p, i) = points(k, 100 + k);
        assert_eq!(c.index, k as u64);
        assert_eq!(c.scan.stamp_ns, T0 + k as i64 * 100 * MS);
        assert_eq!(c.log_time_ns, c.scan.stamp_ns);
        assert_eq!(c.scan.frame_id, "velodyne");
        let expect: Vec<[f64; 3]> = p.iter().map(|q| q.map(f64::from)).collect();
        assert_eq!(c.scan.points, expect);
        let want_i = if k == 1 { vec![0.0; p.len()] } else { i };
        assert_eq!(c.scan.intensity.as_deref(), Some(want_i.as_slice()));
        assert!(c.data_bytes > 16 * p.len() as u64);
    }

    let poses = f.read_poses("/pose").unwrap();
    assert_eq!(poses.frame_id, "map");
    assert_eq!(poses.child_frame_id, "");
    assert_eq!(poses.poses.len(), 4);
    for (k, p) in poses.poses.iter().enumerate() {
        assert_eq!(p.stamp_ns, T0 + k as i64 * 50 * MS);
        let want = yaw([k as f64, 2.0, 0.5], 10.0 * k as f64);
        assert!(close(&p.pose, &want) < 1e-12);
    }

    // Wrong schema and missing topics are clear errors.
    let e = f.read_poses("/lidar").unwrap_err().to_string();
    assert!(e.contains("topic /lidar has schema"), "{e}");
    let e = f.clouds("/nope").err().unwrap().to_string();
    assert!(
        e.contains("no topic /nope") && e.contains("/lidar, /pose"),
        "{e}"
    );
    assert!(f.read_tf().unwrap().is_empty());
}

#[test]
fn output_is_deterministic_and_crc_valid() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    write_sample(&a);
    write_sample(&b);
    let (ba, bb) = (fs::read(&a).unwrap(), fs::read(&b).unwrap());
    assert_eq!(ba, bb);
    // The summary (re-ordered by lts) passes the mcap crate's CRC checks, and the data section
    // reads linearly.
    let s = mcap::Summary::read(&ba).unwrap().unwrap();
    assert_eq!(s.channels.len(), 2);
    assert_eq!(s.schemas.len(), 2);
    assert_eq!(mcap::MessageStream::new(&ba).unwrap().count(), 7);
    let mut ids: Vec<u16> = s.channels.keys().copied().collect();
    ids.sort_unstable();
    // Summary records come in id order.
    let chan_pos: Vec<usize> = ids
        .iter()
        .map(|id| {
            let topic = &s.channels[id].topic;
            let summary = &ba[ba.len() / 2..];
            summary
                .windows(topic.len())
                .rposition(|w| w == topic.as_bytes())
                .unwrap()
        })
        .collect();
    assert!(chan_pos.windows(2).all(|w| w[0] < w[1]), "{chan_pos:?}");
}

#[test]
fn crc32_matches_the_reference_value() {
    assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    assert_eq!(crc32(b""), 0);
}

#[test]
fn unfinished_writer_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    {
        let mut w = McapRos2Writer::create(&path).unwrap();
        let c = w.add_channel("/lidar", Ros2Kind::PointCloud2).unwrap();
        w.write_cloud(c, T0, "l", &[[1.0, 2.0, 3.0]], None).unwrap();
        // Misuse is an error, not a panic.
        assert!(w.write_pose(c, T0, "map", &Pose::identity()).is_err());
        assert!(w.write_cloud(99, T0, "l", &[], None).is_err());
        assert!(
            w.write_cloud(c, T0, "l", &[[0.0; 3]], Some(&[1.0, 2.0]))
                .is_err()
        );
        assert!(w.write_cloud(c, -1, "l", &[], None).is_err());
        assert!(w.add_channel("", Ros2Kind::PoseStamped).is_err());
    }
    assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// A channel for [`write_custom`]: topic, schema name, message encoding, metadata.
struct Chan<'a>(&'a str, &'a str, &'a str, &'a [(&'a str, &'a str)]);

/// Writes an MCAP with the mcap crate directly (any schema, encoding, with or without summary).
fn write_custom(path: &Path, chans: &[Chan<'_>], msgs: &[(usize, i64, Vec<u8>)], summary: bool) {
    let file = BufWriter::new(File::create(path).unwrap());
    let mut opts = mcap::WriteOptions::new().profile("ros2");
    if !summary {
        opts = opts
            .emit_summary_records(false)
            .emit_summary_offsets(false)
            .emit_message_indexes(false);
    }
    let mut w = opts.create(file).unwrap();
    let ids: Vec<u16> = chans
        .iter()
        .map(|Chan(topic, schema, enc, meta)| {
            let sid = w.add_schema(schema, "ros2msg", b"").unwrap();
            let meta: BTreeMap<String, String> = meta
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect();
            w.add_channel(sid, topic, enc, &meta).unwrap()
        })
        .collect();
    for (seq, (c, t, data)) in msgs.iter().enumerate() {
        let header = MessageHeader {
            channel_id: ids[*c],
            sequence: seq as u32,
            log_time: *t as u64,
            publish_time: *t as u64,
        };
        w.write_to_known_channel(&header, data).unwrap();
    }
    w.finish().unwrap();
}

fn tf_msg(parent: &str, child: &str, ns: i64, p: &Pose) -> Vec<u8> {
    TfMessage {
        transforms: vec![TransformStamped {
            header: Header {
                stamp: Time::from_ns(ns).unwrap(),
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: TransformMsg::from_pose(p),
        }],
    }
    .to_cdr()
}

#[test]
fn odometry_tf_and_files_without_summary() {
    let dir = tempfile::tempdir().unwrap();
    let map_odom = yaw([10.0, 0.0, 0.0], 90.0);
    let base_velo = yaw([0.0, 0.0, 1.5], 0.0);
    let odom_msg = |ns: i64, stamped: bool, x: f64| {
        let mut o = Odometry {
            header: Header {
                stamp: if stamped {
                    Time::from_ns(ns).unwrap()
                } else {
                    Time::default()
                },
                frame_id: "odom".into(),
            },
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        o.pose.pose = PoseMsg::from_pose(&yaw([x, 0.0, 0.0], 0.0));
        o.to_cdr()
    };
    let chans = [
        Chan("/odom", "nav_msgs/msg/Odometry", "cdr", &[]),
        Chan("/tf", "tf2_msgs/msg/TFMessage", "cdr", &[]),
        Chan("/tf_static", "tf2_msgs/msg/TFMessage", "cdr", &[]),
        Chan(
            "/tf_latched",
            "tf2_msgs/msg/TFMessage",
            "cdr",
            &[(
                "offered_qos_profiles",
                "- history: 3\n  depth: 0\n  durability: 1\n",
            )],
        ),
    ];
    let msgs = vec![
        (2, T0, tf_msg("base_link", "velodyne", 0, &base_velo)),
        (3, T0, tf_msg("map", "odom", 0, &map_odom)),
        (0, T0, odom_msg(T0, false, 0.0)),
        (
            1,
            T0,
            tf_msg("odom", "base_link", T0, &yaw([0.0, 0.0, 0.0], 0.0)),
        ),
        (0, T0 + 100 * MS, odom_msg(T0 + 90 * MS, true, 1.0)),
        (
            1,
            T0 + 100 * MS,
            tf_msg(
                "odom",
                "base_link",
                T0 + 100 * MS,
                &yaw([1.0, 0.0, 0.0], 0.0),
            ),
        ),
    ];
    for summary in [true, false] {
        let path = dir.path().join(format!("odom-{summary}.mcap"));
        write_custom(&path, &chans, &msgs, summary);
        let f = McapFile::open(&path).unwrap();
        let counts: Vec<(String, u64)> = f
            .topics()
            .unwrap()
            .into_iter()
            .map(|t| (t.name, t.message_count))
            .collect();
        assert_eq!(
            counts,
            vec![
                ("/odom".into(), 2),
                ("/tf".into(), 2),
                ("/tf_latched".into(), 1),
                ("/tf_static".into(), 1)
            ],
            "summary {summary}"
        );
        let odom = f.read_poses("/odom").unwrap();
        assert_eq!(
            (odom.frame_id.as_str(), odom.child_frame_id.as_str()),
            ("odom", "base_link")
        );
        // Zero header stamp: log time; else the header stamp.
        assert_eq!(odom.poses[0].stamp_ns, T0);
        assert_eq!(odom.poses[1].stamp_ns, T0 + 90 * MS);
        assert!((odom.poses[1].pose.translation.x - 1.0).abs() < 1e-12);

        let tf = f.read_tf().unwrap();
        assert!(tf.is_static("velodyne") && tf.is_static("odom") && !tf.is_static("base_link"));
        assert_eq!(tf.root_of("velodyne").as_deref(), Some("map"));
        let got = tf.lookup("map", "velodyne", T0 + 50 * MS).unwrap();
        let want = map_odom * yaw([0.5, 0.0, 0.0], 0.0) * base_velo;
        assert!(close(&got, &want) < 1e-9);
    }
}

#[test]
fn empty_pose_topic_and_unknown_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.mcap");
    write_custom(
        &path,
        &[
            Chan("/x", "geometry_msgs/msg/PoseStamped", "cdr", &[]),
            Chan("/j", "sensor_msgs/msg/PointCloud2", "json", &[]),
        ],
        &[(1, 0, b"{}".to_vec())],
        true,
    );
    let f = McapFile::open(&path).unwrap();
    let e = f.read_poses("/x").unwrap_err().to_string();
    assert!(e.ends_with("pose topic /x has no messages"), "{e}");
    let e = f.clouds("/j").err().unwrap();
    assert!(matches!(e, FormatError::Unsupported { .. }), "{e}");
    assert!(e.to_string().contains("only cdr"), "{e}");
}

#[test]
fn bad_clouds_name_message_and_topic() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.mcap");
    let mut w = McapRos2Writer::create(&path).unwrap();
    let c = w.add_channel("/lidar", Ros2Kind::PointCloud2).unwrap();
    for k in 0..3 {
        w.write_cloud(c, T0 + k, "l", &[[1.0, 2.0, 3.0]], None)
            .unwrap();
    }
    let mut bad = xyzi_cloud(Time::from_ns(T0).unwrap(), "l", &[[1.0, 2.0, 3.0]], None);
    bad.fields[3].offset = 14;
    w.write_raw(c, T0 + 3, &bad.to_cdr()).unwrap();
    // A hostile sequence count: the header, height, width, then 2^31 fields.
    let mut hostile = Header::default().to_cdr();
    hostile.extend_from_slice(&[0; 3]); // pad the "\0" frame_id string to 4
    let mut body = hostile;
    body.extend_from_slice(&1u32.to_le_bytes());
    body.extend_from_slice(&1u32.to_le_bytes());
    body.extend_from_slice(&(1u32 << 31).to_le_bytes());
    w.write_raw(c, T0 + 4, &body).unwrap();
    w.write_raw(c, T0 + 5, &[0, 2, 0, 0, 1, 2, 3]).unwrap();
    w.write_raw(c, T0 + 6, &[]).unwrap();
    // A cloud with a missing field and zero stamp: log time fallback does not matter, error.
    let mut noz = xyzi_cloud(Time::default(), "l", &[[1.0, 2.0, 3.0]], None);
    noz.fields.remove(2);
    w.write_raw(c, T0 + 7, &noz.to_cdr()).unwrap();
    // And a good one with zero stamp: its stamp is the log time.
    let zero = xyzi_cloud(Time::default(), "l", &[[1.0, 2.0, 3.0]], None);
    w.write_raw(c, T0 + 8, &zero.to_cdr()).unwrap();
    w.finish().unwrap();

    let f = McapFile::open(&path).unwrap();
    let items: Vec<Result<CloudMessage>> = f.clouds("/lidar").unwrap().collect();
    assert_eq!(items.len(), 9);
    assert!(items[..3].iter().all(|r| r.is_ok()));
    let err = |k: usize| items[k].as_ref().err().unwrap().to_string();
    assert!(
        err(3).ends_with(
            "message 3 on /lidar: field intensity at offset 14 (4 bytes) does not fit point_step 16"
        ),
        "{}",
        err(3)
    );
    assert!(
        err(4).contains("message 4 on /lidar") && err(4).contains("2147483648"),
        "{}",
        err(4)
    );
    assert!(
        err(5).contains("unsupported CDR encapsulation"),
        "{}",
        err(5)
    );
    assert!(
        err(6).contains("shorter than its 4-byte encapsulation header"),
        "{}",
        err(6)
    );
    assert!(err(7).contains("no field z"), "{}", err(7));
    assert!(err(7).contains(&path.display().to_string()));
    assert_eq!(items[8].as_ref().unwrap().scan.stamp_ns, T0 + 8);
}

#[test]
fn hostile_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.mcap");
    fs::write(&empty, b"").unwrap();
    let e = McapFile::open(&empty).unwrap_err().to_string();
    assert!(e.contains("empty.mcap") && e.contains("empty file"), "{e}");

    let garbage = dir.path().join("garbage.mcap");
    fs::write(
        &garbage,
        (0..5000u32)
            .map(|i| (i * 31 % 251) as u8)
            .collect::<Vec<_>>(),
    )
    .unwrap();
    let e = McapFile::open(&garbage).unwrap_err().to_string();
    assert!(
        e.contains("garbage.mcap") && e.contains("not an MCAP file"),
        "{e}"
    );
    let tiny = dir.path().join("tiny.mcap");
    fs::write(&tiny, b"\x89MC").unwrap();
    assert!(McapFile::open(&tiny).is_err());
    let missing = dir.path().join("missing.mcap");
    assert!(matches!(
        McapFile::open(&missing),
        Err(FormatError::Io { .. })
    ));

    let good = dir.path().join("good.mcap");
    write_sample(&good);
    let bytes = fs::read(&good).unwrap();
    // Cuts anywhere: open may succeed (the start is valid), but reading never panics, and a
    // cut through the data reports an error naming the file.
    for cut in [bytes.len() / 2, bytes.len() / 3, bytes.len() - 5, 9, 40] {
        let p = dir.path().join(format!("cut{cut}.mcap"));
        fs::write(&p, &bytes[..cut]).unwrap();
        let Ok(f) = McapFile::open(&p) else { continue };
        let topics = f.topics();
        let clouds: Vec<Result<CloudMessage>> = match f.clouds("/lidar") {
            Ok(it) => it.collect(),
            Err(e) => vec![Err(e)],
        };
        let poses = f.read_poses("/pose");
        if cut < bytes.len() / 2 + 1 {
            let e = clouds
                .iter()
                .find_map(|r| r.as_ref().err())
                .unwrap()
                .to_string();
            assert!(e.contains(&format!("cut{cut}.mcap")), "{e}");
            assert!(topics.is_err() || poses.is_err() || clouds.len() < 3);
        }
    }
    let half = dir.path().join("half.mcap");
    fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let f = McapFile::open(&half).unwrap();
    assert!(!f.has_summary());
    let e = f.topics().unwrap_err().to_string();
    assert!(e.contains("corrupt or truncated MCAP"), "{e}");

    // Flipped bytes in the middle: chunk CRCs catch them.
    let mut flipped = bytes.clone();
    let mid = flipped.len() / 2;
    for b in &mut flipped[mid..mid + 64] {
        *b ^= 0x5A;
    }
    let p = dir.path().join("flipped.mcap");
    fs::write(&p, &flipped).unwrap();
    if let Ok(f) = McapFile::open(&p) {
        let r: Vec<_> = match f.clouds("/lidar") {
            Ok(it) => it.collect(),
            Err(e) => vec![Err(e)],
        };
        assert!(r.iter().any(|x| x.is_err()));
    }
}

/// File offsets of the top-level chunk records of an MCAP file.
fn chunk_offsets(bytes: &[u8]) -> Vec<usize> {
    let mut at = read::MAGIC.len();
    let mut chunks = Vec::new();
    while let Some(head) = bytes.get(at..at + 9) {
        if head[0] == 0x06 {
            chunks.push(at);
        }
        if head[0] == 0x0F {
            break;
        }
        at += 9 + u64::from_le_bytes(head[1..9].try_into().unwrap()) as usize;
    }
    chunks
}

#[test]
fn chunks_decompressed_ahead_give_the_messages_and_errors_in_file_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("many.mcap");
    let mut w = McapRos2Writer::create(&path).unwrap();
    let lidar = w.add_channel("/lidar", Ros2Kind::PointCloud2).unwrap();
    let pose = w.add_channel("/pose", Ros2Kind::PoseStamped).unwrap();
    let clouds: Vec<_> = (0..12).map(|k| points(k, 40_000 + 500 * k)).collect();
    for (k, (p, i)) in clouds.iter().enumerate() {
        let t = T0 + k as i64 * 100 * MS;
        w.write_pose(pose, t, "map", &yaw([k as f64, 0.0, 0.0], 3.0))
            .unwrap();
        w.write_cloud(lidar, t, "velodyne", p, Some(i)).unwrap();
    }
    w.finish().unwrap();
    let bytes = fs::read(&path).unwrap();
    let chunks = chunk_offsets(&bytes);
    assert!(chunks.len() >= 6, "{} chunks", chunks.len());

    // Every cloud and pose comes back, in order, through the decompressing threads.
    let f = McapFile::open(&path).unwrap();
    let read: Vec<CloudMessage> = f.clouds("/lidar").unwrap().map(|m| m.unwrap()).collect();
    assert_eq!(read.len(), clouds.len());
    for (m, (p, _)) in read.iter().zip(&clouds) {
        let want: Vec<[f64; 3]> = p.iter().map(|q| q.map(f64::from)).collect();
        assert_eq!(m.scan.points, want);
    }
    assert_eq!(f.read_poses("/pose").unwrap().poses.len(), clouds.len());

    // A damaged chunk in the middle: the clouds before it are read, then its error, naming it.
    let bad = chunks[chunks.len() / 2];
    let mut damaged = bytes.clone();
    let mid = bad + 200;
    for b in &mut damaged[mid..mid + 64] {
        *b ^= 0x5A;
    }
    let p = dir.path().join("damaged.mcap");
    fs::write(&p, &damaged).unwrap();
    let f = McapFile::open(&p).unwrap();
    let got: Vec<Result<CloudMessage>> = f.clouds("/lidar").unwrap().collect();
    let first_err = got.iter().position(|m| m.is_err()).unwrap();
    assert!(
        first_err >= 1,
        "the clouds before the damaged chunk are read"
    );
    for (m, (p, _)) in got[..first_err].iter().zip(&clouds) {
        assert_eq!(m.as_ref().unwrap().scan.points.len(), p.len());
    }
    let e = got[first_err].as_ref().unwrap_err().to_string();
    assert!(e.contains(&format!("chunk at byte {bad}")), "{e}");
    assert_eq!(got.len(), first_err + 1, "the reading stops at the error");
}

#[test]
fn point_field_constants_match_the_writer() {
    let c = xyzi_cloud(Time::default(), "l", &[[0.0; 3]], Some(&[1.0]));
    let names: Vec<&str> = c.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["x", "y", "z", "intensity"]);
    assert!(
        c.fields
            .iter()
            .all(|f| f.datatype == PointField::FLOAT32 && f.count == 1)
    );
    assert_eq!(
        (c.point_step, c.row_step, c.height, c.width),
        (16, 16, 1, 1)
    );
    assert!(!c.is_bigendian && c.is_dense);
}

// ---- real recordings -------------------------------------------------------------------

/// `element vertex N` of a PLY header.
fn ply_vertex_count(path: &Path) -> usize {
    let bytes = fs::read(path).unwrap();
    let end = bytes.windows(10).position(|w| w == b"end_header").unwrap();
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .trim()
        .parse()
        .unwrap()
}

/// Points of a binary little-endian PLY whose properties are all `float`, as f32 triples of
/// the first three properties.
fn ply_float_points(path: &Path) -> Vec<[f32; 3]> {
    let bytes = fs::read(path).unwrap();
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    assert!(header.contains("binary_little_endian"));
    let props: Vec<&str> = header
        .lines()
        .filter(|l| l.starts_with("property "))
        .collect();
    assert!(
        props.iter().all(|p| p.starts_with("property float ")),
        "{props:?}"
    );
    let n = ply_vertex_count(path);
    let stride = props.len() * 4;
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    (0..n)
        .map(|i| {
            let p = &bytes[end + i * stride..];
            [f(&p[0..4]), f(&p[4..8]), f(&p[8..12])]
        })
        .collect()
}

fn kitti_poses(path: &Path) -> Vec<Pose> {
    fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            let m: [f64; 12] = v.try_into().unwrap();
            lts_core::pose::pose_from_3x4(&m).unwrap()
        })
        .collect()
}

/// Prints the layout of the first cloud of `topic` and its schema text (for the test log).
fn describe_first_cloud(f: &McapFile, topic: &str) {
    let mut messages = f.messages(topic).unwrap();
    if let Some(Ok(c)) = messages.next_with(|_, m| Ok(PointCloud2::from_cdr(m.data).unwrap())) {
        let fields: Vec<String> = c
            .fields
            .iter()
            .map(|x| format!("{}@{}:{}x{}", x.name, x.offset, x.datatype, x.count))
            .collect();
        eprintln!(
            "{topic}: height {} width {} point_step {} row_step {} big_endian {} dense {} fields {fields:?}",
            c.height, c.width, c.point_step, c.row_step, c.is_bigendian, c.is_dense
        );
        // The schema text, through the mcap crate (a trusted test file).
        let bytes = fs::read(f.path()).unwrap();
        if let Ok(Some(summary)) = mcap::Summary::read(&bytes) {
            let schemas = summary.channels.values().filter(|c| c.topic == topic);
            if let Some(schema) = schemas.filter_map(|c| c.schema.as_ref()).next() {
                eprintln!(
                    "{topic} schema {} ({}):\n{}",
                    schema.name,
                    schema.encoding,
                    String::from_utf8_lossy(&schema.data)
                );
            }
        }
    }
}

#[test]
fn real_av2_sweep_pair() {
    let Some(root) = lts_core::testdata::real_data_dir("real_av2_sweep_pair") else {
        return;
    };
    let dir = root.join("av2_sweep_pair");
    let f = McapFile::open(&dir.join("sweep_pair.mcap")).unwrap();
    let topics = f.topics().unwrap();
    eprintln!("av2 topics: {topics:?}");
    describe_first_cloud(&f, "/lidar/points");
    let clouds: Vec<CloudMessage> = f
        .clouds("/lidar/points")
        .unwrap()
        .map(|c| c.unwrap())
        .collect();
    assert_eq!(clouds.len(), 2);
    let stamps: Vec<i64> = fs::read_to_string(dir.join("timestamps_ns.txt"))
        .unwrap()
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    for (k, c) in clouds.iter().enumerate() {
        let n = ply_vertex_count(&dir.join(format!("sweep{k}.ply")));
        eprintln!("av2 sweep{k}: {} points in MCAP, {n} in PLY", c.scan.len());
        assert_eq!(c.scan.len(), n);
        assert_eq!(c.scan.frame_id, "ego_vehicle");
        assert!(c.scan.intensity.is_some());
        assert_eq!(c.scan.stamp_ns, stamps[k]);
        let ply = ply_float_points(&dir.join(format!("sweep{k}.ply")));
        let max_diff = ply
            .iter()
            .zip(&c.scan.points)
            .map(|(a, b)| {
                (0..3)
                    .map(|j| (a[j] as f64 - b[j]).abs())
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max);
        assert!(
            max_diff < 1e-6,
            "sweep{k} differs from its PLY by {max_diff}"
        );
    }
    let poses = f.read_poses("/ego/pose").unwrap();
    assert_eq!(poses.frame_id, "city");
    let truth = kitti_poses(&dir.join("poses_city_from_ego.txt"));
    assert_eq!(poses.poses.len(), truth.len());
    let mut worst = 0.0f64;
    for (p, t) in poses.poses.iter().zip(&truth) {
        worst = worst.max(close(&p.pose, t));
    }
    eprintln!("av2 pose max |M - M_truth| (Frobenius, 4x4) = {worst:.3e}");
    assert!(worst < 1e-6);
    assert_eq!(poses.poses[0].stamp_ns, stamps[0]);
}

#[test]
fn real_ouster_street() {
    let Some(root) = lts_core::testdata::real_data_dir("real_ouster_street") else {
        return;
    };
    let dir = root.join("ouster_os1_128_street");
    let f = McapFile::open(&dir.join("street.mcap")).unwrap();
    eprintln!("ouster topics: {:?}", f.topics().unwrap());
    describe_first_cloud(&f, "/ouster/points");
    let clouds: Vec<CloudMessage> = f
        .clouds("/ouster/points")
        .unwrap()
        .map(|c| c.unwrap())
        .collect();
    assert_eq!(clouds.len(), 3);
    for (k, c) in clouds.iter().enumerate() {
        let ply = ply_float_points(&dir.join(format!("frame{k}.ply")));
        let finite = ply
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .count();
        eprintln!(
            "ouster frame{k}: {} points in MCAP, {} in PLY ({finite} finite), frame {}",
            c.scan.len(),
            ply.len(),
            c.scan.frame_id
        );
        assert_eq!(c.scan.len(), finite);
        assert_eq!(c.scan.frame_id, "os_sensor");
    }
    let poses = f.read_poses("/slam/pose").unwrap();
    assert_eq!(poses.frame_id, "map");
    let truth = kitti_poses(&dir.join("poses_kitti.txt"));
    assert_eq!(poses.poses.len(), truth.len());
    let worst = poses
        .poses
        .iter()
        .zip(&truth)
        .map(|(p, t)| close(&p.pose, t))
        .fold(0.0, f64::max);
    eprintln!("ouster pose max |M - M_truth| = {worst:.3e}");
    assert!(worst < 1e-6);
}
