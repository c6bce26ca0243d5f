//! Sequence localization: a discrete Bayes filter over the database's
//! entries, fed one query descriptor per step.
//!
//! The belief is one probability per entry, in a caller-provided buffer of
//! [`Localizer::buffer_len`] floats (belief, scratch, route), so that no heap
//! and no large stack array is needed. Each step costs `O(N * window)` for
//! the prediction and one search pass (`O(N * D)`) for the update.
//!
//! - **Route.** Entries are taken in database order, the order of the
//!   mapping drive (`weights-tool db build` keeps the rows of the map
//!   traversal in order); entry `i` sits at arc length `s_i`, the summed
//!   distances between consecutive positions. A jump between drives just adds
//!   its length.
//! - **Predict.** Each entry's mass spreads over the entries within reach
//!   along the route, in either direction, with the weights of the
//!   [`Motion`] model, normalised per source (mass is conserved); the window
//!   is found with two pointers over the sorted arc lengths. Then a floor
//!   mixes in a uniform `floor / N`, so that a lost filter can recover.
//! - **Update.** With squared distances `d_i` from the query, the likelihood
//!   is `exp(-(sqrt(d_i) - sqrt(d_min)) / T)` (`libm::expf`), `T` the
//!   temperature in descriptor-distance units; the belief is multiplied by
//!   it and normalised.
//!
//! The estimate is the entry of largest belief (the lower index on a tie).

use crate::error::{Error, Result};
use crate::matcher::{Database, Entry};

/// How far the platform may have moved since the previous step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Motion {
    /// At most this many metres along the route, any amount equally likely
    /// (a box kernel).
    MaxTravel(f32),
    /// Odometry: `distance` metres along the route, either direction, with
    /// Gaussian error `sigma` metres (the window reaches `distance + 3 sigma`).
    Odometry {
        /// Travelled distance, metres (>= 0).
        distance: f32,
        /// Standard deviation, metres (> 0).
        sigma: f32,
    },
}

impl Motion {
    /// The reach of the kernel in metres, or `InvalidArgument`.
    fn reach(self) -> Result<f32> {
        let ok = |v: f32| v.is_finite() && v >= 0.0;
        match self {
            Motion::MaxTravel(r) if ok(r) => Ok(r),
            Motion::Odometry { distance, sigma } if ok(distance) && ok(sigma) && sigma > 0.0 => {
                Ok(distance + 3.0 * sigma)
            }
            _ => Err(Error::InvalidArgument),
        }
    }

    /// The (unnormalised) weight of a move of `delta` metres along the
    /// route, floored so that every source keeps a positive total weight.
    fn weight(self, delta: f32) -> f32 {
        let w = match self {
            Motion::MaxTravel(_) => 1.0,
            Motion::Odometry { distance, sigma } => {
                let z = (delta - distance) / sigma;
                libm::expf(-0.5 * z * z)
            }
        };
        w.max(WEIGHT_FLOOR)
    }
}

/// Smallest motion weight inside the window: the source itself always lies
/// in its window, so its total weight is at least this (never zero).
const WEIGHT_FLOOR: f32 = 1e-20;

/// Parameters of the filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FilterConfig {
    /// Likelihood temperature `T` (descriptor-distance units, > 0).
    pub temperature: f32,
    /// Uniform mass mixed in after each prediction, in `[0, 1)`.
    pub floor: f32,
}

/// The filter's estimate after a step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Entry index of the largest belief.
    pub index: usize,
    /// That entry's place id, position and heading.
    pub entry: Entry,
    /// Its belief, in `[0, 1]`.
    pub belief: f32,
}

/// A discrete Bayes filter over a database's entries.
#[derive(Debug)]
pub struct Localizer<'d, 'b> {
    db: Database<'d>,
    config: FilterConfig,
    belief: &'b mut [f32],
    scratch: &'b mut [f32],
    route: &'b mut [f32],
}

impl<'d, 'b> Localizer<'d, 'b> {
    /// Floats of buffer a filter over `entries` entries needs (`3 N`).
    pub const fn buffer_len(entries: usize) -> usize {
        3 * entries
    }

