//! Crash safety: `lts ingest` and `lts prep` killed with SIGKILL at random moments leave a lake
//! that opens, whose catalog lists only complete sessions that read back identical, and running
//! the job again finishes it.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

mod util;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lts_core::{SessionId, SiteId};
use util::{Env, s, tiny_config};

/// Kills per job in this test (the delays spread over the job's own duration).
const KILLS: usize = 8;

fn run_and_kill(env: &Env, args: &[&str], after: Duration) -> bool {
    let mut child = Command::new(env!("CARGO_BIN_EXE_lts"))
        .arg("--quiet")
        .arg("--lake")
        .arg(env.lake())
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while start.elapsed() < after {
        if child.try_wait().unwrap().is_some() {
            return false; // finished before the kill
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    true
}

fn fingerprint(lake: &lts_lake::Lake, site: &SiteId, session: &SessionId) -> Vec<[u32; 3]> {
    let m = lake.read_points(site, session, None).unwrap();
    let mut v: Vec<[u32; 3]> = m
        .xyz
        .iter()
        .map(|p| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()])
        .collect();
    v.sort_unstable();
    v
}

#[test]
fn killed_ingests_and_preps_leave_a_consistent_lake() {
    let env = Env::new();
    let out = env.path("sim");
    let cfg = tiny_config();
    let cfg = s(&cfg);
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        "3",
        "--seed",
        "5",
        "--config",
        cfg,
    ]);
    let site = SiteId::new("lot").unwrap();
    // The reference result of each session, from a lake that was never interrupted.
    let clean = Env::new();
    let mut want = Vec::new();
    let mut durations = Vec::new();
    for k in 0..3 {
        let id = format!("s{k:02}");
        let t = Instant::now();
        clean.ok(&[
            "ingest",
            "--site",
            "lot",
            "--session",
            &id,
            s(&out.join(format!("{id}.mcap"))),
        ]);
        durations.push(t.elapsed());
        want.push(fingerprint(
            &clean.open_lake(),
            &site,
            &SessionId::new(&id).unwrap(),
        ));
    }
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let mut kills = 0;
    for k in 0..3 {
        let id = format!("s{k:02}");
        let file = out.join(format!("{id}.mcap"));
        let args = [
            "ingest",
            "--site",
            "lot",
            "--session",
            id.as_str(),
            s(&file),
        ];
        for _ in 0..KILLS {
            let ms = 1 + next() % (durations[k].as_millis() as u64 + 20);
            if run_and_kill(&env, &args, Duration::from_millis(ms)) {
                kills += 1;
            }
            // After every kill: the lake opens, every listed session is complete and identical.
            let lake = env.open_lake();
            for r in lake.sessions(Some(&site)).unwrap() {
                let j: usize = r.session.as_str()[1..].parse().unwrap();
                assert_eq!(
                    fingerprint(&lake, &site, &r.session),
                    want[j],
                    "session {} after a kill",
                    r.session
                );
                assert_eq!(r.num_points as usize, want[j].len());
            }
            if lake
                .session(&site, &SessionId::new(&id).unwrap())
                .unwrap()
                .is_some()
            {
                break; // the ingest got through before the kill
            }
        }
        // Running it again finishes the job (or says it is done).
        let lake = env.open_lake();
        if lake
            .session(&site, &SessionId::new(&id).unwrap())
            .unwrap()
            .is_none()
        {
            env.ok(&args);
        }
        assert_eq!(
            fingerprint(&env.open_lake(), &site, &SessionId::new(&id).unwrap()),
            want[k]
        );
    }
    // prep killed at random moments: the prepared table and the catalog stay consistent.
    let t = Instant::now();
    clean.ok(&["prep", "--site", "lot"]);
    let prep_time = t.elapsed();
    for _ in 0..KILLS {
        let ms = 1 + next() % (prep_time.as_millis() as u64 + 20);
        if run_and_kill(&env, &["prep", "--site", "lot"], Duration::from_millis(ms)) {
            kills += 1;
        }
        let lake = env.open_lake();
        for r in lake.sessions(Some(&site)).unwrap() {
            if let Some(p) = r.stage::<lts_lake::stages::PrepStage>("prep") {
                let m = lake.read_prepared(&site, &r.session).unwrap();
                assert_eq!(m.len() as u64, r.num_points, "{}: prepared rows", r.session);
                assert_eq!(
                    m.ground.iter().filter(|g| **g).count() as u64,
                    p.ground_points
                );
            }
        }
    }
    env.ok(&["prep", "--site", "lot"]);
    let done = env.ok(&["prep", "--site", "lot"]);
    assert!(done.contains("3 sessions already prepared"), "{done}");
    // Nothing is damaged, and vacuum clears what the kills left behind.
    env.ok(&["verify"]);
    env.ok(&["vacuum"]);
    env.ok(&["verify"]);
    let tmp = env.lake().join("_lts/tmp");
    let left = std::fs::read_dir(&tmp).map(|d| d.count()).unwrap_or(0);
    assert_eq!(
        left,
        0,
        "spill folders of killed ingests are left in {}",
        tmp.display()
    );
    eprintln!("{kills} processes killed with SIGKILL");
    assert!(
        kills >= 4,
        "only {kills} kills landed before the jobs ended"
    );
}
