//! Crash safety: `lts ingest`, `lts prep`, `lts label` and `lts train` killed with SIGKILL at
//! random moments leave a lake that opens, whose catalog lists only complete sessions that read
//! back identical, a model folder that never describes weights it does not hold, and running the
//! job again finishes it with the result of an uninterrupted run.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::util::{self, Env, s, tiny_config};
use lts_core::{SessionId, SiteId};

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

/// A random delay in 1..=`span_ms` + 20 ms (xorshift, fixed seed: the same delays every run).
struct Delays(u64);

impl Delays {
    fn next_ms(&mut self, span: Duration) -> Duration {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        Duration::from_millis(1 + self.0 % (span.as_millis() as u64 + 20))
    }
}

/// Every labelled session's labels, bit for bit, keyed by session.
fn label_bits(lake: &lts_lake::Lake, site: &SiteId) -> Vec<(String, Vec<[u32; 4]>)> {
    let mut out = Vec::new();
    for r in lake.sessions(Some(site)).unwrap() {
        let Some(st) = r.stage::<lts_lake::stages::LabelStage>("label") else {
            continue;
        };
        let ids: Vec<SessionId> = st
            .sessions
            .iter()
            .map(|x| SessionId::new(x).unwrap())
            .collect();
        let m = lake.read_labels(site, &r.session, &ids, None).unwrap();
        assert_eq!(m.len() as u64, st.points, "{}: labelled rows", r.session);
        let rows = m
            .xyz
            .iter()
            .zip(&m.label)
            .map(|(p, l)| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits(), l.to_bits()])
            .collect();
        out.push((r.session.to_string(), rows));
    }
    out
}

/// The tensors of a safetensors file.
fn tensors(path: &std::path::Path) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn max_abs_diff(a: &std::path::Path, b: &std::path::Path) -> f32 {
    let (a, b) = (tensors(a), tensors(b));
    assert_eq!(a.len(), b.len());
    a.iter()
        .map(|(name, ta)| {
            (ta - &b[name])
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .fold(0.0, f32::max)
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
            // Within the first half of an uninterrupted run: the other test of this file runs beside
            // this one, so durations vary; most kills must land before the job ends.
            let ms = 1 + next() % (durations[k].as_millis() as u64 / 2 + 20);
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
        let ms = 1 + next() % (prep_time.as_millis() as u64 / 2 + 20);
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

#[test]
fn killed_labels_and_trainings_leave_a_consistent_lake_and_model() {
    let env = Env::new();
    let clean = Env::new();
    let out = env.path("sim");
    let cfg = tiny_config();
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        "3",
        "--seed",
        "7",
        "--config",
        s(&cfg),
    ]);
    let site = SiteId::new("lot").unwrap();
    for e in [&env, &clean] {
        util::ingest_voxelised(e, &out, 0..3);
        e.ok(&["prep", "--site", "lot"]);
        e.ok(&["register", "--site", "lot"]);
    }
    let mut delays = Delays(0x9E37_79B9_7F4A_7C15);
    let mut kills = 0;

    // label: one commit of the labels, then the catalog; a kill leaves either run whole.
    let t = Instant::now();
    clean.ok(&["label", "--site", "lot"]);
    let label_time = t.elapsed();
    let want = label_bits(&clean.open_lake(), &site);
    assert_eq!(want.len(), 3);
    for _ in 0..KILLS {
        let after = delays.next_ms(label_time / 2);
        if run_and_kill(&env, &["label", "--site", "lot"], after) {
            kills += 1;
        }
        // Whatever the catalog says is labelled reads back whole and as an uninterrupted run.
        for got in label_bits(&env.open_lake(), &site) {
            assert!(want.contains(&got), "{}: labels after a kill", got.0);
        }
    }
    env.ok(&["label", "--site", "lot"]);
    assert_eq!(label_bits(&env.open_lake(), &site), want);
    let label_kills = kills;

    // train: checkpoints per epoch, model.json only once the model is whole.
    let train = |dir: &std::path::Path| -> Vec<String> {
        [
            "train",
            "--site",
            "lot",
            "--sessions",
            "s00",
            "--config",
            "tiny",
            "--epochs",
            "3",
            "--resume",
            "--out",
            s(dir),
        ]
        .map(String::from)
        .to_vec()
    };
    let clean_model = clean.path("model");
    let t = Instant::now();
    let args = train(&clean_model);
    clean.ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let train_time = t.elapsed();
    let model = env.path("model");
    let args = train(&model);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let info_path = model.join(lts_model::model_dir::INFO);
    for _ in 0..KILLS {
        // A third of a whole training: each attempt resumes, so later ones have less to do.
        let after = delays.next_ms(train_time / 3);
        if run_and_kill(&env, &args, after) {
            kills += 1;
        }
        if info_path.is_file() {
            // Only a finished training writes model.json, and it loads with its weights.
            let m = lts_model::model_dir::TrainedModel::load(&model, &candle_core::Device::Cpu)
                .unwrap_or_else(|e| panic!("{}: {e}", model.display()));
            assert_eq!(m.info.epochs, 3);
            break;
        }
        let state = model.join(lts_model::model_dir::STATE);
        if state.is_file() {
            // The state names a checkpoint that is there and whole.
            let st: lts_model::model_dir::TrainState =
                serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
            for f in lts_model::model_dir::checkpoint_files(st.epochs_done) {
                tensors(&model.join(f));
            }
        }
    }
    env.ok(&args); // finishes (or re-scores a finished model)
    let last = &lts_model::model_dir::checkpoint_files(3)[0];
    let d = max_abs_diff(&model.join(last), &clean_model.join(last));
    assert!(d < 1e-4, "weights after killed trainings differ by {d}");
    let w = lts_model::model_dir::WEIGHTS;
    let d = max_abs_diff(&model.join(w), &clean_model.join(w));
    assert!(
        d < 1e-4,
        "best weights after killed trainings differ by {d}"
    );
    env.ok(&["verify"]);
    let train_kills = kills - label_kills;
    eprintln!("{label_kills} label and {train_kills} train processes killed with SIGKILL");
    assert!(
        label_kills >= 2 && train_kills >= 2,
        "only {label_kills} label and {train_kills} train kills landed before the jobs ended"
    );
}
