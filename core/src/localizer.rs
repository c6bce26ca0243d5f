//! Sequence localization: a discrete Bayes filter over the database's
//! entries and the direction of travel, fed one query descriptor and one
//! odometry reading per step.
//!
//! The state is two probabilities per entry, travelling forward (towards
//! later entries) and backward, in a caller-provided buffer of
//! [`Localizer::buffer_len`] floats, so that no heap and no large stack
//! array is needed. A step costs `O(N)` for the prediction and the estimate,
//! whatever the motion, and one search pass (`O(N * D)`) for the update.
//!
//! - **Route.** Entries are taken in database order, the order of the
//!   mapping drive (`weights-tool db build` keeps the rows of the map
//!   traversal in order); entry `i` sits at arc length `s_i`, the summed
//!   distances between consecutive positions.
//! - **Predict.** Each hypothesis moves by the travelled distance in its
//!   direction, spread evenly over the entries within `sqrt(3) sigma` of
//!   where it lands (a box with the odometry error's variance; the nearest
//!   entry when the box holds none). Then a share
//!   [`LocalizerConfig::turn_probability`] of each entry's mass changes
//!   direction, and a share [`LocalizerConfig::uniform_mix`] is spread over
//!   every entry and direction, so that a robot carried elsewhere is found
//!   again. The spreading runs on a difference array with compensated sums:
//!   two passes over the entries, whatever the distance or sigma (absolute
//!   error about `1e-7`).
//! - **Update.** With descriptor distances `d_i` (the square roots of the
//!   search's squared distances), `d_min` their minimum and
//!   `spread = mean(d) - d_min`, the likelihood is
//!   `floor + (1 - floor) exp(-(d_i - d_min) / (temperature * spread))`:
//!   scaled to the frame's own distances, so that it does not depend on the
//!   descriptors' scale, and bounded, so that one frame changes the odds of
//!   two hypotheses by at most `1 / floor`.
//! - **Estimate.** The entry of largest belief (both directions summed) in
//!   the heaviest stretch of the route within the database's positive radius
//!   of an entry, the lower index on a tie. Its confidence is the mass within the radius of its position: the
//!   filter's probability that the estimate is right. The estimate is
//!   reported when the confidence reaches
//!   [`LocalizerConfig::report_threshold`].

use crate::database::{Database, Entry};
use crate::error::{Error, Result};

/// How far the platform moved since the previous step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Motion {
    /// Odometry: `distance` metres along the direction of travel, with error
    /// of standard deviation `sigma` metres.
    Odometry {
        /// Travelled distance, metres (finite, >= 0).
        distance: f32,
        /// Standard deviation of its error, metres (finite, >= 0).
        sigma: f32,
    },
    /// No odometry: anything from 0 to this many metres along the direction
    /// of travel, all equally likely (finite, >= 0).
    MaxTravel(f32),
}

impl Motion {
    /// The box the motion spreads a hypothesis over: its centre and
    /// half-width in metres, or `InvalidArgument`.
    fn kernel(self) -> Result<(f32, f32)> {
        let ok = |v: f32| v.is_finite() && v >= 0.0;
        match self {
            Motion::Odometry { distance, sigma } if ok(distance) && ok(sigma) => {
                Ok((distance, SQRT_3 * sigma))
            }
            Motion::MaxTravel(r) if ok(r) => Ok((0.5 * r, 0.5 * r)),
            _ => Err(Error::InvalidArgument),
        }
    }
}

const SQRT_3: f32 = 1.732_050_8;

/// Parameters of the filter ([`LocalizerConfig::DEFAULT`] holds values
/// chosen on the demo's training towns).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LocalizerConfig {
    /// Likelihood temperature, relative to the frame's distance spread
    /// (finite, > 0).
    pub temperature: f32,
    /// Likelihood floor, in `(0, 1]`: the likelihood of the worst match
    /// relative to the best.
    pub likelihood_floor: f32,
    /// Share of the mass spread uniformly after each prediction, in `[0, 1)`.
    pub uniform_mix: f32,
    /// Share of each entry's mass that changes direction at each prediction,
    /// in `[0, 1]`.
    pub turn_probability: f32,
    /// The confidence from which an estimate is reported, in `[0, 1]`.
    pub report_threshold: f32,
}

