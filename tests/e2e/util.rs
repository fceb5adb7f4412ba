//! Helpers shared by the end-to-end tests: a temporary workspace and the `lts` binary.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A temporary folder with a lake in it (or, for [`Env::on_s3`], beside a lake on a local S3
/// server), and a way to run `lts` against that lake.
pub struct Env {
    pub dir: tempfile::TempDir,
    /// The lake's URL and the variables that reach it, for a lake on S3.
    pub remote: Option<(String, Vec<(String, String)>)>,
}

impl Env {
    pub fn new() -> Self {
        Self {
            dir: tempfile::tempdir().expect("temp dir"),
            remote: None,
        }
    }

    /// An environment whose lake is `s3://BUCKET/lake/` on `server` (the bucket is made here).
    #[cfg(feature = "s3")]
    pub fn on_s3(server: &S3Server, bucket: &str) -> Self {
        server.make_bucket(bucket);
        Self {
            dir: tempfile::tempdir().expect("temp dir"),
            remote: Some((format!("s3://{bucket}/lake"), server.vars())),
        }
    }

    pub fn lake(&self) -> PathBuf {
        match &self.remote {
            Some((url, _)) => PathBuf::from(url),
            None => self.dir.path().join("lake"),
        }
    }

    /// `lts` with `--lake` and, for a lake on S3, the variables that reach it.
    pub fn command(&self) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_lts"));
        c.arg("--quiet").arg("--lake").arg(self.lake());
        c.env_remove("LTS_LAKE");
        if let Some((_, vars)) = &self.remote {
            c.envs(vars.iter().map(|(k, v)| (k, v)));
        }
        c
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// Runs `lts --quiet --lake LAKE args...`.
    pub fn lts(&self, args: &[&str]) -> Output {
        self.command().args(args).output().expect("run lts")
    }

    /// Runs lts and asserts success; returns stdout.
    pub fn ok(&self, args: &[&str]) -> String {
        let out = self.lts(args);
        assert!(
            out.status.success(),
            "lts {args:?} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Runs lts and asserts failure with a one-line error; returns that line.
    pub fn fails(&self, args: &[&str]) -> String {
        let out = self.lts(args);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(
            !out.status.success(),
            "lts {args:?} should fail; stderr: {err}"
        );
        // Warnings may precede it; the error itself is one line.
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
        assert_eq!(lines.len(), 1, "want one error line, got: {err}");
        assert!(lines[0].starts_with("error: "), "{err}");
        assert!(
            err.lines().last() == Some(lines[0]),
            "the error is the last line: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        lines[0].to_owned()
    }

    pub fn open_lake(&self) -> lts_lake::Lake {
        let options = match &self.remote {
            Some((_, vars)) => vars
                .iter()
                .map(|(k, v)| (k.to_ascii_lowercase(), v.clone()))
                .collect(),
            None => HashMap::new(),
        };
        lts_lake::Lake::open_with_options(self.lake().to_str().expect("utf8 path"), options)
            .expect("open lake")
    }
}

/// Every session's labels as bits (x, y, z, label, max_d, argmax, n_sessions), read at
/// `version` of the labels table (None: the latest).
pub fn label_bits(lake: &lts_lake::Lake, n: usize, version: Option<i64>) -> Vec<Vec<[u32; 7]>> {
    let site = lts_core::SiteId::new("lot").expect("site");
    let ids: Vec<lts_core::SessionId> = (0..n)
        .map(|k| lts_core::SessionId::new(format!("s{k:02}")).expect("session"))
        .collect();
    ids.iter()
        .map(|id| {
            let m = lake.read_labels(&site, id, &ids, version).expect("labels");
            (0..m.len())
                .map(|i| {
                    [
                        m.xyz[i][0].to_bits(),
                        m.xyz[i][1].to_bits(),
                        m.xyz[i][2].to_bits(),
                        m.label[i].to_bits(),
                        m.max_d[i].to_bits(),
                        m.argmax[i] as u32,
                        m.n_sessions[i] as u32,
                    ]
                })
                .collect()
        })
        .collect()
}

/// Versions of every lake table (to check that a failed command changed nothing).
pub fn versions(lake: &lts_lake::Lake) -> Vec<i64> {
    lts_lake::schema::ALL_TABLES
        .iter()
        .map(|t| lake.table_version(t).expect("version"))
        .collect()
}

pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

/// Every expected point has a stored point within `tol` (one-to-one by a grid search).
pub fn assert_same_points(expected: &[[f64; 3]], got: &[[f64; 3]], tol: f64) {
    assert_eq!(expected.len(), got.len(), "point counts differ");
    let cell = |p: &[f64; 3]| {
        (
            (p[0] / 0.01).floor() as i64,
            (p[1] / 0.01).floor() as i64,
            (p[2] / 0.01).floor() as i64,
        )
    };
    let mut grid: HashMap<(i64, i64, i64), Vec<usize>> = HashMap::new();
    for (i, p) in got.iter().enumerate() {
        grid.entry(cell(p)).or_default().push(i);
    }
    let mut used = vec![false; got.len()];
    let mut worst: f64 = 0.0;
    for e in expected {
        let c = cell(e);
        let mut best: Option<(usize, f64)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = grid.get(&(c.0 + dx, c.1 + dy, c.2 + dz)) {
                        for &i in v {
                            if used[i] {
                                continue;
                            }
                            let g = got[i];
                            let d = ((g[0] - e[0]).powi(2)
                                + (g[1] - e[1]).powi(2)
                                + (g[2] - e[2]).powi(2))
                            .sqrt();
                            if best.is_none_or(|(_, b)| d < b) {
                                best = Some((i, d));
                            }
                        }
                    }
                }
            }
        }
        let (i, d) = best.unwrap_or_else(|| panic!("no stored point near {e:?}"));
        assert!(
            d <= tol,
            "point {e:?} is {d} m from the nearest stored point"
        );
        used[i] = true;
        worst = worst.max(d);
    }
    eprintln!(
        "largest deviation {worst:.2e} m over {} points",
        expected.len()
    );
}

