//! `lts history` on a simulated site where a building stands only in session 3: the tiles of
//! that building show it at that session, and no other tile does.

use std::collections::{BTreeMap, BTreeSet};

use crate::util::{Env, manifest_transforms, simulated_site};

#[test]
fn a_building_that_appears_in_session_3_shows_in_its_tiles_only() {
    let env = Env::new();
    let out = simulated_site(
        &env,
        serde_json::json!({"added_building_session": 3}),
        5,
        21,
    );
    env.ok(&["prep", "--site", "lot"]);
    env.ok(&["register", "--site", "lot"]);
    env.ok(&["label", "--site", "lot"]);
    let tile = 10.0;
    let json = env.ok(&[
        "history",
        "--site",
        "lot",
        "--tile-size",
        "10",
        "--format",
        "json",
    ]);
    let rows: Vec<serde_json::Value> = serde_json::from_str(&json).unwrap();
    assert!(!rows.is_empty());

    // Where the new building is: building points of s03's truth that s02's truth lacks, moved
    // into the reference frame (s00's) with the simulator's transforms.
    let transforms = manifest_transforms(&out);
    let w = |k: usize| transforms[&format!("s{k:02}")];
    let site_pts = |k: usize| -> Vec<[f64; 3]> {
        let t = lts_formats::ply::read_ply(&out.join(format!("s{k:02}.truth.ply"))).unwrap();
        let class = &t.scalar("class").unwrap().values;
        let inv = w(k).try_inverse().unwrap();
        t.xyz
            .iter()
            .zip(class)
            .filter(|(_, c)| **c == 1.0)
            .map(|(p, _)| {
                let q = inv * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
                [q.x, q.y, q.z]
            })
            .collect()
    };
    let before: BTreeSet<(i64, i64)> = site_pts(2)
        .iter()
        .map(|p| ((p[0] / 0.5).floor() as i64, (p[1] / 0.5).floor() as i64))
        .collect();
    let w0 = w(0);
    let mut new_per_tile: BTreeMap<(i64, i64), usize> = BTreeMap::new();
    for p in site_pts(3) {
        let c = ((p[0] / 0.5).floor() as i64, (p[1] / 0.5).floor() as i64);
        let near = (-2..=2).any(|dx| (-2..=2).any(|dy| before.contains(&(c.0 + dx, c.1 + dy))));
        if !near {
            let r = w0 * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0);
            *new_per_tile
                .entry(((r.x / tile).floor() as i64, (r.y / tile).floor() as i64))
                .or_default() += 1;
        }
    }
    let building: BTreeSet<(i64, i64)> = new_per_tile
        .iter()
        .filter(|(_, n)| **n >= 50)
        .map(|(t, _)| *t)
        .collect();
    assert!(
        !building.is_empty(),
        "the added building left no points: {new_per_tile:?}"
    );

    let key = |r: &serde_json::Value| {
        (
            (r["tile_x"].as_f64().unwrap() / tile).round() as i64,
            (r["tile_y"].as_f64().unwrap() / tile).round() as i64,
        )
    };
    let at =
        |t: (i64, i64), session: &str| rows.iter().find(|r| key(r) == t && r["session"] == session);
    // In its tiles, session 3 brings a jump of unstable points that no other session has.
    for t in &building {
        let s3 = at(*t, "s03").unwrap_or_else(|| panic!("no s03 row for tile {t:?}"));
        let u3 = s3["unstable_fraction"].as_f64().unwrap();
        let arrival = s3["mean_label_at_arrival"].as_f64().unwrap();
        eprintln!("building tile {t:?}: s03 unstable {u3:.3}, mean label at arrival {arrival:.3}");
        assert!(u3 >= 0.5, "tile {t:?}: {s3}");
        for other in ["s00", "s01", "s02", "s04"] {
            if let Some(r) = at(*t, other) {
                let u = r["unstable_fraction"].as_f64().unwrap();
                assert!(
                    u < u3 - 0.2,
                    "tile {t:?}: {other} is as unstable as s03 ({u} vs {u3})"
                );
            }
        }
    }
    // Nowhere else does session 3 stand out like that.
    for r in rows
        .iter()
        .filter(|r| r["session"] == "s03" && !building.contains(&key(r)))
    {
        let t = key(r);
        let u3 = r["unstable_fraction"].as_f64().unwrap();
        let others: Vec<f64> = ["s00", "s01", "s02", "s04"]
            .iter()
            .filter_map(|o| at(t, o))
            .map(|x| x["unstable_fraction"].as_f64().unwrap())
            .collect();
        if others.is_empty() || r["points"].as_u64().unwrap() < 100 {
            continue;
        }
        let max_other = others.iter().cloned().fold(0.0, f64::max);
        assert!(
            u3 < max_other + 0.35,
            "tile {t:?} changes at s03 although the building is not there: {u3} vs {max_other}"
        );
    }
}
