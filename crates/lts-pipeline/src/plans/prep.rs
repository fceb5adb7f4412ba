//! Prep: ground, outliers and normals of the sessions of a site.

use lts_core::{Progress, SessionId, SiteId, Unit};
use lts_lake::Lake;
use lts_prep::stage::{PrepConfig, PrepReport, needs_prep, prep_session};

/// Which sessions of a site to prepare, with which parameters.
#[derive(Debug, Clone)]
pub struct PrepPlan {
    /// The site.
    pub site: SiteId,
    /// Only this session (prepared again even if it was).
    pub session: Option<SessionId>,
    /// Prepare again sessions prepared with the same parameters.
    pub force: bool,
    /// CSF, SOR and normal parameters.
    pub config: PrepConfig,
}

/// What a prep run did.
#[derive(Debug, Clone)]
pub struct PrepRun {
    /// Every session prepared now, in order.
    pub prepared: Vec<PrepReport>,
    /// Sessions left as they were (already prepared with these parameters).
    pub up_to_date: usize,
}

/// Prepares the sessions the plan selects, one commit each; `progress` counts sessions.
pub fn prep(lake: &Lake, plan: &PrepPlan, progress: &dyn Progress) -> anyhow::Result<PrepRun> {
    let site = &plan.site;
    let records = lake.sessions(Some(site))?;
    if records.is_empty() {
        anyhow::bail!("site {site} has no session in {}", lake.root());
    }
    let only = plan.session.as_ref();
    let selected: Vec<_> = records
        .iter()
        .filter(|r| only.is_none_or(|s| &r.session == s))
        .collect();
    let todo: Vec<_> = selected
        .iter()
        .copied()
        .filter(|r| only.is_some() || plan.force || needs_prep(r, &plan.config))
        .collect();
    if let Some(s) = only
        && todo.is_empty()
    {
        anyhow::bail!("session {s}: not a session of site {site}");
    }
    progress.phase("preparing", Some(todo.len() as u64), Unit::Items);
    let mut prepared = Vec::new();
    for r in &todo {
        progress.status(&format!("preparing {}", r.session));
        let rep = prep_session(lake, site, &r.session, &plan.config)?;
        progress.inc(1);
        prepared.push(rep);
    }
    progress.finish();
    Ok(PrepRun {
        // Only the sessions the plan selected: with `session`, the others were not looked at.
        up_to_date: selected.len() - todo.len(),
        prepared,
    })
}

/// One line on a prepared session: points, ground, outliers, time, and what was chosen from its
/// points.
pub fn session_line(site: &SiteId, rep: &PrepReport) -> String {
    format!(
        "prepared {site}/{}: {} points, {} ground, {} outliers in {:.1} s; {}",
        rep.session,
        rep.points,
        rep.ground,
        rep.outliers,
        rep.seconds,
        rep.derived.describe()
    )
}
