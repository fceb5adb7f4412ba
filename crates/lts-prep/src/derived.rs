//! The parameters of prep that follow the data. Where the configuration leaves them unset, the
//! ground filter's cloth resolution and the outlier filter's neighbourhood are chosen from the
//! session's point spacing and extent ([`Density`]); what was chosen, and from what, is returned
//! with the prepared map and recorded with the prep stage.
//!
//! The defaults they replace (a 0.5 m cloth, 20 neighbours) were set on the simulator's sessions
//! at 5 cm voxels (a spacing of 4.3 cm); the rules give those values there and follow the
//! spacing where it is coarser. Both rules are continuous, so two sessions of about the same
//! density get about the same parameters.

use std::collections::BTreeMap;

use lts_core::density::Density;
use serde::{Deserialize, Serialize};

/// The finest cloth chosen, metres: a denser cloud does not need a finer cloth to follow the
/// terrain under it.
pub const MIN_CLOTH_M: f64 = 0.5;
/// The cloth is at least this many spacings wide, so that its particles find points under them
/// on sparse ground.
pub const CLOTH_SPACINGS: f64 = 5.0;
/// The cloth has at most this many particles (its resolution grows on very large sites).
pub const MAX_CLOTH_PARTICLES: f64 = 4.0e6;
/// Neighbours of the outlier filter at the spacing of [`SOR_SPACING_M`] and finer.
pub const SOR_K: usize = 20;
/// The fewest neighbours the outlier filter is given: its mean and spread need some.
pub const SOR_K_MIN: usize = 8;
/// The spacing up to which the outlier filter takes [`SOR_K`] neighbours; coarser, it takes
/// fewer, so that they cover about the same area (a disc of about 12.5 cm radius), down to
/// [`SOR_K_MIN`].
pub const SOR_SPACING_M: f64 = 0.05;

/// The configuration key of the cloth resolution (as `lts prep --config` spells it).
pub const CLOTH_KEY: &str = "ground.csf.cloth_resolution_m";
/// The configuration key of the outlier filter's neighbours.
pub const SOR_K_KEY: &str = "sor.k";

/// The cloth resolution for a cloud of this density (the default without one), metres.
pub fn cloth_resolution_for(d: Option<&Density>) -> f64 {
    let Some(d) = d else { return MIN_CLOTH_M };
    let by_spacing = CLOTH_SPACINGS * d.spacing_m;
    let by_extent = (d.plan_area_m2() / MAX_CLOTH_PARTICLES).sqrt();
    MIN_CLOTH_M.max(by_spacing).max(by_extent)
}

/// The outlier filter's neighbours for a cloud of this density (the default without one).
pub fn sor_k_for(d: Option<&Density>) -> usize {
    let Some(d) = d else { return SOR_K };
    if d.spacing_m <= SOR_SPACING_M {
        return SOR_K;
    }
    let k = (SOR_K as f64 * (SOR_SPACING_M / d.spacing_m).powi(2)).round() as usize;
    k.clamp(SOR_K_MIN, SOR_K)
}

/// What prep chose from a cloud's points.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Derived {
    /// The density measured (none for fewer than two points).
    pub density: Option<Density>,
    /// Every parameter chosen from it, by its configuration key.
    pub chosen: BTreeMap<String, f64>,
    /// The ground's vertical, when the frame's z was tilted from it and the cloud was prepared
    /// levelled ([`crate::level`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level: Option<crate::level::Level>,
}

impl Derived {
    /// One line: the spacing and every choice, or that nothing was chosen.
    pub fn describe(&self) -> String {
        let choices: Vec<String> = self
            .chosen
            .iter()
            .map(|(k, v)| match k.as_str() {
                CLOTH_KEY => format!("cloth {v:.2} m"),
                SOR_K_KEY => format!("SOR k {v}"),
                _ => format!("{k} {v}"),
            })
            .collect();
        let spacing = self
            .density
            .map_or("too few points to measure".to_owned(), |d| {
                format!("spacing {:.1} cm", d.spacing_m * 100.0)
            });
        let chosen = if choices.is_empty() {
            format!("{spacing}; every parameter given")
        } else {
            format!("{spacing}: {} (from the data)", choices.join(", "))
        };
        match &self.level {
            Some(l) => format!(
                "{chosen}; the ground tilted {:.1} deg from the frame's z: prepared levelled",
                l.tilt_deg
            ),
            None => chosen,
        }
    }
}

