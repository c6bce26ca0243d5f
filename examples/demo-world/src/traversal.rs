//! The drives through the town and what differs between them: time of day (sun, sky),
//! parked cars (some removed, added or shifted), and the vehicle's lateral offset, heading noise
//! and along-track start.

use crate::geom::Vec3;
use crate::noise::{rng_for, sub_seed};
use crate::scene::{Material, Primitive};
use crate::town::ParkingSlot;
use rand::Rng;

/// One drive over the route.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Traversal {
    /// The mapping drive: its LiDAR sub-maps form the database.
    Map,
    /// Query drive `n` (from 1): the first at another time of day, the second overcast; the
    /// further ones alternate between those two kinds, with other sun directions.
    Query(u8),
}

const TAG_START: u64 = 0x5354_5254;

impl Traversal {
    /// The name used in `poses.csv` and `world.json`: `map`, `query` (drive 1), `query2`, ...
    pub fn name(self) -> String {
        match self {
            Traversal::Map => "map".into(),
            Traversal::Query(1) => "query".into(),
            Traversal::Query(n) => format!("query{n}"),
        }
    }

    /// Parses a name written by [`Traversal::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        let t = match name {
            "map" => Traversal::Map,
            "query" => Traversal::Query(1),
            _ => Traversal::Query(name.strip_prefix("query")?.parse().ok()?),
        };
        (t != Traversal::Query(0) && t.name() == name).then_some(t)
    }

    /// Position in a world's drives: 0 for the mapping drive, `n` for query drive `n`. Also
    /// what the drive's random choices are keyed by.
    pub fn index(self) -> usize {
        match self {
            Traversal::Map => 0,
            Traversal::Query(n) => n as usize,
        }
    }

    pub(crate) fn key(self) -> u64 {
        self.index() as u64
    }

    /// Along-track distance of the first pose from the route start, metres: fixed for the
    /// first two query drives, under 2 m and drawn from the seed for further ones.
    pub fn start_offset_m(self, seed: u64) -> f32 {
        match self {
            Traversal::Map => 0.0,
            Traversal::Query(1) => 1.0,
            Traversal::Query(2) => 0.6,
            Traversal::Query(_) => (sub_seed(seed, TAG_START, self.key()) % 1000) as f32 / 500.0,
        }
    }
}

/// Sun and sky of one drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lighting {
    /// Unit vector towards the sun.
    pub sun_dir: Vec3,
    /// Direct sun colour and strength.
    pub sun: [f32; 3],
    /// Ambient (sky) light on surfaces.
    pub ambient: [f32; 3],
    /// Sky colour straight up.
    pub zenith: [f32; 3],
    /// Sky colour at the horizon (also the distance haze).
    pub horizon: [f32; 3],
    /// Strength of the visible sun disc and glow (0 when overcast).
    pub sun_glow: f32,
}

impl Lighting {
    /// The lighting of a traversal: late morning (map), late afternoon (odd query drives),
    /// overcast morning (even ones). Sun azimuths vary a little with the seed, and more (with
    /// the elevation too) from the third query drive on.
    pub fn of(traversal: Traversal, seed: u64) -> Self {
        let jitter = |tag| (sub_seed(seed, tag, traversal.key()) % 1000) as f32 / 1000.0 - 0.5;
        let (azimuth_spread, elevation_spread) = match traversal {
            Traversal::Query(n) if n > 2 => (80.0, 12.0),
            _ => (20.0, 0.0),
        };
        let sun_dir = |azimuth: f32, elevation: f32| {
            Vec3::from_angles(
                (azimuth + azimuth_spread * jitter(TAG_SUN)).to_radians(),
                (elevation + elevation_spread * jitter(TAG_ELEVATION)).to_radians(),
            )
        };
        match traversal {
            Traversal::Map => Self {
                sun_dir: sun_dir(140.0, 50.0),
                sun: [1.0, 0.96, 0.88],
                ambient: [0.36, 0.40, 0.48],
                zenith: [0.22, 0.42, 0.82],
                horizon: [0.70, 0.80, 0.94],
                sun_glow: 1.0,
            },
            Traversal::Query(n) if n % 2 == 1 => Self {
                sun_dir: sun_dir(255.0, 16.0),
                sun: [1.15, 0.86, 0.58],
                ambient: [0.52, 0.46, 0.47],
                zenith: [0.26, 0.36, 0.66],
                horizon: [0.96, 0.74, 0.52],
                sun_glow: 1.0,
            },
            Traversal::Query(_) => Self {
                sun_dir: sun_dir(70.0, 28.0),
                sun: [0.22, 0.22, 0.23],
                ambient: [0.72, 0.73, 0.76],
                zenith: [0.55, 0.58, 0.64],
                horizon: [0.80, 0.81, 0.83],
                sun_glow: 0.0,
            },
        }
    }
}

