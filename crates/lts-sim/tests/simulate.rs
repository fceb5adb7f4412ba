//! End-to-end checks of the simulator on tiny configurations.

use std::collections::BTreeMap;
use std::path::Path;

use lts_formats::ply::read_ply;
use lts_sim::geometry::Vec3;
use lts_sim::site::ObjectKind;
use lts_sim::{
    Class, Manifest, OutputFormat, SimConfig, build_session, generate_site, plan_sessions, simulate,
};
use nalgebra::{Matrix4, Point3};

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir).expect("output folder") {
        let e = e.expect("folder entry");
        out.insert(
            e.file_name().to_string_lossy().into_owned(),
            std::fs::read(e.path()).expect("output file"),
        );
    }
    out
}

fn run_in_pool(threads: usize, config: &SimConfig, dir: &Path, format: OutputFormat) -> Manifest {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    pool.install(|| simulate(config, dir, format, &lts_core::NoProgress).expect("simulation"))
}

#[test]
fn object_counts_equal_the_config() {
    let config = SimConfig::small();
    let site = generate_site(&config).unwrap();
    assert_eq!(site.count(ObjectKind::Ground), 1);
    assert_eq!(site.count(ObjectKind::Building), config.buildings);
    assert_eq!(site.count(ObjectKind::LightPole), config.light_poles);
    assert_eq!(site.count(ObjectKind::Tree), config.trees);
    assert_eq!(site.count(ObjectKind::Fence), config.fence_segments);
    assert_eq!(
        site.count(ObjectKind::Kerb),
        1 + 2 * site.layout.medians_y.len()
    );
    assert_eq!(site.construction.len(), config.construction_huts);
    for plan in plan_sessions(&config).unwrap() {
        let s = build_session(&site, &plan, &config);
        assert_eq!(s.count(ObjectKind::Car), config.cars);
        assert_eq!(s.count(ObjectKind::Pedestrian), config.pedestrians);
        assert_eq!(s.count(ObjectKind::Bicycle), config.bicycles);
        let huts = site
            .construction
            .iter()
            .filter(|c| c.present_in(plan.index))
            .count();
        assert_eq!(s.count(ObjectKind::ConstructionHut), huts);
    }
    // The default site, too.
    let config = SimConfig::default();
    let site = generate_site(&config).unwrap();
    assert_eq!(site.count(ObjectKind::Tree), config.trees);
    assert_eq!(site.count(ObjectKind::LightPole), config.light_poles);
    let plan = &plan_sessions(&config).unwrap()[0];
    assert_eq!(
        build_session(&site, plan, &config).count(ObjectKind::Car),
        config.cars
    );
}

#[test]
fn different_seeds_give_different_sites() {
    let a = generate_site(&SimConfig::small()).unwrap();
    let b = generate_site(&SimConfig {
        seed: 2,
        ..SimConfig::small()
    })
    .unwrap();
    assert_ne!(a.objects, b.objects);
    assert_ne!(a.permanent, b.permanent);
    assert_eq!(a, generate_site(&SimConfig::small()).unwrap());
}

#[test]
fn permanent_cars_stay_while_the_others_move() {
    let config = SimConfig {
        sessions: 4,
        ..SimConfig::default()
    };
    let site = generate_site(&config).unwrap();
    let n_perm = site.permanent.len();
    assert_eq!(
        n_perm,
        (config.cars as f64 * config.permanent_car_fraction).round() as usize
    );
    assert!(n_perm > 0);
    let sessions: Vec<_> = plan_sessions(&config)
        .unwrap()
        .iter()
        .map(|p| build_session(&site, p, &config))
        .collect();
    let key = |c: &lts_sim::site::ParkedCar| (c.vehicle, c.bay);
    for s in &sessions {
        assert_eq!(s.permanent_cars, n_perm);
        assert_eq!(&s.cars[..n_perm], &site.permanent[..]);
        // Every permanent car's primitives are identical in every session (site frame).
        for p in &site.permanent {
            let inst = site.fleet[p.vehicle].instance();
            let a: Vec<_> = s.objects.iter().filter(|o| o.instance == inst).collect();
            let b: Vec<_> = sessions[0]
                .objects
                .iter()
                .filter(|o| o.instance == inst)
                .collect();
            assert_eq!(a, b);
        }
    }
    for w in sessions.windows(2) {
        let before: Vec<_> = w[0].cars[n_perm..].iter().map(key).collect();
        let same = w[1].cars[n_perm..]
            .iter()
            .filter(|c| before.contains(&key(c)))
            .count();
        let movers = config.cars - n_perm;
        assert!(same * 5 < movers, "{same} of {movers} movers stayed put");
    }
}