/// `world_from_site` of every session of a simulator manifest, by session id.
pub fn manifest_transforms(dir: &Path) -> HashMap<String, nalgebra::Matrix4<f64>> {
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).expect("manifest"))
            .expect("json");
    m["sessions"]
        .as_array()
        .expect("sessions")
        .iter()
        .map(|s| {
            let rows: Vec<f64> = s["world_from_site"]
                .as_array()
                .expect("matrix")
                .iter()
                .flat_map(|r| {
                    r.as_array()
                        .expect("row")
                        .iter()
                        .map(|v| v.as_f64().expect("number"))
                })
                .collect();
            (
                s["id"].as_str().expect("id").to_owned(),
                nalgebra::Matrix4::from_row_slice(&rows),
            )
        })
        .collect()
}

/// Translation (m) and rotation (deg) between two rigid transforms.
pub fn transform_error(got: &nalgebra::Matrix4<f64>, want: &nalgebra::Matrix4<f64>) -> (f64, f64) {
    let dt = (got.fixed_view::<3, 1>(0, 3) - want.fixed_view::<3, 1>(0, 3)).norm();
    let dr = got.fixed_view::<3, 3>(0, 0).transpose() * want.fixed_view::<3, 3>(0, 0);
    let angle = ((dr.trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    (dt, angle)
}

/// The tiny simulator configuration of `fixtures/sim`.
pub fn tiny_config() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../fixtures/sim/tiny-config.json"
    ))
}

/// Ingests `sessions` (as [`ingest_voxelised`]), then prepares and registers site `lot`.
pub fn ingest_prepare(env: &Env, sim: &Path, sessions: std::ops::Range<usize>) {
    ingest_voxelised(env, sim, sessions);
    env.ok(&["prep", "--site", "lot"]);
    env.ok(&["register", "--site", "lot"]);
}

/// The labels table's latest version.
pub fn labels_version(env: &Env) -> i64 {
    env.open_lake()
        .table_version(&lts_lake::schema::LABELS)
        .expect("labels version")
}

/// Simulates `sessions` sessions of the tiny site with `changes` applied to its configuration
/// (a JSON object of fields), and ingests every one as session `sNN` of site `lot`. Returns the
/// simulator's output folder.
pub fn simulated_site(
    env: &Env,
    changes: serde_json::Value,
    sessions: usize,
    seed: u64,
) -> PathBuf {
    let base = std::fs::read_to_string(tiny_config()).expect("tiny config");
    let mut cfg: serde_json::Value = serde_json::from_str(&base).expect("json");
    for (k, v) in changes.as_object().expect("an object of config fields") {
        cfg[k] = v.clone();
    }
    let cfg_path = env.path("config.json");
    std::fs::write(&cfg_path, cfg.to_string()).expect("write config");
    let out = env.path("sim");
    let (n, seed) = (sessions.to_string(), seed.to_string());
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        &n,
        "--seed",
        &seed,
        "--config",
        s(&cfg_path),
    ]);
    for k in 0..sessions {
        let id = format!("s{k:02}");
        env.ok(&[
            "ingest",
            "--site",
            "lot",
            "--session",
            &id,
            s(&out.join(format!("{id}.mcap"))),
        ]);
    }
    out
}