const TAG_SUN: u64 = 0x0053_554E;
const TAG_ELEVATION: u64 = 0x454C_4556;
const TAG_CARS: u64 = 0x4341_5253;

/// A parked car's look and place.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Car {
    shift: f32,
    length: f32,
    width: f32,
    colour: [f32; 3],
}

fn random_car<R: Rng>(rng: &mut R, slack: f32) -> Car {
    const PAINT: [[f32; 3]; 9] = [
        [0.92, 0.92, 0.92],
        [0.08, 0.08, 0.09],
        [0.62, 0.63, 0.66],
        [0.70, 0.08, 0.08],
        [0.10, 0.22, 0.60],
        [0.12, 0.30, 0.18],
        [0.35, 0.35, 0.37],
        [0.90, 0.72, 0.10],
        [0.45, 0.25, 0.15],
    ];
    Car {
        shift: rng.gen_range(-slack..=slack),
        length: rng.gen_range(3.9..4.8),
        width: rng.gen_range(1.72..1.9),
        colour: PAINT[rng.gen_range(0..PAINT.len())],
    }
}

/// The car in each slot during a traversal (`None` = empty). The map drive fills slots at
/// random; a query drive starts from the map's cars and removes about a fifth, shifts about a
/// third by up to 1.2 m and parks new cars in about a quarter of the empty slots.
fn occupancy(slots: &[ParkingSlot], seed: u64, traversal: Traversal) -> Vec<Option<Car>> {
    slots
        .iter()
        .enumerate()
        .map(|(k, slot)| {
            let mut map_rng = rng_for(seed, TAG_CARS, k as u64);
            let fill = if slot.in_lot { 0.7 } else { 0.55 };
            let map_car = map_rng
                .gen_bool(fill)
                .then(|| random_car(&mut map_rng, slot.slack));
            if traversal == Traversal::Map {
                return map_car;
            }
            let mut rng = rng_for(seed, TAG_CARS + traversal.key(), k as u64);
            let r: f32 = rng.gen();
            match map_car {
                Some(_) if r < 0.2 => None,
                Some(car) if r < 0.52 => Some(Car {
                    shift: car.shift + rng.gen_range(-1.2..1.2),
                    ..car
                }),
                Some(car) => Some(car),
                None if r < 0.25 => Some(random_car(&mut rng, slot.slack)),
                None => None,
            }
        })
        .collect()
}

/// The primitives of the cars parked during a traversal.
pub fn parked_cars(slots: &[ParkingSlot], seed: u64, traversal: Traversal) -> Vec<Primitive> {
    let mut prims = Vec::new();
    for (slot, car) in slots.iter().zip(occupancy(slots, seed, traversal)) {
        let Some(car) = car else { continue };
        let (s, c) = slot.yaw.sin_cos();
        let (x, y) = (slot.x + c * car.shift, slot.y + s * car.shift);
        let (hl, hw) = (car.length * 0.5, car.width * 0.5);
        prims.push(Primitive::boxed(
            x,
            y,
            hl,
            hw,
            slot.yaw,
            0.18,
            0.95,
            Material::CarBody { colour: car.colour },
        ));
        // The cabin sits a little behind the middle.
        let (cx, cy) = (x - c * hl * 0.1, y - s * hl * 0.1);
        prims.push(Primitive::boxed(
            cx,
            cy,
            hl * 0.55,
            hw - 0.06,
            slot.yaw,
            0.95,
            1.45,
            Material::CarGlass,
        ));
    }
    prims
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_cars_differ_from_map_cars_but_mostly_agree() {
        let slots: Vec<ParkingSlot> = (0..400)
            .map(|i| ParkingSlot {
                x: i as f32 * 6.0,
                y: 0.0,
                yaw: 0.0,
                slack: 0.6,
                in_lot: false,
            })
            .collect();
        let map = occupancy(&slots, 3, Traversal::Map);
        let query = occupancy(&slots, 3, Traversal::Query(1));
        let same = map.iter().zip(&query).filter(|(a, b)| a == b).count();
        assert!(same > 200 && same < 360, "{same} of 400 slots unchanged");
        assert_eq!(map, occupancy(&slots, 3, Traversal::Map));
        assert_ne!(query, occupancy(&slots, 3, Traversal::Query(2)));
    }
}
