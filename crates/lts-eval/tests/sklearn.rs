//! ROC AUC and ROC curve against scikit-learn on random data (skipped without Python and sklearn).

use std::process::Command;

use lts_eval::RocCurve;

const SCRIPT: &str = r#"
import json, sys
from sklearn.metrics import roc_auc_score, roc_curve
d = json.load(sys.stdin)
fpr, tpr, thr = roc_curve(d["truth"], d["scores"], drop_intermediate=False)
print(json.dumps({"auc": roc_auc_score(d["truth"], d["scores"]), "fpr": list(fpr), "tpr": list(tpr)}))
"#;

fn sklearn() -> bool {
    Command::new("python3")
        .args(["-c", "import sklearn"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

#[test]
fn roc_matches_scikit_learn_on_random_data() {
    if !sklearn() {
        eprintln!("skipping: python3 with scikit-learn not found (pip install scikit-learn)");
        return;
    }
    let mut s = 99u64;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    for (n, levels) in [(50, 0u32), (2000, 0), (2000, 20)] {
        let truth: Vec<bool> = (0..n).map(|_| next() < 0.3).collect();
        let scores: Vec<f32> = truth
            .iter()
            .map(|t| {
                let v = next() * 0.7 + if *t { 0.3 } else { 0.0 };
                if levels > 0 {
                    ((v * levels as f64).round() / levels as f64) as f32
                } else {
                    v as f32
                }
            })
            .collect();
        let input = serde_json::json!({
            "truth": truth.iter().map(|t| *t as u8).collect::<Vec<_>>(),
            "scores": scores.iter().map(|s| *s as f64).collect::<Vec<_>>(),
        });
        let mut child = Command::new("python3")
            .args(["-c", SCRIPT])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("python3");
        {
            use std::io::Write;
            let mut stdin = child.stdin.take().expect("stdin");
            stdin
                .write_all(input.to_string().as_bytes())
                .expect("write");
        }
        let out = child.wait_with_output().expect("python");
        assert!(out.status.success());
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
        let curve = RocCurve::new(&scores, &truth).expect("curve");
        let sk_auc = v["auc"].as_f64().expect("auc");
        assert!(
            (curve.auc() - sk_auc).abs() < 1e-12,
            "{} vs {sk_auc}",
            curve.auc()
        );
        let fpr: Vec<f64> = v["fpr"]
            .as_array()
            .expect("fpr")
            .iter()
            .map(|x| x.as_f64().expect("f"))
            .collect();
        let tpr: Vec<f64> = v["tpr"]
            .as_array()
            .expect("tpr")
            .iter()
            .map(|x| x.as_f64().expect("f"))
            .collect();
        assert_eq!(
            fpr.len(),
            curve.points.len(),
            "one point per distinct score, plus the origin"
        );
        for (k, p) in curve.points.iter().enumerate() {
            assert!(
                (p.fpr - fpr[k]).abs() < 1e-12 && (p.tpr - tpr[k]).abs() < 1e-12,
                "point {k}"
            );
        }
    }
}
