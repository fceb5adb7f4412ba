//! A transform buffer built from `/tf` and `/tf_static`, answering "target_from_source at t".
//!
//! Frames form a forest: every `TransformStamped` is an edge from `header.frame_id` (parent) to
//! `child_frame_id`, carrying parent_from_child. Static edges hold at every time; dynamic edges
//! are interpolated in time with [`PoseTrack::at`]: between two samples at most
//! [`TfBuffer::MAX_GAP_NS`] apart, or the nearest sample within [`TfBuffer::TOLERANCE_NS`].

use std::collections::{BTreeMap, BTreeSet};

use lts_core::{Pose, PoseTrack, StampedPose};

use super::msgs::{TfMessage, TransformStamped};

#[derive(Debug, Clone)]
enum EdgePoses {
    Static(Pose),
    Dynamic(PoseTrack),
}

#[derive(Debug, Clone)]
struct Edge {
    parent: String,
    poses: EdgePoses,
}

/// Collects transforms, then builds a [`TfBuffer`].
#[derive(Debug, Clone, Default)]
pub struct TfBufferBuilder {
    /// child -> (parent, static pose, dynamic samples)
    edges: BTreeMap<String, (String, Option<Pose>, Vec<StampedPose>)>,
    skipped: usize,
}

impl TfBufferBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds every transform of a TFMessage; `is_static` for `/tf_static`.
    pub fn add_message(&mut self, msg: &TfMessage, is_static: bool) {
        for t in &msg.transforms {
            self.add_transform(t, is_static);
        }
    }

    /// Adds one transform (parent_from_child at its header stamp).
    ///
    /// A transform with an invalid rotation, an empty frame name, or a frame as its own parent
    /// is skipped (and counted in [`TfBufferBuilder::skipped`]). When a child is given a new
    /// parent, the edge to the old parent is forgotten (tf allows re-parenting, lts keeps the
    /// latest tree).
    pub fn add_transform(&mut self, t: &TransformStamped, is_static: bool) {
        let parent = t.header.frame_id.trim_start_matches('/');
        let child = t.child_frame_id.trim_start_matches('/');
        let pose = t.transform.to_pose();
        let (Some(pose), false, false, false) =
            (pose, parent.is_empty(), child.is_empty(), parent == child)
        else {
            self.skipped += 1;
            tracing::debug!(parent, child, "skipping unusable transform");
            return;
        };
        let entry = self
            .edges
            .entry(child.to_owned())
            .or_insert_with(|| (parent.to_owned(), None, Vec::new()));
        if entry.0 != parent {
            tracing::warn!(
                child,
                old = entry.0.as_str(),
                new = parent,
                "frame re-parented; keeping the new parent"
            );
            *entry = (parent.to_owned(), None, Vec::new());
        }
        if is_static {
            entry.1 = Some(pose);
        } else {
            entry.2.push(StampedPose {
                stamp_ns: t.header.stamp.to_ns(),
                pose,
            });
        }
    }

    /// Number of transforms skipped as unusable.
    pub fn skipped(&self) -> usize {
        self.skipped
    }

    /// The buffer. An edge with a static transform is static (its dynamic samples are ignored).
    pub fn build(self) -> TfBuffer {
        let edges = self
            .edges
            .into_iter()
            .map(|(child, (parent, st, dynamic))| {
                let poses = match st {
                    Some(p) => EdgePoses::Static(p),
                    None => EdgePoses::Dynamic(PoseTrack::new(dynamic)),
                };
                (child, Edge { parent, poses })
            })
            .collect();
        TfBuffer { edges }
    }
}

/// Transforms between frames over time, from `/tf` and `/tf_static`.
#[derive(Debug, Clone, Default)]
pub struct TfBuffer {
    /// child -> edge to its parent.
    edges: BTreeMap<String, Edge>,
}

impl TfBuffer {
    /// How far outside a dynamic edge's samples (or from its nearest sample, across a gap) a
    /// lookup still uses the nearest sample: 0.1 s.
    pub const TOLERANCE_NS: i64 = 100_000_000;
    /// Largest gap between two samples of a dynamic edge that is interpolated: 1 s.
    pub const MAX_GAP_NS: i64 = 1_000_000_000;

    /// A builder.
    pub fn builder() -> TfBufferBuilder {
        TfBufferBuilder::new()
    }