impl crate::stage::PrepConfig {
    /// This configuration with every unset parameter chosen from `density`, and the choices.
    pub fn resolve(&self, density: Option<&Density>) -> (Self, Derived) {
        let mut out = self.clone();
        let mut chosen = BTreeMap::new();
        if out.ground.csf.cloth_resolution_m.is_none() {
            let r = cloth_resolution_for(density);
            out.ground.csf.cloth_resolution_m = Some(r);
            chosen.insert(CLOTH_KEY.to_owned(), r);
        }
        if out.sor.k.is_none() {
            let k = sor_k_for(density);
            out.sor.k = Some(k);
            chosen.insert(SOR_K_KEY.to_owned(), k as f64);
        }
        (
            out,
            Derived {
                density: density.copied(),
                chosen,
                level: None,
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::PrepConfig;

    fn density(spacing_m: f64, extent_m: [f64; 2]) -> Density {
        Density {
            points: 1000,
            spacing_m,
            sampled: 1000,
            extent_m,
        }
    }

    #[test]
    fn the_defaults_hold_at_the_spacing_they_were_set_for() {
        let d = density(0.043, [40.0, 30.0]);
        assert_eq!(cloth_resolution_for(Some(&d)), 0.5);
        assert_eq!(sor_k_for(Some(&d)), 20);
        assert_eq!(cloth_resolution_for(None), 0.5);
        assert_eq!(sor_k_for(None), 20);
        // Denser keeps them.
        let fine = density(0.01, [40.0, 30.0]);
        assert_eq!(cloth_resolution_for(Some(&fine)), 0.5);
        assert_eq!(sor_k_for(Some(&fine)), 20);
    }

    #[test]
    fn sparser_clouds_get_a_coarser_cloth_and_fewer_neighbours() {
        // 20 cm: five spacings of cloth, a sixteenth of the neighbours (clamped at 8).
        let d = density(0.2, [40.0, 30.0]);
        assert!((cloth_resolution_for(Some(&d)) - 1.0).abs() < 1e-12);
        assert_eq!(sor_k_for(Some(&d)), 8);
        // 7 cm: still the finest cloth; 20 * (5/7)^2 = 10.2 neighbours.
        let d = density(0.07, [40.0, 30.0]);
        assert_eq!(cloth_resolution_for(Some(&d)), 0.5);
        assert_eq!(sor_k_for(Some(&d)), 10);
        // 14 cm: 0.7 m.
        let d = density(0.14, [40.0, 30.0]);
        assert!((cloth_resolution_for(Some(&d)) - 0.7).abs() < 1e-12);
    }

    #[test]
    fn a_very_large_site_bounds_the_cloth() {
        // 4 x 4 km at 0.5 m would be 64 M particles: the cloth widens to 2 m (4 M).
        let d = density(0.04, [4000.0, 4000.0]);
        assert!((cloth_resolution_for(Some(&d)) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn given_parameters_are_kept_and_the_rest_recorded() {
        let d = density(0.2, [40.0, 30.0]);
        let mut cfg = PrepConfig::default();
        cfg.sor.k = Some(30);
        let (r, derived) = cfg.resolve(Some(&d));
        assert_eq!(r.sor.k, Some(30));
        assert_eq!(r.ground.csf.cloth_resolution_m, Some(1.0));
        assert_eq!(derived.chosen.len(), 1);
        assert_eq!(derived.chosen[CLOTH_KEY], 1.0);
        assert_eq!(derived.density, Some(d));
        assert!(
            derived.describe().contains("cloth 1.00 m"),
            "{}",
            derived.describe()
        );
        let (_, none) = r.resolve(Some(&d));
        assert!(none.chosen.is_empty());
    }
}