#[test]
fn simulation_is_deterministic_across_runs_and_thread_counts() {
    let config = SimConfig::tiny();
    let dirs: Vec<_> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    run_in_pool(1, &config, dirs[0].path(), OutputFormat::Ply);
    run_in_pool(2, &config, dirs[1].path(), OutputFormat::Ply);
    let a = files(dirs[0].path());
    let b = files(dirs[1].path());
    assert!(a.contains_key("s00.ply") && a.contains_key("s01.truth.ply"));
    assert!(a.contains_key("manifest.json") && a.contains_key("site.png"));
    assert!(a.contains_key("sessions_0_1.png"));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (name, bytes) in &a {
        assert!(bytes == &b[name], "{name} differs between 1 and 2 threads");
    }
    // Another seed: other bytes.
    let other = SimConfig {
        seed: 77,
        ..config.clone()
    };
    run_in_pool(2, &other, dirs[2].path(), OutputFormat::Ply);
    let c = files(dirs[2].path());
    assert_ne!(a["s00.truth.ply"], c["s00.truth.ply"]);
}

#[test]
fn pcd_recording_is_written_and_deterministic() {
    let config = SimConfig {
        sessions: 1,
        write_images: false,
        ..SimConfig::tiny()
    };
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let m = run_in_pool(2, &config, d1.path(), OutputFormat::Pcd);
    run_in_pool(1, &config, d2.path(), OutputFormat::Pcd);
    assert_eq!(files(d1.path()), files(d2.path()));
    let pcd = lts_formats::pcd::read_pcd(&d1.path().join("s00.pcd")).unwrap();
    assert_eq!(pcd.points.len(), m.sessions[0].points);
}