    /// A buffer from messages, each with whether it is static.
    pub fn from_messages<'a>(msgs: impl IntoIterator<Item = (&'a TfMessage, bool)>) -> Self {
        let mut b = TfBufferBuilder::new();
        for (m, s) in msgs {
            b.add_message(m, s);
        }
        b.build()
    }

    /// True when the buffer holds no transform.
    pub fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    /// Every frame named by a transform, parent or child, sorted.
    pub fn frames(&self) -> Vec<&str> {
        let mut set: BTreeSet<&str> = BTreeSet::new();
        for (child, e) in &self.edges {
            set.insert(child);
            set.insert(&e.parent);
        }
        set.into_iter().collect()
    }

    /// The parent of `frame`, if it has one.
    pub fn parent_of(&self, frame: &str) -> Option<&str> {
        self.edges.get(frame).map(|e| e.parent.as_str())
    }

    /// True when `frame`'s edge to its parent is static.
    pub fn is_static(&self, frame: &str) -> bool {
        matches!(
            self.edges.get(frame).map(|e| &e.poses),
            Some(EdgePoses::Static(_))
        )
    }

    fn knows(&self, frame: &str) -> bool {
        self.edges.contains_key(frame) || self.edges.values().any(|e| e.parent == frame)
    }

    /// The frame at the top of `frame`'s chain of parents (`frame` itself when it has no
    /// parent); `None` when the frame is unknown or its chain loops.
    pub fn root_of(&self, frame: &str) -> Option<String> {
        let frame = frame.trim_start_matches('/');
        if !self.knows(frame) {
            return None;
        }
        let mut cur = frame;
        for _ in 0..=self.edges.len() {
            match self.edges.get(cur) {
                Some(e) => cur = &e.parent,
                None => return Some(cur.to_owned()),
            }
        }
        None
    }

    /// parent_from_child of `child`'s edge at `stamp_ns`.
    fn edge_at(&self, e: &Edge, stamp_ns: i64) -> Option<Pose> {
        match &e.poses {
            EdgePoses::Static(p) => Some(*p),
            EdgePoses::Dynamic(track) => track
                .at(stamp_ns, Self::TOLERANCE_NS, Self::MAX_GAP_NS)
                .map(|m| m.pose()),
        }
    }

    /// The chain from `frame` upwards: (ancestor, ancestor_from_frame), `frame` first. Stops
    /// where an edge has no pose at `stamp_ns`.
    fn chain<'a>(&'a self, frame: &'a str, stamp_ns: i64) -> Vec<(&'a str, Pose)> {
        let mut out: Vec<(&str, Pose)> = Vec::new();
        // Frames already on the chain (a set, so that a long chain stays n log n).
        let mut seen: BTreeSet<&str> = BTreeSet::new();
        let mut cur: &str = frame;
        let mut acc = Pose::identity();
        out.push((cur, acc));
        seen.insert(cur);
        for _ in 0..self.edges.len() {
            let Some(e) = self.edges.get(cur) else { break };
            let Some(p) = self.edge_at(e, stamp_ns) else {
                break;
            };
            acc = p * acc;
            cur = &e.parent;
            if !seen.insert(cur) {
                break; // a loop
            }
            out.push((cur, acc));
        }
        out
    }

    /// target_from_source at `stamp_ns`: maps points in `source_frame` to `target_frame`.
    ///
    /// Walks up from both frames to their nearest common ancestor; `None` when a frame is
    /// unknown, the frames are in different trees, or a dynamic edge on the way has no sample
    /// close enough to `stamp_ns`.
    pub fn lookup(&self, target_frame: &str, source_frame: &str, stamp_ns: i64) -> Option<Pose> {
        let target = target_frame.trim_start_matches('/');
        let source = source_frame.trim_start_matches('/');
        if !self.knows(target) || !self.knows(source) {
            return None;
        }
        let up_source: BTreeMap<&str, Pose> = self.chain(source, stamp_ns).into_iter().collect();
        let up_target = self.chain(target, stamp_ns);
        for (frame, frame_from_target) in &up_target {
            if let Some(frame_from_source) = up_source.get(frame) {
                return Some(frame_from_target.inverse() * frame_from_source);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::msgs::{Header, Time, TransformMsg};
    use nalgebra::{Isometry3, Vector3};

    fn yaw(t: [f64; 3], deg: f64) -> Pose {
        Isometry3::new(Vector3::from(t), Vector3::z() * deg.to_radians())
    }

    fn tf(parent: &str, child: &str, ns: i64, p: &Pose) -> TransformStamped {
        TransformStamped {
            header: Header {
                stamp: Time::from_ns(ns).unwrap(),
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: TransformMsg::from_pose(p),
        }
    }

    fn close(a: &Pose, b: &Pose) -> f64 {
        (a.to_homogeneous() - b.to_homogeneous()).norm()
    }

    const S: i64 = 1_000_000_000;

    fn buffer() -> TfBuffer {
        let map_odom = yaw([100.0, 50.0, 0.0], 90.0);
        let odom_base_0 = yaw([0.0, 0.0, 0.0], 0.0);
        let odom_base_1 = yaw([2.0, 0.0, 0.0], 20.0);
        let base_velo = yaw([0.5, 0.0, 1.8], 180.0);
        let dynamic = TfMessage {
            transforms: vec![
                tf("map", "odom", 10 * S, &map_odom),
                tf("odom", "base_link", 10 * S, &odom_base_0),
            ],
        };
        let dynamic2 = TfMessage {
            transforms: vec![
                tf("map", "odom", 11 * S, &map_odom),
                tf("odom", "base_link", 11 * S, &odom_base_1),
            ],
        };
        let st = TfMessage {
            transforms: vec![tf("/base_link", "velodyne", 0, &base_velo)],
        };
        TfBuffer::from_messages([(&dynamic, false), (&st, true), (&dynamic2, false)])
    }

    #[test]
    fn chains_static_and_interpolated_edges() {
        let b = buffer();
        let t = 10 * S + S / 4;
        let map_velo = b.lookup("map", "velodyne", t).unwrap();
        let expected =
            yaw([100.0, 50.0, 0.0], 90.0) * yaw([0.5, 0.0, 0.0], 5.0) * yaw([0.5, 0.0, 1.8], 180.0);
        assert!(
            close(&map_velo, &expected) < 1e-9,
            "{map_velo} vs {expected}"
        );
        // Inverse direction and sibling lookups.
        let velo_map = b.lookup("velodyne", "map", t).unwrap();
        assert!(close(&velo_map, &expected.inverse()) < 1e-9);
        let odom_velo = b.lookup("odom", "velodyne", t).unwrap();
        assert!(
            close(
                &odom_velo,
                &(yaw([0.5, 0.0, 0.0], 5.0) * yaw([0.5, 0.0, 1.8], 180.0))
            ) < 1e-9
        );
        assert!(
            close(
                &b.lookup("velodyne", "velodyne", t).unwrap(),
                &Pose::identity()
            ) < 1e-12
        );
        assert!(b.is_static("velodyne") && !b.is_static("base_link"));
        assert_eq!(b.parent_of("velodyne"), Some("base_link"));
    }

    #[test]
    fn tolerance_outside_the_samples() {
        let b = buffer();
        assert!(b.lookup("map", "velodyne", 11 * S + S / 20).is_some());
        assert!(b.lookup("map", "velodyne", 11 * S + S / 5).is_none());
        assert!(b.lookup("map", "velodyne", 9 * S).is_none());
        // Static edges alone hold at any time.
        assert!(b.lookup("base_link", "velodyne", -5 * S).is_some());
    }

    #[test]
    fn roots_frames_and_unknowns() {
        let mut bb = TfBuffer::builder();
        bb.add_message(
            &TfMessage {
                transforms: vec![tf("world", "cam", 0, &Pose::identity())],
            },
            true,
        );
        bb.add_transform(&tf("", "x", 0, &Pose::identity()), true);
        assert_eq!(bb.skipped(), 1);
        let other = bb.build();
        assert_eq!(other.frames(), vec!["cam", "world"]);
        assert_eq!(other.root_of("cam").as_deref(), Some("world"));

        let b = buffer();
        assert_eq!(b.root_of("velodyne").as_deref(), Some("map"));
        assert_eq!(b.root_of("map").as_deref(), Some("map"));
        assert_eq!(b.root_of("nowhere"), None);
        assert_eq!(b.frames(), vec!["base_link", "map", "odom", "velodyne"]);
        assert!(b.lookup("map", "nowhere", 10 * S).is_none());
        assert!(b.lookup("nowhere", "nowhere", 10 * S).is_none());
    }

    #[test]
    fn disconnected_trees_and_loops() {
        let mut bb = TfBuffer::builder();
        bb.add_transform(&tf("a", "b", 0, &Pose::identity()), true);
        bb.add_transform(&tf("c", "d", 0, &Pose::identity()), true);
        let b = bb.build();
        assert!(b.lookup("a", "d", 0).is_none());
        assert!(b.lookup("a", "b", 0).is_some());

        let mut bb = TfBuffer::builder();
        bb.add_transform(&tf("a", "b", 0, &Pose::identity()), true);
        bb.add_transform(&tf("b", "a", 0, &Pose::identity()), true);
        let b = bb.build();
        assert_eq!(b.root_of("a"), None);
        // Both frames are on the loop: a lookup still terminates.
        let _ = b.lookup("a", "b", 0);
    }
}
