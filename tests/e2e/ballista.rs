//! Distributed SQL (`lts sql --engine df://HOST:PORT`, feature `ballista`): a stock Ballista
//! scheduler and two stock executors, started here as processes on the loopback, read a lake on
//! a local S3 server (moto) from the Parquet listing lts gives them, and answer what the
//! in-process engine answers: an area query, a join, time travel, the whole rows of a table, an
//! empty table, and `lts history`.
//!
//! The binaries come from `cargo install ballista-scheduler ballista-executor` (version 53, the
//! line of DataFusion 53), found in `LTS_BALLISTA_BIN`, on `PATH`, or in
//! `~/.cache/lts-tools/bin`, where `.ci/run` installs them. Skipped, saying so, where they or
//! `moto_server` are missing, unless `LTS_REQUIRE_BALLISTA=1` (set by `.ci/run`).

use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use crate::util::{Env, S3Server, ingest_prepare, labels_version, simulate_tiny};

/// `name` from `LTS_BALLISTA_BIN`, `PATH` or `~/.cache/lts-tools/bin`.
fn ballista_bin(name: &str) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Some(d) = std::env::var_os("LTS_BALLISTA_BIN") {
        dirs.push(d.into());
    }
    if let Some(p) = std::env::var_os("PATH") {
        dirs.extend(std::env::split_paths(&p));
    }
    if let Some(h) = std::env::var_os("HOME") {
        dirs.push(PathBuf::from(h).join(".cache/lts-tools/bin"));
    }
    dirs.into_iter().map(|d| d.join(name)).find(|p| p.is_file())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// A plain HTTP GET on the loopback; the body.
