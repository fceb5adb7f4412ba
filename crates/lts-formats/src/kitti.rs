//! KITTI Velodyne scans (`.bin`: float32 little-endian x, y, z, intensity per point) and KITTI pose
//! files (one pose a line, 12 numbers: the 3x4 row-major matrix `[R | t]`).

use std::fmt::Write as _;
use std::io::Write;
use std::path::Path;

use lts_core::pose::{pose_from_3x4, pose_to_3x4};
use lts_core::{Pose, Scan};

use crate::{FormatError, Result};

/// Bytes of one point in a KITTI scan.
const RECORD: usize = 16;

/// Reads a KITTI Velodyne scan: frame `velodyne`, stamp 0, intensity per point; points with
/// non-finite coordinates are dropped.
pub fn read_kitti_bin(path: &Path) -> Result<Scan> {
    let bytes = crate::read_file(path)?;
    parse_kitti_bin(&bytes, path)
}

/// Parses the bytes of a KITTI Velodyne scan (see [`read_kitti_bin`]); `path` only names the
/// file in errors.
pub fn parse_kitti_bin(bytes: &[u8], path: &Path) -> Result<Scan> {
    if !bytes.len().is_multiple_of(RECORD) {
        return Err(FormatError::invalid(
            path,
            format!(
                "KITTI scan is {} bytes, not a multiple of {RECORD} (x, y, z, intensity as float32): \
                 truncated or not a KITTI scan",
                bytes.len()
            ),
        ));
    }
    let n = bytes.len() / RECORD;
    let mut points = Vec::with_capacity(n);
    let mut intensity = Vec::with_capacity(n);
    for rec in bytes.chunks_exact(RECORD) {
        let mut v = [0f32; 4];
        for (slot, b) in v.iter_mut().zip(rec.chunks_exact(4)) {
            let a: [u8; 4] = b.try_into().unwrap_or_default();
            *slot = f32::from_le_bytes(a);
        }
        let [x, y, z, i] = v;
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        points.push([f64::from(x), f64::from(y), f64::from(z)]);
        intensity.push(i);
    }
    Ok(Scan {
        stamp_ns: 0,
        frame_id: "velodyne".to_owned(),
        points,
        intensity: Some(intensity),
    })
}

/// Writes a scan as a KITTI `.bin` (atomically); coordinates become float32, and intensity is 0
/// when the scan has none.
pub fn write_kitti_bin(path: &Path, scan: &Scan) -> Result<()> {
    if let Some(i) = &scan.intensity
        && i.len() != scan.points.len()
    {
        return Err(FormatError::invalid(
            path,
            format!(
                "cannot write a scan of {} points with {} intensities",
                scan.points.len(),
                i.len()
            ),
        ));
    }
    let mut b = Vec::with_capacity(scan.points.len() * RECORD);
    for (k, p) in scan.points.iter().enumerate() {
        let i = scan
            .intensity
            .as_ref()
            .and_then(|v| v.get(k))
            .copied()
            .unwrap_or(0.0);
        for v in [p[0] as f32, p[1] as f32, p[2] as f32, i] {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    lts_core::atomic::write_bytes_atomic(path, &b).map_err(|e| FormatError::io(path, e))
}

/// Reads a KITTI pose file: one pose a line (12 numbers, 3x4 row-major); blank lines and lines
/// starting with `#` are skipped. The rotation part is orthonormalised.
pub fn read_kitti_poses(path: &Path) -> Result<Vec<Pose>> {
    let bytes = crate::read_file(path)?;
    parse_kitti_poses(&bytes, path)
}

/// Largest deviation of `R^T R` from the identity accepted in a pose line (the same tolerance
/// as the determinant check of [`pose_from_3x4`]).
const ORTHONORMAL_TOLERANCE: f64 = 0.05;

/// True when the 3x3 part of a 3x4 row-major `[R | t]` is close to a rotation: every entry of
/// `R^T R - I` within [`ORTHONORMAL_TOLERANCE`] (which also refuses values whose products
/// overflow).
fn is_near_rotation(m: &[f64; 12]) -> bool {
    let r = |i: usize, j: usize| m[4 * i + j];
    (0..3).all(|a| {
        (0..3).all(|b| {
            let dot: f64 = (0..3).map(|k| r(k, a) * r(k, b)).sum();
            let want = if a == b { 1.0 } else { 0.0 };
            (dot - want).abs() <= ORTHONORMAL_TOLERANCE
        })
    })
}

/// Parses the bytes of a KITTI pose file (see [`read_kitti_poses`]); `path` only names the file
/// in errors.
pub fn parse_kitti_poses(bytes: &[u8], path: &Path) -> Result<Vec<Pose>> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| FormatError::invalid(path, format!("KITTI pose file is not text: {e}")))?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut m = [0f64; 12];
        let mut count = 0usize;
        for t in line.split_ascii_whitespace() {
            let v: f64 = t.parse().map_err(|_| {
                FormatError::invalid(path, format!("line {line_no}: {t:?} is not a number"))
            })?;
            if let Some(slot) = m.get_mut(count) {
                *slot = v;
            }
            count += 1;
        }
        if count != 12 {
            return Err(FormatError::invalid(
                path,
                format!("line {line_no}: {count} numbers, a KITTI pose has 12 (3x4 row-major)"),
            ));
        }
        let pose = Some(&m)
            .filter(|m| is_near_rotation(m))
            .and_then(pose_from_3x4)
            .filter(|p| p.to_homogeneous().iter().all(|v| v.is_finite()))
            .ok_or_else(|| {
                FormatError::invalid(
                    path,
                    format!(
                        "line {line_no}: the 3x3 part is not a rotation (or a value is not finite)"
                    ),
                )
            })?;
        poses.push(pose);
    }
    Ok(poses)
}

