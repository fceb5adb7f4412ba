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
    println!(
        "{} labelling of {} sessions (lambda {}) in {:.2} s{}; labels table version {}",
        rep.mode,
        rep.sessions.len(),
        params.lambda,
        rep.seconds,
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
    );
    Ok(())
}