/// Ingests the simulator's recordings `sim/sNN.mcap` for `sessions` as sessions `sNN` of site
/// `lot`, with 5 cm voxels.
pub fn ingest_voxelised(env: &Env, sim: &Path, sessions: std::ops::Range<usize>) {
    for k in sessions {
        let id = format!("s{k:02}");
        let file = sim.join(format!("{id}.mcap"));
        env.ok(&[
            "ingest",
            "--site",
            "lot",
            "--session",
            &id,
            "--voxel",
            "0.05",
            s(&file),
        ]);
    }
}

/// Simulates `sessions` sessions of the tiny site (with `changes` to its configuration) into
/// `env/sim` without ingesting them; returns that folder.
pub fn simulate_tiny(env: &Env, changes: serde_json::Value, sessions: usize, seed: u64) -> PathBuf {
    let base = std::fs::read_to_string(tiny_config()).expect("tiny config");
    let mut cfg: serde_json::Value = serde_json::from_str(&base).expect("json");
    for (k, v) in changes.as_object().expect("an object of config fields") {
        cfg[k] = v.clone();
    }
    let cfg_path = env.path("config.json");
    std::fs::write(&cfg_path, cfg.to_string()).expect("write config");
    let out = env.path("sim");
    let (n, seed) = (sessions.to_string(), seed.to_string());
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        &n,
        "--seed",
        &seed,
        "--config",
        s(&cfg_path),
        "--no-images",
    ]);
    out
}

/// A local S3-compatible server for the tests: `moto_server` from PyPI (`pip install
/// "moto[server]"`, which `.ci/run` does), on the loopback, on a free port; stopped on drop.
#[cfg(feature = "s3")]
pub struct S3Server {
    child: std::process::Child,
    pub port: u16,
}

#[cfg(feature = "s3")]
impl S3Server {
    /// Starts one; `None` (the test is skipped, saying why) when `moto_server` is not installed,
    /// unless `LTS_REQUIRE_S3=1`, which `.ci/run` sets, makes that a failure.
    pub fn start() -> Option<S3Server> {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let child = Command::new("moto_server")
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn();
        let child = match child {
            Ok(c) => c,
            Err(e) => {
                assert!(
                    std::env::var("LTS_REQUIRE_S3").as_deref() != Ok("1"),
                    "LTS_REQUIRE_S3=1 but moto_server does not start: {e}"
                );
                eprintln!("skipping: moto_server not found ({e}); pip install \"moto[server]\"");
                return None;
            }
        };
        let server = S3Server { child, port };
        let start = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                start.elapsed() < std::time::Duration::from_secs(60),
                "moto_server did not listen on port {port} within 60 s"
            );
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        Some(server)
    }

    /// The variables that point object_store at this server.
    pub fn vars(&self) -> Vec<(String, String)> {
        [
            ("AWS_ENDPOINT", format!("http://127.0.0.1:{}", self.port)),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_REGION", "us-east-1".into()),
            ("AWS_ACCESS_KEY_ID", "testing".into()),
            ("AWS_SECRET_ACCESS_KEY", "testing".into()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect()
    }

    /// Creates `bucket` (a plain HTTP `PUT /bucket`).
    pub fn make_bucket(&self, bucket: &str) {
        use std::io::{Read, Write};
        let mut c = std::net::TcpStream::connect(("127.0.0.1", self.port)).expect("connect");
        write!(
            c,
            "PUT /{bucket} HTTP/1.1\r\nHost: 127.0.0.1:{}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
            self.port
        )
        .expect("send");
        let mut reply = String::new();
        c.read_to_string(&mut reply).expect("reply");
        assert!(
            reply.starts_with("HTTP/1.1 200"),
            "creating bucket {bucket}: {reply}"
        );
    }
}

#[cfg(feature = "s3")]
impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