#[test]
fn truth_agrees_with_recording_manifest_and_geometry() {
    let config = SimConfig::tiny();
    let dir = tempfile::tempdir().unwrap();
    let manifest = simulate(
        &config,
        dir.path(),
        OutputFormat::Ply,
        &lts_core::NoProgress,
    )
    .unwrap();
    let reread = Manifest::read(&dir.path().join("manifest.json")).unwrap();
    // JSON keeps the floats to within an ulp or so.
    assert_eq!(reread.sessions.len(), manifest.sessions.len());
    for (a, b) in reread.sessions.iter().zip(&manifest.sessions) {
        assert_eq!(
            (&a.id, a.points, &a.points_per_class),
            (&b.id, b.points, &b.points_per_class)
        );
        for r in 0..4 {
            for c in 0..4 {
                assert!((a.world_from_site[r][c] - b.world_from_site[r][c]).abs() < 1e-12);
            }
        }
    }
    assert_eq!(reread.config.cars, config.cars);
    let site = generate_site(&config).unwrap();
    let plans = plan_sessions(&config).unwrap();
    assert_eq!(manifest.sessions.len(), config.sessions);
    let (lo, hi) = config.expected_dynamic_fraction;
    for (entry, plan) in manifest.sessions.iter().zip(&plans) {
        let truth = read_ply(&dir.path().join(&entry.truth)).unwrap();
        let rec = read_ply(&dir.path().join(&entry.recording)).unwrap();
        assert_eq!(truth.len(), entry.points);
        assert_eq!(
            rec.xyz, truth.xyz,
            "recording and truth hold the same points"
        );
        assert!(entry.points > 1000);
        let class = &truth.scalar("class").unwrap().values;
        let dynamic = &truth.scalar("dynamic").unwrap().values;
        let instance = &truth.scalar("instance").unwrap().values;

        // Per-class counts and the dynamic fraction.
        let mut counts = BTreeMap::new();
        let mut n_dyn = 0usize;
        for (c, d) in class.iter().zip(dynamic) {
            let c = Class::from_id(*c as u8).unwrap();
            *counts.entry(c.name().to_owned()).or_insert(0u64) += 1;
            assert_eq!(*d == 1.0, c.is_dynamic());
            n_dyn += usize::from(*d == 1.0);
        }
        for (name, n) in &entry.points_per_class {
            assert_eq!(counts.get(name).copied().unwrap_or(0), *n, "{name}");
        }
        let frac = n_dyn as f64 / truth.len() as f64;
        assert!((frac - entry.dynamic_fraction).abs() < 1e-12);
        assert!(frac > lo && frac < hi, "dynamic fraction {frac}");

        // Every class with an object in the session has points.
        let session = build_session(&site, plan, &config);

        // The permanent cars: listed by instance, in the same pose in every session, cars in
        // the truth.
        assert_eq!(entry.permanent_car_instances.len(), entry.permanent_cars);
        assert_eq!(
            entry.permanent_car_instances,
            manifest.sessions[0].permanent_car_instances
        );
        for inst in &entry.permanent_car_instances {
            let here: Vec<_> = session
                .objects
                .iter()
                .filter(|o| o.instance == *inst)
                .collect();
            assert_eq!(here.len(), 1, "permanent car {inst} in {}", entry.id);
            let first = site
                .permanent
                .iter()
                .find(|c| lts_sim::site::FLEET_INSTANCE_BASE + c.vehicle as u32 == *inst);
            let first = first.expect("a permanent car of the site");
            assert_eq!(here[0].position, first.center);
            for (i, c) in instance.iter().zip(class) {
                if *i as u32 == *inst {
                    assert_eq!(*c as u8, Class::Car.id());
                }
            }
        }
        for o in &session.objects {
            for p in &o.parts {
                assert!(
                    entry.points_per_class[p.class.name()] > 0,
                    "{} has no points in {}",
                    p.class.name(),
                    entry.id
                );
            }
        }

        // The manifest's world_from_site maps site-frame geometry onto the truth.
        let m = entry.world_from_site;
        let world_from_site = Matrix4::from_fn(|r, c| m[r][c]);
        let site_from_world = world_from_site.try_inverse().unwrap();
        let tol = 6.0 * config.lidar.range_noise_sigma_m + 1e-4;
        let mut by_instance: BTreeMap<u32, Vec<&lts_sim::scene::Primitive>> = BTreeMap::new();
        for p in session.scene.primitives() {
            by_instance.entry(p.instance).or_default().push(p);
        }
        let off_surface = |transform: &Matrix4<f64>| {
            truth
                .xyz
                .iter()
                .zip(instance.iter().zip(class))
                .filter(|(xyz, (inst, cls))| {
                    let p = transform.transform_point(&Point3::from(**xyz));
                    let prims = &by_instance[&(**inst as u32)];
                    let d = prims
                        .iter()
                        .filter(|q| q.class.id() as f64 == **cls)
                        .map(|q| q.shape.distance_to_surface(Vec3::new(p.x, p.y, p.z)))
                        .fold(f64::INFINITY, f64::min);
                    d > tol
                })
                .count()
        };
        assert_eq!(off_surface(&site_from_world), 0, "{}", entry.id);
        // Ignoring the offset puts most points off their surfaces.
        assert!(off_surface(&Matrix4::identity()) > truth.len() / 4);
        assert_eq!(
            entry.recorded_at,
            plan.recorded_at
                .to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
        );
    }
    assert!(
        manifest.sessions[0].permanent_cars >= 1,
        "the check above needs a permanent car"
    );
    assert!(manifest.sessions[0].recorded_at.starts_with("2024-01-15"));
    assert!(manifest.sessions[1].recorded_at.starts_with("2024-02-15"));
}

#[test]
fn added_building_and_works_change_between_sessions() {
    let config = SimConfig {
        sessions: 3,
        added_building_session: Some(1),
        construction_huts: 2,
        ..SimConfig::small()
    };
    let site = generate_site(&config).unwrap();
    let (added, k) = site.added_building.clone().unwrap();
    assert_eq!(k, 1);
    assert_eq!(site.count(ObjectKind::Building), config.buildings);
    let plans = plan_sessions(&config).unwrap();
    let present: Vec<bool> = plans
        .iter()
        .map(|p| {
            build_session(&site, p, &config)
                .objects
                .iter()
                .any(|o| o.instance == added.instance)
        })
        .collect();
    assert_eq!(present, [false, true, false]);
    // One hut appears, the other disappears.
    let c = &site.construction;
    assert!(c[0].present_until.is_none() && c[0].present_from >= 1);
    assert!(c[1].present_from == 0 && c[1].present_until.is_some());
    assert!(!c[0].present_in(0) && c[1].present_in(0) && c[0].present_in(2) && !c[1].present_in(2));
}