impl LocalizerConfig {
    /// The parameters chosen on the demo's training towns (100-108, plain
    /// and kidnapped drives; the demo models at int8, odometry with a 2 %
    /// scale error) by `examples/demo-world/scripts/localize.sh tune`: the
    /// highest filter recall over every frame, and the report threshold at
    /// which 99 % of the reported frames were right. `docs/evaluation.md`
    /// says how to choose them for another map.
    pub const DEFAULT: LocalizerConfig = LocalizerConfig {
        temperature: 1.0,
        likelihood_floor: 0.1,
        uniform_mix: 1e-3,
        turn_probability: 1e-3,
        report_threshold: 0.96,
    };

    fn is_valid(&self) -> bool {
        let unit = |v: f32| (0.0..=1.0).contains(&v);
        self.temperature.is_finite()
            && self.temperature > 0.0
            && self.likelihood_floor > 0.0
            && self.likelihood_floor <= 1.0
            && (0.0..1.0).contains(&self.uniform_mix)
            && unit(self.turn_probability)
            && unit(self.report_threshold)
    }
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// The filter's estimate after a step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Entry index of the estimate.
    pub index: usize,
    /// That entry's place id, position and heading.
    pub entry: Entry,
    /// The belief's mass within the database's positive radius of the
    /// entry's position, in `[0, 1]`.
    pub confidence: f32,
    /// Whether the confidence reaches [`LocalizerConfig::report_threshold`].
    pub reported: bool,
    /// Whether travelling towards later entries is the likelier direction
    /// at the estimate.
    pub forward: bool,
}

/// A discrete Bayes filter over a database's entries and the direction of
/// travel. The [crate example](crate#example) runs one.
#[derive(Debug)]
pub struct Localizer<'d, 'b> {
    db: Database<'d>,
    config: LocalizerConfig,
    /// Forward then backward, `N` each.
    belief: &'b mut [f32],
    /// The last update's descriptor distances; the estimate's prefix sums.
    distance: &'b mut [f32],
    /// The prediction's difference array; the estimate's marginal belief.
    work: &'b mut [f32],
    /// Arc length of each entry, metres, non-decreasing.
    route: &'b mut [f32],
}

impl<'d, 'b> Localizer<'d, 'b> {
    /// Floats of buffer a filter over `entries` entries needs (`5 N`).
    pub const fn buffer_len(entries: usize) -> usize {
        entries.saturating_mul(5)
    }