    /// A filter over `db` with a uniform belief, in `buffer` (at least
    /// [`Localizer::buffer_len`] floats, else `BufferTooSmall`).
    pub fn new(db: Database<'d>, buffer: &'b mut [f32], config: FilterConfig) -> Result<Self> {
        let valid = config.temperature.is_finite()
            && config.temperature > 0.0
            && (0.0..1.0).contains(&config.floor);
        if !valid {
            return Err(Error::InvalidArgument);
        }
        let n = db.len();
        let buffer = buffer
            .get_mut(..Self::buffer_len(n))
            .ok_or(Error::BufferTooSmall)?;
        let (belief, rest) = buffer.split_at_mut(n);
        let (scratch, route) = rest.split_at_mut(n);
        let mut s = 0.0f32;
        let mut prev = db.entry(0)?.position;
        for (i, r) in route.iter_mut().enumerate() {
            let p = db.entry(i)?.position;
            let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
            s += libm::sqrtf(dx * dx + dy * dy);
            *r = s;
            prev = p;
        }
        let mut filter = Localizer {
            db,
            config,
            belief,
            scratch,
            route,
        };
        filter.reset();
        Ok(filter)
    }

    /// Forgets everything: a uniform belief.
    pub fn reset(&mut self) {
        let u = 1.0 / self.belief.len() as f32;
        self.belief.fill(u);
    }

    /// The belief, one probability per entry.
    pub fn belief(&self) -> &[f32] {
        self.belief
    }

    /// One step: predict with `motion` (none for the first frame), update
    /// with `query` (`scratch` as [`Database::top_k`] needs), and estimate.
    pub fn step(
        &mut self,
        query: &[f32],
        scratch: &mut [i8],
        motion: Option<Motion>,
    ) -> Result<Estimate> {
        if let Some(m) = motion {
            self.predict(m)?;
        }
        self.update(query, scratch)?;
        self.estimate()
    }

    /// Spreads the belief along the route with `motion` and mixes in the
    /// floor.
    pub fn predict(&mut self, motion: Motion) -> Result<()> {
        let reach = motion.reach()?;
        let n = self.belief.len();
        let s = &*self.route;
        // Pass 1: each source's share per unit weight, c_j = b_j / Z_j.
        let (mut lo, mut hi) = (0, 0);
        for j in 0..n {
            while s[lo] < s[j] - reach {
                lo += 1;
            }
            while hi + 1 < n && s[hi + 1] <= s[j] + reach {
                hi += 1;
            }
            let z: f32 = (lo..=hi).map(|i| motion.weight(abs(s[i] - s[j]))).sum();
            self.scratch[j] = self.belief[j] / z;
        }
        // Pass 2: b_i = sum over the sources in reach of c_j * w.
        let (mut lo, mut hi) = (0, 0);
        let mix = self.config.floor / n as f32;
        let keep = 1.0 - self.config.floor;
        for i in 0..n {
            while s[lo] < s[i] - reach {
                lo += 1;
            }
            while hi + 1 < n && s[hi + 1] <= s[i] + reach {
                hi += 1;
            }
            let mass: f32 = (lo..=hi)
                .map(|j| self.scratch[j] * motion.weight(abs(s[i] - s[j])))
                .sum();
            self.belief[i] = keep * mass + mix;
        }
        normalise(self.belief);
        Ok(())
    }

    /// Multiplies the belief by the likelihood of `query` and normalises.
    pub fn update(&mut self, query: &[f32], scratch: &mut [i8]) -> Result<()> {
        let dist = &mut *self.scratch;
        self.db.for_each_distance(query, scratch, |i, d| {
            if let Some(slot) = dist.get_mut(i) {
                *slot = libm::sqrtf(d);
            }
        })?;
        let d_min = dist.iter().fold(f32::INFINITY, |m, &d| m.min(d));
        let t = self.config.temperature;
        let like = |d: f32| {
            if d_min.is_finite() {
                libm::expf(-(d - d_min) / t)
            } else {
                1.0
            }
        };
        let mut total = 0.0f32;
        for (b, &d) in self.belief.iter_mut().zip(dist.iter()) {
            *b *= like(d);
            total += *b;
        }
        if !(total > 0.0 && total.is_finite()) {
            // The belief had no mass where the query matches: restart from
            // the likelihood alone.
            for (b, &d) in self.belief.iter_mut().zip(dist.iter()) {
                *b = like(d);
            }
        }
        normalise(self.belief);
        Ok(())
    }

