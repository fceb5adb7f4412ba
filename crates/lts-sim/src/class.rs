//! Semantic classes of the simulated site and whether each is movable.

use serde::{Deserialize, Serialize};

/// The class of a surface; the `u8` id is what `class` holds in `<session>.truth.ply`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[repr(u8)]
pub enum Class {
    /// The paved ground (z = 0).
    Ground = 0,
    /// Building facades and roofs.
    Building = 1,
    /// Light posts and poles.
    Pole = 2,
    /// Tree trunks.
    Trunk = 3,
    /// Tree crowns.
    Vegetation = 4,
    /// Fences along the site's edges.
    Fence = 5,
    /// Kerbs of the medians and walkways.
    Kerb = 6,
    /// Parked cars.
    Car = 7,
    /// Pedestrians.
    Pedestrian = 8,
    /// Bicycles.
    Bicycle = 9,
    /// Construction huts and containers (stable while present).
    Construction = 10,
    /// Street furniture: benches, bins, shelters, racks (the street generator).
    Furniture = 11,
}

impl Class {
    /// Every class, in id order.
    pub const ALL: [Class; 12] = [
        Class::Ground,
        Class::Building,
        Class::Pole,
        Class::Trunk,
        Class::Vegetation,
        Class::Fence,
        Class::Kerb,
        Class::Car,
        Class::Pedestrian,
        Class::Bicycle,
        Class::Construction,
        Class::Furniture,
    ];

    /// The numeric id.
    pub fn id(self) -> u8 {
        self as u8
    }

    /// The class with id `id`, if any.
    pub fn from_id(id: u8) -> Option<Class> {
        Self::ALL.get(id as usize).copied()
    }

    /// Lower-case name (as in the manifest).
    pub fn name(self) -> &'static str {
        match self {
            Class::Ground => "ground",
            Class::Building => "building",
            Class::Pole => "pole",
            Class::Trunk => "trunk",
            Class::Vegetation => "vegetation",
            Class::Fence => "fence",
            Class::Kerb => "kerb",
            Class::Car => "car",
            Class::Pedestrian => "pedestrian",
            Class::Bicycle => "bicycle",
            Class::Construction => "construction",
            Class::Furniture => "furniture",
        }
    }

    /// True for the movable classes (car, pedestrian, bicycle): the truth's `dynamic` = 1.
    pub fn is_dynamic(self) -> bool {
        matches!(self, Class::Car | Class::Pedestrian | Class::Bicycle)
    }

    /// Relative reflectivity in [0, 1] used for the simulated intensity.
    pub fn reflectivity(self) -> f64 {
        match self {
            Class::Ground => 0.25,
            Class::Building => 0.45,
            Class::Pole => 0.55,
            Class::Trunk => 0.3,
            Class::Vegetation => 0.35,
            Class::Fence => 0.5,
            Class::Kerb => 0.6,
            Class::Car => 0.75,
            Class::Pedestrian => 0.3,
            Class::Bicycle => 0.4,
            Class::Construction => 0.65,
            Class::Furniture => 0.5,
        }
    }

    /// Colour in the top-down renders.
    pub fn color(self) -> [u8; 3] {
        match self {
            Class::Ground => [150, 150, 150],
            Class::Building => [200, 70, 50],
            Class::Pole => [255, 220, 0],
            Class::Trunk => [120, 80, 40],
            Class::Vegetation => [40, 160, 50],
            Class::Fence => [120, 60, 160],
            Class::Kerb => [230, 230, 230],
            Class::Car => [30, 110, 230],
            Class::Pedestrian => [255, 0, 160],
            Class::Bicycle => [0, 230, 230],
            Class::Construction => [255, 140, 0],
            Class::Furniture => [160, 110, 200],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_and_dynamic_classes() {
        for c in Class::ALL {
            assert_eq!(Class::from_id(c.id()), Some(c));
        }
        assert_eq!(Class::from_id(12), None);
        let dynamic: Vec<_> = Class::ALL.iter().filter(|c| c.is_dynamic()).collect();
        assert_eq!(dynamic, [&Class::Car, &Class::Pedestrian, &Class::Bicycle]);
    }
}
