//! `lts label`.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_label::labels::LabelParams;
use lts_label::stage::label_site;

use crate::cli::LabelArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: LabelArgs) -> anyhow::Result<()> {
    let site = SiteId::new(&a.site).context("--site")?;
    let mut params = LabelParams::default();
    if let Some(l) = a.lambda {
        params.lambda = l;
        params.max_distance_m = LabelParams::cap_for(l, 1e-4);
    }
    params.validate().context("--lambda")?;
    let lake = ctx.open_lake()?;
    let rep = label_site(&lake, &site, &params, a.full)?;
    for (s, n) in rep.sessions.iter().zip(&rep.points) {
        println!("{site}/{s}: {n} points labelled");
    }
    println!("{}", summary(&rep, params.lambda, Some(rep.seconds)));
    Ok(())
}

/// One line on a labelling run: mode, sessions, lambda, the time when given, the sessions it
/// added, the labels table version.
pub(crate) fn summary(
    rep: &lts_label::stage::LabelReport,
    lambda: f32,
    seconds: Option<f64>,
) -> String {
    format!(
        "{} labelling of {} sessions (lambda {}){}{}; labels table version {}",
        rep.mode,
        rep.sessions.len(),
        lambda,
        seconds.map_or(String::new(), |s| format!(" in {s:.2} s")),
        if rep.added.is_empty() {
            String::new()
        } else {
            format!(
                ", added {}",
                rep.added
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        },
        rep.labels_version
    )
}