    /// The entry of largest belief (the lower index on a tie).
    pub fn estimate(&self) -> Result<Estimate> {
        let (index, belief) =
            self.belief
                .iter()
                .enumerate()
                .fold((0, f32::NEG_INFINITY), |(bi, bv), (i, &v)| {
                    if v > bv {
                        (i, v)
                    } else {
                        (bi, bv)
                    }
                });
        Ok(Estimate {
            index,
            entry: self.db.entry(index)?,
            belief,
        })
    }
}

fn abs(v: f32) -> f32 {
    libm::fabsf(v)
}

/// Scales `v` to sum 1 (uniform if its sum is not positive and finite).
fn normalise(v: &mut [f32]) {
    let total: f32 = v.iter().sum();
    if total > 0.0 && total.is_finite() {
        v.iter_mut().for_each(|x| *x /= total);
    } else {
        let u = 1.0 / v.len() as f32;
        v.fill(u);
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::format::database::testing::{build, AlignedBlob};
    use crate::format::database::{Entries, Storage};
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    const DIM: usize = 16;
    const CONFIG: FilterConfig = FilterConfig {
        temperature: 0.5,
        floor: 0.01,
    };

    /// `n` random entries 5 m apart along the x axis.
    fn route(n: usize, seed: u32) -> (Vec<f32>, AlignedBlob) {
        let mut rng = Rng(seed);
        let mut desc = std::vec![0.0; n * DIM];
        rng.fill(&mut desc);
        let ids: Vec<u32> = (0..n as u32).collect();
        let pos: Vec<f32> = (0..n).flat_map(|i| [5.0 * i as f32, 0.0]).collect();
        let e = Entries {
            dim: DIM,
            descriptors: &desc,
            place_ids: &ids,
            positions: &pos,
            headings: None,
            radius: 10.0,
        };
        let blob = build(&e, Storage::F32);
        (desc, blob)
    }

    #[test]
    fn errors() {
        let (_, blob) = route(10, 3);
        let db = Database::from_blob(blob.bytes()).unwrap();
        let mut buf = std::vec![0.0; 29];
        assert_eq!(
            Localizer::new(db, &mut buf, CONFIG).err(),
            Some(Error::BufferTooSmall)
        );
        let mut buf = std::vec![0.0; Localizer::buffer_len(10)];
        for bad in [
            FilterConfig {
                temperature: 0.0,
                ..CONFIG
            },
            FilterConfig {
                temperature: f32::NAN,
                ..CONFIG
            },
            FilterConfig {
                floor: 1.0,
                ..CONFIG
            },
            FilterConfig {
                floor: -0.1,
                ..CONFIG
            },
        ] {
            assert_eq!(
                Localizer::new(db, &mut buf, bad).err(),
                Some(Error::InvalidArgument)
            );
        }
        let mut f = Localizer::new(db, &mut buf, CONFIG).unwrap();
        for m in [
            Motion::MaxTravel(-1.0),
            Motion::MaxTravel(f32::INFINITY),
            Motion::Odometry {
                distance: 1.0,
                sigma: 0.0,
            },
            Motion::Odometry {
                distance: -1.0,
                sigma: 1.0,
            },
            Motion::Odometry {
                distance: f32::NAN,
                sigma: 1.0,
            },
        ] {
            assert_eq!(f.predict(m), Err(Error::InvalidArgument), "{m:?}");
        }
        assert_eq!(
            f.update(&[0.0; DIM - 1], &mut []),
            Err(Error::WrongInputSize)
        );
        assert_eq!(
            f.update(&[f32::NAN; DIM], &mut []),
            Err(Error::NonFiniteInput)
        );
        // Failed calls leave the uniform belief.
        assert!(f.belief().iter().all(|&b| b == 0.1));
    }

    #[test]
    fn predict_conserves_mass_and_stays_within_reach() {
        let (_, blob) = route(50, 4);
        let db = Database::from_blob(blob.bytes()).unwrap();
        let mut buf = std::vec![0.0; Localizer::buffer_len(50)];
        let config = FilterConfig {
            floor: 0.0,
            ..CONFIG
        };
        let mut f = Localizer::new(db, &mut buf, config).unwrap();
        f.belief.fill(0.0);
        f.belief[20] = 1.0;
        // 12 m reach at 5 m spacing: entries 18 ..= 22, evenly.
        f.predict(Motion::MaxTravel(12.0)).unwrap();
        for (i, &b) in f.belief().iter().enumerate() {
            let want = if (18..=22).contains(&i) { 0.2 } else { 0.0 };
            assert!((b - want).abs() < 1e-6, "{i}: {b}");
        }
        // Odometry 10 m +- 1 m: the mass moves to entries 18 and 22 (either
        // direction), none stays.
        f.belief.fill(0.0);
        f.belief[20] = 1.0;
        f.predict(Motion::Odometry {
            distance: 10.0,
            sigma: 1.0,
        })
        .unwrap();
        let b = f.belief();
        assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert!(b[18] > 0.49 && b[22] > 0.49, "{:?}", &b[16..25]);
        assert!(b[20] < 1e-5 && b[19] < 1e-3 && b[21] < 1e-3);
        // Zero travel keeps the belief; the floor mixes in a uniform share.
        let mut buf = std::vec![0.0; Localizer::buffer_len(50)];
        let mut f = Localizer::new(db, &mut buf, CONFIG).unwrap();
        f.belief.fill(0.0);
        f.belief[7] = 1.0;
        f.predict(Motion::MaxTravel(0.0)).unwrap();
        assert!(
            (f.belief()[7] - (0.99 + 0.01 / 50.0)).abs() < 4e-6,
            "{:?}",
            &f.belief()[5..10]
        );
        assert!((f.belief()[8] - 0.01 / 50.0).abs() < 1e-8);
    }

    #[test]
    fn a_sequence_beats_single_frames() {
        let n = 200;
        let (desc, blob) = route(n, 9);
        let db = Database::from_blob(blob.bytes()).unwrap();
        let mut buf = std::vec![0.0; Localizer::buffer_len(n)];
        let mut f = Localizer::new(db, &mut buf, CONFIG).unwrap();
        let mut rng = Rng(77);
        let (mut single_ok, mut filter_ok, steps) = (0, 0, 60);
        for step in 0..steps {
            // Drive forward one entry (5 m) per step from entry 40; the
            // queries are so noisy that single frames often fail.
            let truth = 40 + step;
            let q: Vec<f32> = desc[truth * DIM..(truth + 1) * DIM]
                .iter()
                .map(|v| v + 1.2 * rng.f32())
                .collect();
            let single = db.top_k::<1>(&q, &mut []).unwrap()[0].index;
            let motion = (step > 0).then_some(Motion::Odometry {
                distance: 5.0,
                sigma: 2.0,
            });
            let est = f.step(&q, &mut [], motion).unwrap();
            assert!((f.belief().iter().sum::<f32>() - 1.0).abs() < 1e-4);
            assert!(est.belief > 0.0 && est.belief <= 1.0);
            assert_eq!(est.entry.place_id, est.index as u32);
            if step >= 5 {
                single_ok += usize::from(single == truth);
                filter_ok += usize::from(est.index == truth);
            }
        }
        std::println!("single frame {single_ok}/55, filter {filter_ok}/55");
        assert!(single_ok < 50, "queries too easy for the test: {single_ok}");
        assert!(
            filter_ok >= 53,
            "filter {filter_ok}/55 vs single {single_ok}/55"
        );
    }
}