    /// A filter over `db` with a uniform belief, in `buffer`.
    ///
    /// # Errors
    /// `BufferTooSmall` if `buffer` holds fewer than
    /// [`Localizer::buffer_len`] floats; `InvalidArgument` for a parameter
    /// out of range or a database of fewer than two entries (nothing to
    /// filter).
    pub fn new(db: Database<'d>, buffer: &'b mut [f32], config: LocalizerConfig) -> Result<Self> {
        let n = db.len();
        if !config.is_valid() || n < 2 {
            return Err(Error::InvalidArgument);
        }
        let buffer = buffer
            .get_mut(..Self::buffer_len(n))
            .ok_or(Error::BufferTooSmall)?;
        let (belief, rest) = buffer.split_at_mut(2 * n);
        let (distance, rest) = rest.split_at_mut(n);
        let (work, route) = rest.split_at_mut(n);
        let mut s = 0.0f32;
        let mut prev = db.entry(0)?.position;
        for (i, r) in route.iter_mut().enumerate() {
            let p = db.entry(i)?.position;
            let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
            s += libm::sqrtf(dx * dx + dy * dy);
            *r = s;
            prev = p;
        }
        if !s.is_finite() {
            return Err(Error::BadValue);
        }
        let mut filter = Localizer {
            db,
            config,
            belief,
            distance,
            work,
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

    /// The parameters.
    pub fn config(&self) -> &LocalizerConfig {
        &self.config
    }

    /// The belief: one probability per entry travelling forward, then one
    /// per entry travelling backward (`2 N` in all, summing to 1).
    pub fn belief(&self) -> &[f32] {
        self.belief
    }

    /// One step: predict with `motion` (none for the first frame), update
    /// with `query` (`scratch` as [`Database::top_k`] needs), and estimate.
    ///
    /// # Errors
    /// `InvalidArgument` for a motion out of range, the errors of
    /// [`Database::for_each_distance`] for the query (`WrongInputSize`,
    /// `NonFiniteInput`, `BufferTooSmall`), `BadValue` if a distance is not
    /// finite. On an error the belief is unchanged.
    pub fn step(
        &mut self,
        query: &[f32],
        scratch: &mut [i8],
        motion: Option<Motion>,
    ) -> Result<Estimate> {
        let kernel = motion.map(Motion::kernel).transpose()?;
        self.measure(query, scratch)?;
        if let Some((shift, half)) = kernel {
            self.spread(shift, half);
        }
        self.weigh();
        self.estimate()
    }

    /// Moves the belief with `motion`, as a step does before its update.
    ///
    /// # Errors
    /// `InvalidArgument` for a motion out of range (the belief unchanged).
    pub fn predict(&mut self, motion: Motion) -> Result<()> {
        let (shift, half) = motion.kernel()?;
        self.spread(shift, half);
        Ok(())
    }

    /// Multiplies the belief by the likelihood of `query` and normalises.
    ///
    /// # Errors
    /// As [`Localizer::step`]; on an error the belief is unchanged.
    pub fn update(&mut self, query: &[f32], scratch: &mut [i8]) -> Result<()> {
        self.measure(query, scratch)?;
        self.weigh();
        Ok(())
    }

    /// The descriptor distances of `query` to every entry, into `distance`.
    fn measure(&mut self, query: &[f32], scratch: &mut [i8]) -> Result<()> {
        let dist = &mut *self.distance;
        let mut finite = true;
        self.db.for_each_distance(query, scratch, |i, d| {
            let d = libm::sqrtf(d);
            finite &= d.is_finite();
            if let Some(slot) = dist.get_mut(i) {
                *slot = d;
            }
        })?;
        if finite {
            Ok(())
        } else {
            Err(Error::BadValue)
        }
    }

    /// The prediction: both directions shifted by `shift` metres over a box
    /// of half-width `half`, then the turns and the uniform mix.
    fn spread(&mut self, shift: f32, half: f32) {
        let n = self.route.len();
        let (forward, backward) = self.belief.split_at_mut(n);
        shift_box(self.route, forward, self.work, shift, half);
        shift_box(self.route, backward, self.work, -shift, half);
        let turn = self.config.turn_probability;
        let keep = 1.0 - self.config.uniform_mix;
        let mix = self.config.uniform_mix / (2 * n) as f32;
        for (f, b) in forward.iter_mut().zip(backward.iter_mut()) {
            let (fv, bv) = (*f, *b);
            *f = keep * (fv + turn * (bv - fv)) + mix;
            *b = keep * (bv + turn * (fv - bv)) + mix;
        }
    }

    /// Multiplies the belief by the likelihood of the measured distances
    /// and normalises.
    fn weigh(&mut self) {
        let dist = &*self.distance;
        let n = dist.len();
        let d_min = dist.iter().fold(f32::INFINITY, |m, &d| m.min(d));
        let mean = dist.iter().sum::<f32>() / n as f32;
        let t = self.config.temperature * (mean - d_min);
        let floor = self.config.likelihood_floor;
        let like = |d: f32| {
            if t > 0.0 && t.is_finite() {
                floor + (1.0 - floor) * libm::expf(-(d - d_min) / t)
            } else {
                1.0
            }
        };
        let mut total = 0.0f32;
        for (i, b) in self.belief.iter_mut().enumerate() {
            // Forward and backward hypotheses of entry `i % n` share its
            // distance.
            let d = dist.get(i % n).copied().unwrap_or(d_min);
            *b *= like(d);
            total += *b;
        }
        if total > 0.0 && total.is_finite() {
            self.belief.iter_mut().for_each(|b| *b /= total);
        } else {
            // No mass left where the query matches: restart from the
            // likelihood alone.
            for (i, b) in self.belief.iter_mut().enumerate() {
                *b = like(dist.get(i % n).copied().unwrap_or(d_min));
            }
            normalise(self.belief);
        }
    }

    /// The estimate of the current belief (see the [module docs](self)).
    ///
    /// # Errors
    /// None in practice: the index always names an entry of the database.
    pub fn estimate(&mut self) -> Result<Estimate> {
        let n = self.route.len();
        let (forward, backward) = self.belief.split_at(n);
        let marginal = &mut *self.work;
        for ((m, &f), &b) in marginal.iter_mut().zip(forward).zip(backward) {
            *m = f + b;
        }
        // Inclusive prefix sums of the marginal, then the window along the
        // route of each entry by two pointers.
        let prefix = &mut *self.distance;
        let mut sum = Compensated::default();
        for (p, &m) in prefix.iter_mut().zip(marginal.iter()) {
            sum.add(m);
            *p = sum.value();
        }
        let r = self.db.radius();
        let s = &*self.route;
        let (mut lo, mut hi) = (0usize, 0usize);
        let (mut heaviest, mut best) = ((0usize, 0usize), f32::NEG_INFINITY);
        for &si in s {
            while s.get(lo).is_some_and(|&v| v < si - r) {
                lo += 1;
            }
            while s.get(hi + 1).is_some_and(|&v| v <= si + r) {
                hi += 1;
            }
            let below = lo.checked_sub(1).and_then(|k| prefix.get(k)).copied();
            let window = prefix.get(hi).copied().unwrap_or(0.0) - below.unwrap_or(0.0);
            if window > best {
                (heaviest, best) = ((lo, hi), window);
            }
        }
        // The entry of largest belief in the heaviest window.
        let (mut index, mut peak) = (heaviest.0, f32::NEG_INFINITY);
        for (i, &m) in marginal
            .iter()
            .enumerate()
            .take(heaviest.1 + 1)
            .skip(heaviest.0)
        {
            if m > peak {
                (index, peak) = (i, m);
            }
        }
        let entry = self.db.entry(index)?;
        let r2 = r * r;
        let mut confidence = 0.0f32;
        for (j, &m) in marginal.iter().enumerate() {
            let p = self.db.entry(j)?.position;
            let (dx, dy) = (p[0] - entry.position[0], p[1] - entry.position[1]);
            if dx * dx + dy * dy <= r2 {
                confidence += m;
            }
        }
        let confidence = confidence.clamp(0.0, 1.0);
        let ahead = forward.get(index).copied().unwrap_or(0.0);
        let behind = backward.get(index).copied().unwrap_or(0.0);
        Ok(Estimate {
            index,
            entry,
            confidence,
            reported: confidence >= self.config.report_threshold,
            forward: ahead >= behind,
        })
    }
}

/// `dst` = `src` moved by `shift` metres along `route` (non-decreasing arc
/// lengths), each source's mass spread evenly over the entries within
/// `half` of where it lands, or put on the nearest entry when there are
/// none. Two passes: a difference array, then its compensated prefix sum.
fn shift_box(route: &[f32], src: &mut [f32], dst: &mut [f32], shift: f32, half: f32) {
    dst.fill(0.0);
    let n = route.len();
    let (mut lo, mut hi) = (0usize, 0usize);
    for (&sj, &mass) in route.iter().zip(src.iter()) {
        let t = sj + shift;
        // Landing points increase with `j`, so both ends only move forward.
        while route.get(lo).is_some_and(|&v| v < t - half) {
            lo += 1;
        }
        hi = hi.max(lo);
        while route.get(hi).is_some_and(|&v| v <= t + half) {
            hi += 1;
        }
        let (first, end, share) = if hi > lo {
            (lo, hi, mass / (hi - lo) as f32)
        } else {
            let nearest = match (lo.checked_sub(1), route.get(lo)) {
                (Some(k), Some(&v)) if route.get(k).is_some_and(|&u| t - u <= v - t) => k,
                (Some(k), None) => k,
                _ => lo,
            };
            (nearest, nearest + 1, mass)
        };
        if let Some(d) = dst.get_mut(first) {
            *d += share;
        }
        if let Some(d) = dst.get_mut(end) {
            *d -= share;
        }
    }
    let mut sum = Compensated::default();
    for (s, &d) in src.iter_mut().zip(dst.iter()).take(n) {
        sum.add(d);
        *s = sum.value().max(0.0);
    }
}

/// Kahan-Babuska (Neumaier) summation in `f32`.
#[derive(Clone, Copy, Default)]
struct Compensated {
    sum: f32,
    compensation: f32,
}

impl Compensated {
    fn add(&mut self, v: f32) {
        let t = self.sum + v;
        if libm::fabsf(self.sum) >= libm::fabsf(v) {
            self.compensation += (self.sum - t) + v;
        } else {
            self.compensation += (v - t) + self.sum;
        }
        self.sum = t;
    }

    fn value(&self) -> f32 {
        self.sum + self.compensation
    }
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
mod tests;