/// Writes poses as a KITTI pose file (atomically), each number in full precision.
pub fn write_kitti_poses(path: &Path, poses: &[Pose]) -> Result<()> {
    let mut s = String::with_capacity(poses.len() * 12 * 24);
    for p in poses {
        for (k, v) in pose_to_3x4(p).iter().enumerate() {
            if k > 0 {
                s.push(' ');
            }
            // `{:e}` prints the shortest text that parses back to the same f64.
            let _ = write!(s, "{v:e}");
        }
        s.push('\n');
    }
    lts_core::atomic::write_atomic(path, |w| w.write_all(s.as_bytes()))
        .map_err(|e| FormatError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    #[test]
    fn scan_round_trips_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("000000.bin");
        let scan = Scan {
            stamp_ns: 0,
            frame_id: "velodyne".into(),
            points: vec![[1.5, -2.25, 0.125], [-80.0, 60.5, -1.75], [0.0, 0.0, 0.0]],
            intensity: Some(vec![0.0, 0.99, 0.5]),
        };
        write_kitti_bin(&f, &scan).unwrap();
        assert_eq!(std::fs::metadata(&f).unwrap().len(), 48);
        assert_eq!(read_kitti_bin(&f).unwrap(), scan);

        // Without intensity: written as 0; coordinates rounded to float32.
        let plain = Scan {
            points: vec![[0.1, 0.2, 0.3]],
            intensity: None,
            ..scan.clone()
        };
        write_kitti_bin(&f, &plain).unwrap();
        let r = read_kitti_bin(&f).unwrap();
        assert_eq!(r.points, [[0.1f32, 0.2f32, 0.3f32].map(f64::from)]);
        assert_eq!(r.intensity, Some(vec![0.0]));

        // Empty scans are empty files.
        write_kitti_bin(&f, &Scan::default()).unwrap();
        assert!(read_kitti_bin(&f).unwrap().is_empty());

        let bad = Scan {
            intensity: Some(vec![1.0]),
            ..scan
        };
        assert!(
            write_kitti_bin(&f, &bad)
                .unwrap_err()
                .to_string()
                .contains("000000.bin")
        );
    }

    #[test]
    fn scan_reader_drops_nan_and_refuses_odd_sizes() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("odd.bin");
        let mut b = Vec::new();
        for v in [
            1.0f32,
            2.0,
            3.0,
            0.5,
            f32::NAN,
            0.0,
            0.0,
            0.1,
            4.0,
            5.0,
            6.0,
            0.25,
        ] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&f, &b).unwrap();
        let r = read_kitti_bin(&f).unwrap();
        assert_eq!(r.points, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(r.intensity, Some(vec![0.5, 0.25]));
        std::fs::write(&f, &b[..47]).unwrap();
        let e = read_kitti_bin(&f).unwrap_err().to_string();
        assert!(
            e.contains("odd.bin") && e.contains("47 bytes") && e.contains("multiple of 16"),
            "{e}"
        );
        let e = read_kitti_bin(&dir.path().join("missing.bin"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.bin"), "{e}");
    }

    #[test]
    fn poses_round_trip_in_full_precision() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("poses.txt");
        let poses: Vec<Pose> = (0..20)
            .map(|i| {
                let t = f64::from(i);
                Isometry3::new(
                    Vector3::new(512_345.678_901_234 + t * 1.1, -t / 3.0, 1e-9 * t),
                    Vector3::new(0.01 * t, -0.02 * t, 0.3 * t),
                )
            })
            .collect();
        write_kitti_poses(&f, &poses).unwrap();
        let back = read_kitti_poses(&f).unwrap();
        assert_eq!(back.len(), poses.len());
        for (a, b) in poses.iter().zip(&back) {
            assert_eq!(a.translation, b.translation, "translations are exact");
            // The reader re-orthonormalises the rotation (to about 1e-12).
            assert!((a.to_homogeneous() - b.to_homogeneous()).norm() < 1e-11);
        }
        // The text itself is exact: every number parses back to the same bits.
        let text = std::fs::read_to_string(&f).unwrap();
        for (line, p) in text.lines().zip(&poses) {
            let nums: Vec<f64> = line.split(' ').map(|t| t.parse().unwrap()).collect();
            let want = pose_to_3x4(p);
            assert_eq!(
                nums.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                want.map(f64::to_bits)
            );
        }
        write_kitti_poses(&f, &[]).unwrap();
        assert!(read_kitti_poses(&f).unwrap().is_empty());
    }

    #[test]
    fn pose_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("poses.txt");
        let id = "1 0 0 0 0 1 0 0 0 0 1 0";
        let check = |text: &str, want: &[&str]| {
            std::fs::write(&f, text).unwrap();
            let e = read_kitti_poses(&f).unwrap_err().to_string();
            assert!(e.contains("poses.txt"), "{e}");
            for w in want {
                assert!(e.contains(w), "{e} lacks {w}");
            }
        };
        check(
            &format!("{id}\n\n1 0 0 0 0 1 0 0 0 0 1\n"),
            &["line 3", "11 numbers"],
        );
        check(&format!("{id} 5\n"), &["line 1", "13 numbers"]);
        check(
            &format!("{id}\n1 0 0 0 0 1 0 0 0 0 one 0\n"),
            &["line 2", "\"one\""],
        );
        check("2 0 0 0 0 2 0 0 0 0 2 0\n", &["line 1", "not a rotation"]);
        // Determinant 1 but a shear; entries whose products overflow (a NaN determinant).
        check(
            "1 1000 0 0 0 1 0 0 0 0 1 0\n",
            &["line 1", "not a rotation"],
        );
        check(
            "1e200 1e200 0 0 1e200 1e200 0 0 0 0 1 0\n",
            &["line 1", "not a rotation"],
        );
        check("1 0 0 nan 0 1 0 0 0 0 1 0\n", &["line 1"]);
        check("\u{feff}\u{0}\u{1}", &["line 1"]);
        std::fs::write(&f, [0xff, 0xfe, 0x00]).unwrap();
        assert!(
            read_kitti_poses(&f)
                .unwrap_err()
                .to_string()
                .contains("not text")
        );
        // Blank lines, comments and CRLF are fine.
        std::fs::write(&f, format!("# header\r\n{id}\r\n\r\n  {id}  \r\n")).unwrap();
        assert_eq!(read_kitti_poses(&f).unwrap(), vec![Pose::identity(); 2]);
    }

    #[test]
    fn real_kitti_scans_and_poses() {
        let Some(dir) = lts_core::testdata::real_data_dir("real_kitti_scans_and_poses") else {
            return;
        };
        for i in 0..6 {
            let path = dir.join(format!("kitti_hdl64_6scans/{i:06}.bin"));
            let bytes = std::fs::read(&path).unwrap();
            let non_finite = bytes
                .chunks_exact(16)
                .filter(|r| {
                    r[..12]
                        .chunks_exact(4)
                        .any(|b| !f32::from_le_bytes(b.try_into().unwrap()).is_finite())
                })
                .count();
            let s = read_kitti_bin(&path).unwrap();
            eprintln!(
                "{}: {} points ({} bytes)",
                path.display(),
                s.len(),
                bytes.len()
            );
            assert_eq!(s.len(), bytes.len() / 16 - non_finite);
            assert_eq!(s.frame_id, "velodyne");
            let first: Vec<f32> = bytes[..16]
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            assert_eq!(s.points[0], [first[0], first[1], first[2]].map(f64::from));
            let intensity = s.intensity.as_ref().unwrap();
            assert_eq!(intensity[0], first[3]);
            assert!(intensity.iter().all(|v| (0.0..=1.0).contains(v)));
            let b = lts_core::Aabb::of(s.points.iter().copied());
            assert!(b.min.iter().chain(&b.max).all(|v| v.abs() < 200.0), "{b:?}");
        }
        let ouster = read_kitti_poses(&dir.join("ouster_os1_128_street/poses_kitti.txt")).unwrap();
        assert_eq!(ouster.len(), 3);
        assert_eq!(ouster[0], Pose::identity());
        assert!((ouster[1].translation.x - 0.245_410_509).abs() < 1e-12);
        let av2 = read_kitti_poses(&dir.join("av2_sweep_pair/poses_city_from_ego.txt")).unwrap();
        assert_eq!(av2.len(), 2);
        assert!(
            (av2[0].translation.vector
                - Vector3::new(5_223.813_757_441, 2_385.373_059_188, 69.069_734_104))
            .norm()
                < 1e-9
        );
    }
}