fn http_get(port: u16, path: &str) -> Option<String> {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    write!(
        c,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut reply = String::new();
    c.read_to_string(&mut reply).ok()?;
    let (head, body) = reply.split_once("\r\n\r\n")?;
    head.starts_with("HTTP/1.1 200").then(|| body.to_owned())
}

/// A scheduler and two executors; killed when dropped.
struct Cluster {
    children: Vec<Child>,
    port: u16,
    logs: tempfile::TempDir,
}

impl Cluster {
    /// Starts the cluster with `vars` (the S3 server's) in its environment; `None` (skip) when
    /// the binaries are missing and `LTS_REQUIRE_BALLISTA` is not 1.
    fn start(vars: &[(String, String)]) -> Option<Cluster> {
        let (Some(scheduler), Some(executor)) = (
            ballista_bin("ballista-scheduler"),
            ballista_bin("ballista-executor"),
        ) else {
            assert!(
                std::env::var("LTS_REQUIRE_BALLISTA").as_deref() != Ok("1"),
                "LTS_REQUIRE_BALLISTA=1 but ballista-scheduler or ballista-executor is missing"
            );
            eprintln!(
                "skipping: ballista-scheduler / ballista-executor not found; \
                 cargo install ballista-scheduler@53.0.0 ballista-executor@53.0.0"
            );
            return None;
        };
        let logs = tempfile::tempdir().unwrap();
        let log_dir = logs.path().to_path_buf();
        let port = free_port();
        let spawn = |bin: &PathBuf, args: Vec<String>, log: &str| {
            let out = std::fs::File::create(log_dir.join(log)).unwrap();
            Command::new(bin)
                .args(args)
                .envs(vars.iter().map(|(k, v)| (k, v)))
                .env("RUST_LOG", "warn")
                .stdout(out.try_clone().unwrap())
                .stderr(out)
                .spawn()
                .unwrap_or_else(|e| panic!("start {}: {e}", bin.display()))
        };
        let mut cluster = Cluster {
            children: Vec::new(),
            port,
            logs,
        };
        cluster.children.push(spawn(
            &scheduler,
            [
                "--bind-host",
                "127.0.0.1",
                "--external-host",
                "127.0.0.1",
                "--bind-port",
                &port.to_string(),
            ]
            .map(String::from)
            .to_vec(),
            "scheduler.log",
        ));
        cluster.wait_for(
            |_| http_get(port, "/api/version").is_some(),
            "the scheduler",
        );
        let executor_args = |k: usize| {
            let work = log_dir.join(format!("work{k}"));
            std::fs::create_dir_all(&work).unwrap();
            vec![
                "--scheduler-host".into(),
                "127.0.0.1".into(),
                "--scheduler-port".into(),
                port.to_string(),
                "--bind-host".into(),
                "127.0.0.1".into(),
                "--external-host".into(),
                "127.0.0.1".into(),
                "--bind-port".into(),
                free_port().to_string(),
                "--bind-grpc-port".into(),
                free_port().to_string(),
                "--concurrent-tasks".into(),
                "1".into(),
                "--work-dir".into(),
                work.to_string_lossy().into_owned(),
            ]
        };
        for k in 0..2 {
            let log = format!("executor{k}.log");
            cluster
                .children
                .push(spawn(&executor, executor_args(k), &log));
        }
        // A stock executor registers with the scheduler while its own server may still be
        // starting; the scheduler then cannot connect back, and the executor exits. On a busy
        // machine that race is lost now and then: an executor that exited before registering
        // is started again, on fresh ports, up to three times.
        let mut restarts = [0usize; 2];
        cluster.wait_for(
            |c| {
                for (k, tries) in restarts.iter_mut().enumerate() {
                    let exited = c.children[1 + k].try_wait().ok().flatten().is_some();
                    if exited && *tries < 3 {
                        *tries += 1;
                        eprintln!(
                            "executor {k} exited before registering; starting it again ({tries})"
                        );
                        let log = format!("executor{k}.retry{tries}.log");
                        c.children[1 + k] = spawn(&executor, executor_args(k), &log);
                    }
                }
                c.executors() == 2
            },
            "two executors to register",
        );
        Some(cluster)
    }

    /// How many executors the scheduler knows.
    fn executors(&self) -> usize {
        http_get(self.port, "/api/executors")
            .and_then(|b| serde_json::from_str::<serde_json::Value>(&b).ok())
            .and_then(|v| v.as_array().map(|a| a.len()))
            .unwrap_or(0)
    }

    /// Polls `ready` (which may act on the cluster, as restarting a process) until it holds;
    /// fails after 60 s with every log's tail.
    fn wait_for(&mut self, mut ready: impl FnMut(&mut Self) -> bool, what: &str) {
        let start = Instant::now();
        while !ready(self) {
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "waited 60 s for {what}\n{}",
                self.log_tails()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn url(&self) -> String {
        format!("df://127.0.0.1:{}", self.port)
    }

    /// The last lines of every process's log, for a failure message.
    fn log_tails(&self) -> String {
        let mut out = String::new();
        for e in std::fs::read_dir(self.logs.path()).unwrap().flatten() {
            let text = std::fs::read_to_string(e.path()).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(15)..].join("\n");
            out.push_str(&format!("--- {:?}\n{tail}\n", e.file_name()));
        }
        out
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Asserts two CSV results are the same: equal text, except numbers, which may differ in the
/// last bits (a distributed sum adds in another order).
fn assert_same_csv(local: &str, distributed: &str, what: &str) {
    let (a, b): (Vec<&str>, Vec<&str>) = (local.lines().collect(), distributed.lines().collect());
    assert_eq!(a.len(), b.len(), "{what}: rows\n{local}\nvs\n{distributed}");
    for (la, lb) in a.iter().zip(&b) {
        let (fa, fb): (Vec<&str>, Vec<&str>) = (la.split(',').collect(), lb.split(',').collect());
        assert_eq!(fa.len(), fb.len(), "{what}: {la} vs {lb}");
        for (x, y) in fa.iter().zip(&fb) {
            match (x.parse::<f64>(), y.parse::<f64>()) {
                (Ok(p), Ok(q)) => assert!(
                    (p - q).abs() <= 1e-9 * p.abs().max(1.0),
                    "{what}: {la} vs {lb}"
                ),
                _ => assert_eq!(x, y, "{what}: {la} vs {lb}"),
            }
        }
    }
}

#[test]
fn ballista_answers_what_the_process_answers() {
    let Some(server) = S3Server::start() else {
        if std::env::var("LTS_REQUIRE_BALLISTA").as_deref() == Ok("1") {
            panic!("LTS_REQUIRE_BALLISTA=1 needs moto_server too");
        }
        return;
    };
    let env = Env::on_s3(&server, "lts-ballista");
    let Some(cluster) = Cluster::start(&server.vars()) else {
        return;
    };
    let sim = simulate_tiny(&env, serde_json::json!({}), 4, 11);
    ingest_prepare(&env, &sim, 0..3);
    env.ok(&["label", "--site", "lot"]);
    let three = labels_version(&env);
    ingest_prepare(&env, &sim, 3..4);
    env.ok(&["label", "--site", "lot"]);

    let url = cluster.url();
    let both = |args: &[&str], what: &str| {
        let mut local = vec!["sql"];
        local.extend_from_slice(args);
        local.extend_from_slice(&["--format", "csv"]);
        let mut far = local.clone();
        far.extend_from_slice(&["--engine", &url]);
        let out = env.lts(&far);
        assert!(
            out.status.success(),
            "{what} on Ballista: {}\n{}",
            String::from_utf8_lossy(&out.stderr),
            cluster.log_tails()
        );
        let (a, b) = (env.ok(&local), String::from_utf8(out.stdout).unwrap());
        assert_same_csv(&a, &b, what);
        a
    };
    // An area query over the points, per session.
    let area = both(
        &[
            "SELECT session, count(*) AS n, min(x) AS x0, max(y) AS y1, sum(CAST(z AS DOUBLE)) AS sz \
           FROM points WHERE site = 'lot' AND x BETWEEN 5 AND 15 AND y BETWEEN 5 AND 15 \
           GROUP BY session ORDER BY session",
        ],
        "area query",
    );
    assert_eq!(area.lines().count(), 5, "{area}");
    // A join across tables, and whole rows (every column, in the same order).
    both(
        &[
            "SELECT s.session, s.num_points, count(*) AS n, avg(CAST(l.label AS DOUBLE)) AS mean \
           FROM labels l JOIN sessions s ON l.site = s.site AND l.session = s.session \
           GROUP BY s.session, s.num_points ORDER BY 1",
        ],
        "join",
    );
    both(
        &["SELECT * FROM sessions ORDER BY session"],
        "sessions rows",
    );
    both(
        &["SELECT * FROM labels WHERE session = 's02' ORDER BY x, y, z LIMIT 50"],
        "label rows",
    );
    // Time travel: the labels as they stood after three sessions.
    let v = format!("labels={three}");
    let then = both(
        &[
            "SELECT session, count(*) AS n FROM labels GROUP BY session ORDER BY session",
            "--version",
            &v,
        ],
        "time travel",
    );
    assert_eq!(then.lines().count(), 4, "{then}");
    // A table with no files yet.
    let none = both(&["SELECT count(*) AS n FROM predictions"], "empty table");
    assert_eq!(none.lines().nth(1), Some("0"), "{none}");

    // lts history on the cluster equals the native history.
    let history = |engine: &str| {
        let args = [
            "history",
            "--site",
            "lot",
            "--tile-size",
            "5",
            "--bbox",
            "0,0,30,30",
            "--format",
            "csv",
            "--engine",
            engine,
        ];
        env.ok(&args)
    };
    let native = history("native");
    assert!(native.lines().count() > 10, "{native}");
    assert_same_csv(&native, &history(&url), "history");
    // Both executors are still there after the work.
    assert_eq!(cluster.executors(), 2, "{}", cluster.log_tails());

    // Bad engines: one line naming the problem.
    let err = env.fails(&["sql", "SELECT 1", "--engine", "df://nohost"]);
    assert!(err.contains("df://HOST:PORT"), "{err}");
    let err = env.fails(&["sql", "SELECT 1", "--engine", "spark://x:1"]);
    assert!(err.contains("want local or df://HOST:PORT"), "{err}");
}
