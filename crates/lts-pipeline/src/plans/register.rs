//! Register: every prepared session of a site aligned to its reference session.

use lts_core::{SessionId, SiteId};
use lts_lake::Lake;
use lts_prep::stage::{RegisterConfig, RegisterReport, register_site};

/// How to register a site.
#[derive(Debug, Clone)]
pub struct RegisterPlan {
    /// The site.
    pub site: SiteId,
    /// The reference session (default: the first ingested).
    pub reference: Option<SessionId>,
    /// ICP and global-search parameters.
    pub config: RegisterConfig,
    /// Register again sessions whose registration is up to date.
    pub force: bool,
}

/// What a registration run did: one report per session, and the sessions that failed.
#[derive(Debug, Clone)]
pub struct RegisterRun {
    /// Every session but the reference, in order.
    pub sessions: Vec<RegisterReport>,
}

impl RegisterRun {
    /// The sessions whose registration did not converge.
    pub fn failed(&self) -> Vec<String> {
        self.sessions
            .iter()
            .filter(|r| !r.stage.converged)
            .map(|r| r.session.to_string())
            .collect()
    }

    /// One line on a session's registration: translation, yaw (roll and pitch when `angles`),
    /// inliers, residual, and whether it failed or was kept.
    pub fn line(site: &SiteId, r: &RegisterReport, angles: bool) -> String {
        let t = r.stage.pose();
        let (roll, pitch, yaw) = t.rotation.euler_angles();
        format!(
            "{site}/{} -> {}: t = ({:+.3}, {:+.3}, {:+.3}) m, yaw {:+.3} deg{}, inliers {:.1} %, rmse {:.3} m{}",
            r.session,
            r.stage.reference,
            t.translation.x,
            t.translation.y,
            t.translation.z,
            yaw.to_degrees(),
            if angles {
                format!(
                    " (roll {:+.3}, pitch {:+.3})",
                    roll.to_degrees(),
                    pitch.to_degrees()
                )
            } else {
                match r.stage.start.as_deref() {
                    Some("global-search") => {
                        format!(" ({} from the global search)", r.stage.method)
                    }
                    _ => format!(" ({})", r.stage.method),
                }
            },
            100.0 * r.stage.inlier_ratio,
            r.stage.rmse_m,
            if !r.stage.converged {
                "  FAILED"
            } else if r.kept {
                "  (unchanged)"
            } else {
                ""
            }
        )
    }
}

/// Registers the site's sessions (one commit); a session that does not converge is recorded as
/// such and listed by [`RegisterRun::failed`].
pub fn register(lake: &Lake, plan: &RegisterPlan) -> anyhow::Result<RegisterRun> {
    let sessions = register_site(
        lake,
        &plan.site,
        plan.reference.as_ref(),
        &plan.config,
        plan.force,
    )?;
    Ok(RegisterRun { sessions })
}