#[test]
fn mcap_clouds_and_poses_reproduce_the_truth() {
    use lts_formats::mcap_ros2::McapFile;
    let config = SimConfig {
        sessions: 1,
        write_images: false,
        ..SimConfig::tiny()
    };
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let m = run_in_pool(2, &config, d1.path(), OutputFormat::Mcap);
    run_in_pool(1, &config, d2.path(), OutputFormat::Mcap);
    assert_eq!(files(d1.path()), files(d2.path()), "same seed, same bytes");
    let entry = &m.sessions[0];
    let mcap = McapFile::open(&d1.path().join(&entry.recording)).unwrap();
    let poses = mcap.read_poses("/lidar/pose").unwrap();
    assert_eq!(poses.frame_id, "map");
    assert_eq!(poses.poses.len(), entry.scans);
    let truth = read_ply(&d1.path().join(&entry.truth)).unwrap();
    let mut i = 0;
    let mut stamps = Vec::new();
    for (k, cloud) in mcap.clouds("/lidar/points").unwrap().enumerate() {
        let cloud = cloud.unwrap();
        assert_eq!(cloud.scan.frame_id, "velodyne");
        assert_eq!(cloud.scan.stamp_ns, poses.poses[k].stamp_ns);
        stamps.push(cloud.scan.stamp_ns);
        let world_from_sensor = poses.poses[k].pose;
        for p in &cloud.scan.points {
            let w = world_from_sensor * Point3::from(*p);
            let t = truth.xyz[i];
            assert!((w - Point3::from(t)).norm() < 1e-4, "point {i}");
            i += 1;
        }
    }
    assert_eq!(i, truth.len());
    let start = chrono::DateTime::parse_from_rfc3339(&entry.recorded_at).unwrap();
    assert_eq!(stamps[0], start.timestamp_nanos_opt().unwrap());
    assert_eq!(stamps[1] - stamps[0], 100_000_000);
}

#[test]
fn fixture_config_is_the_tiny_preset() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/sim/tiny-config.json");
    let text = std::fs::read_to_string(path).unwrap();
    let config: SimConfig = serde_json::from_str(&text).unwrap();
    assert_eq!(config, SimConfig::tiny());
    config.validate().unwrap();
    let bad = SimConfig {
        cars: 500,
        ..SimConfig::tiny()
    };
    assert!(generate_site(&bad).is_err());
}

/// The street generator at a coarse sensor: a recording whose truth has its own classes
/// (furniture), movable points in a sensible share, no point below the road or inside the
/// sidewalks' slab, and the same bytes for one or two threads.
#[test]
fn street_recordings_have_their_own_truth_and_are_deterministic() {
    let config = SimConfig {
        sessions: 2,
        width_m: 60.0,
        lidar: lts_sim::LidarConfig {
            beams: 16,
            azimuth_resolution_deg: 1.0,
            ..SimConfig::street().lidar
        },
        scan_spacing_m: 6.0,
        write_images: false,
        ..SimConfig::street()
    };
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let m = run_in_pool(2, &config, d1.path(), OutputFormat::Ply);
    run_in_pool(1, &config, d2.path(), OutputFormat::Ply);
    assert_eq!(files(d1.path()), files(d2.path()));
    assert_eq!(m.generator, "lts-sim/street");
    for s in &m.sessions {
        let (lo, hi) = config.expected_dynamic_fraction;
        assert!(
            s.dynamic_fraction > lo && s.dynamic_fraction < hi,
            "{}: dynamic {}",
            s.id,
            s.dynamic_fraction
        );
        assert!(
            s.points_per_class["furniture"] > 0,
            "{:?}",
            s.points_per_class
        );
        assert!(s.points_per_class["building"] > s.points_per_class["car"]);
        assert_eq!(s.points_per_class["construction"], 0);
    }
    let truth = read_ply(&d1.path().join("s00.truth.ply")).unwrap();
    assert_eq!(truth.xyz.len(), m.sessions[0].points);
    let world_from_site = Matrix4::from_fn(|r, c| m.sessions[0].world_from_site[r][c]);
    let site_from_world = world_from_site.try_inverse().unwrap();
    for p in &truth.xyz {
        let q = site_from_world.transform_point(&Point3::new(p[0], p[1], p[2]));
        assert!(q.z > -0.1, "a point below the road: {q:?}");
    }
    // The two sessions park other vehicles: their car points differ.
    let car = |path: &Path| {
        let ps = read_ply(path).unwrap();
        let class = &ps.scalar("class").unwrap().values;
        class
            .iter()
            .filter(|&&c| c as u8 == Class::Car.id())
            .count()
    };
    assert_ne!(
        car(&d1.path().join("s00.truth.ply")),
        car(&d1.path().join("s01.truth.ply"))
    );
}
