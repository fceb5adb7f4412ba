//! The label's decay chosen from the data. Two recordings of one surface sample it at different
//! places, so a stable point's nearest neighbour in another session is about one point spacing
//! away; the decay is chosen so that such a point gets the label [`LABEL_AT_SPACING`], whatever
//! the spacing: `lambda = -ln(1 - LABEL_AT_SPACING) / spacing`. On the simulator's sessions at
//! 5 cm voxels (a spacing of 4.3 cm) that is about 5 per metre, the default it replaces.
//!
//! The spacing is the site's reference session's, as prep measured and recorded it, so every
//! session of a site is labelled with the same decay and adding a session does not change it.

use lts_core::{SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::stages::{PrepStage, RegisterStage};

use crate::labels::LabelParams;
use crate::stage::LabelStageError;

/// The label of a point one spacing from its nearest neighbour in another session.
pub const LABEL_AT_SPACING: f32 = 0.2;
/// The spacing is taken as at least this (metres): a cloud of duplicates must not give an
/// infinite decay.
pub const MIN_SPACING_M: f32 = 0.01;
/// The distance cap is where the label is this close to 1.
pub const CAP_TOLERANCE: f32 = 1e-4;

/// The decay for a point spacing (metres).
pub fn lambda_for_spacing(spacing_m: f32) -> f32 {
    -(1.0 - LABEL_AT_SPACING).ln() / spacing_m.max(MIN_SPACING_M)
}

/// The label parameters for a decay: the defaults, with the distance cap where the label is
/// within [`CAP_TOLERANCE`] of 1.
pub fn params_for_lambda(lambda: f32) -> LabelParams {
    LabelParams {
        lambda,
        max_distance_m: LabelParams::cap_for(lambda, CAP_TOLERANCE),
        ..LabelParams::default()
    }
}

/// Where a site's decay came from.
#[derive(Debug, Clone, PartialEq)]
pub enum DecaySource {
    /// Given by the user.
    Given,
    /// Chosen from the reference session's spacing.
    Spacing {
        /// The reference session.
        session: SessionId,
        /// Its spacing, metres.
        spacing_m: f64,
    },
    /// The default decay, and why nothing was measured (no reference session yet, or one
    /// prepared before prep recorded densities).
    Default {
        /// Why.
        reason: String,
    },
}

impl std::fmt::Display for DecaySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Given => write!(f, "given"),
            Self::Spacing { session, spacing_m } => write!(
                f,
                "from the spacing of {session}, {:.1} cm",
                spacing_m * 100.0
            ),
            Self::Default { reason } => write!(f, "the default: {reason}"),
        }
    }
}

/// The label parameters of `site`: `lambda` when given, else chosen from the spacing of the
/// site's reference session (the one its sessions are registered to; the first ingested before
/// any registration), with the distance cap following the decay.
pub fn site_params(
    lake: &Lake,
    site: &SiteId,
    lambda: Option<f32>,
) -> Result<(LabelParams, DecaySource), LabelStageError> {
    if let Some(l) = lambda {
        return Ok((params_for_lambda(l), DecaySource::Given));
    }
    let records = lake.sessions(Some(site))?;
    // Without a prepared reference the site cannot be labelled: the labelling says why.
    let default = |reason: String| (LabelParams::default(), DecaySource::Default { reason });
    let reference = records
        .iter()
        .find_map(|r| r.stage::<RegisterStage>("register").map(|s| s.reference))
        .or_else(|| records.first().map(|r| r.session.to_string()));
    let Some(reference) = reference else {
        return Ok(default(format!("site {site} has no session")));
    };
    let Some(record) = records.iter().find(|r| r.session.as_str() == reference) else {
        return Ok(default(format!(
            "the reference session {reference} is not in the catalog"
        )));
    };
    let Some(prep) = record.stage::<PrepStage>("prep") else {
        return Ok(default(format!(
            "the reference session {reference} is not prepared"
        )));
    };
    let session = record.session.clone();
    Ok(match prep.density {
        Some(d) => (
            params_for_lambda(lambda_for_spacing(d.spacing_m as f32)),
            DecaySource::Spacing {
                session,
                spacing_m: d.spacing_m,
            },
        ),
        None => default(format!(
            "{session} was prepared before prep measured densities (`lts prep --force` measures it)"
        )),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::label_value;

    #[test]
    fn a_point_one_spacing_away_gets_the_same_label_at_any_density() {
        for s in [0.02f32, 0.043, 0.1, 0.5] {
            let l = lambda_for_spacing(s);
            assert!((label_value(s, l) - LABEL_AT_SPACING).abs() < 1e-6, "{s}");
        }
        // The simulator's 5 cm sessions: about the old default of 5.
        assert!((lambda_for_spacing(0.043) - 5.19).abs() < 0.01);
        assert_eq!(lambda_for_spacing(0.0), lambda_for_spacing(MIN_SPACING_M));
    }

    #[test]
    fn the_cap_follows_the_decay() {
        let p = params_for_lambda(2.0);
        assert!((label_value(p.max_distance_m, 2.0) - (1.0 - CAP_TOLERANCE)).abs() < 1e-6);
        assert!(p.validate().is_ok());
    }

    #[test]
    fn a_site_takes_its_reference_sessions_spacing() {
        let dir = tempfile::tempdir().unwrap();
        let lake = Lake::open(dir.path().join("lake").to_str().unwrap()).unwrap();
        let site = SiteId::new("lot").unwrap();
        let (p, src) = site_params(&lake, &site, None).unwrap();
        assert_eq!(p, LabelParams::default());
        assert!(src.to_string().contains("has no session"), "{src}");
        for k in 0..2 {
            crate::testutil::add_session(&lake, &site, k, &[[0.0, 0.0]]);
        }
        let s00 = SessionId::new("s00").unwrap();
        let want = lts_core::density::Density::of(&lake.read_prepared(&site, &s00).unwrap().xyz)
            .unwrap()
            .spacing_m;
        let (p, src) = site_params(&lake, &site, None).unwrap();
        assert_eq!(
            src,
            DecaySource::Spacing {
                session: s00,
                spacing_m: want
            }
        );
        assert_eq!(p.lambda, lambda_for_spacing(want as f32));
        assert_eq!(p, params_for_lambda(p.lambda));
        assert!(
            src.to_string().starts_with("from the spacing of s00, "),
            "{src}"
        );
        let (given, src) = site_params(&lake, &site, Some(3.0)).unwrap();
        assert_eq!((given.lambda, src), (3.0, DecaySource::Given));
    }
}
