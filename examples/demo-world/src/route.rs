//! The drive's path: street-centre waypoints joined by straight lines with rounded corners,
//! shifted into the right-hand lane, sampled densely and parameterised by arc length.

use crate::noise::rng_for;
use rand::Rng;
use std::f32::consts::TAU;

/// Spacing of the dense path samples, metres.
const STEP_M: f32 = 0.25;

/// A smooth drive path parameterised by arc length `s` in metres.
#[derive(Clone, Debug)]
pub struct Route {
    points: Vec<[f32; 2]>,
    cum: Vec<f32>,
}

impl Route {
    /// The path through `waypoints` (at least two; consecutive ones distinct, corners at least
    /// `2 * corner_radius` apart), with corners rounded to `corner_radius` and shifted
    /// `lane_offset` metres to the right of the direction of travel.
    pub fn new(waypoints: &[[f32; 2]], corner_radius: f32, lane_offset: f32) -> Self {
        let centre = rounded_polyline(waypoints, corner_radius);
        let n = centre.len();
        let points: Vec<[f32; 2]> = (0..n)
            .map(|i| {
                let (a, b) = (centre[i.saturating_sub(1)], centre[(i + 1).min(n - 1)]);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let l = (dx * dx + dy * dy).sqrt().max(1e-9);
                // Right of travel is (dy, -dx).
                [
                    centre[i][0] + dy / l * lane_offset,
                    centre[i][1] - dx / l * lane_offset,
                ]
            })
            .collect();
        let mut cum = Vec::with_capacity(n);
        let mut s = 0.0;
        for i in 0..n {
            if i > 0 {
                s += ((points[i][0] - points[i - 1][0]).powi(2)
                    + (points[i][1] - points[i - 1][1]).powi(2))
                .sqrt();
            }
            cum.push(s);
        }
        Self { points, cum }
    }

    /// Total length, metres.
    pub fn length(&self) -> f32 {
        *self.cum.last().unwrap_or(&0.0)
    }

    /// Position (x, y) and heading (radians, counter-clockwise from +x) at arc length `s`
    /// (clamped to the route).
    pub fn at(&self, s: f32) -> (f32, f32, f32) {
        let s = s.clamp(0.0, self.length());
        let i = self
            .cum
            .partition_point(|&c| c <= s)
            .clamp(1, self.cum.len() - 1);
        let (a, b) = (self.points[i - 1], self.points[i]);
        let span = (self.cum[i] - self.cum[i - 1]).max(1e-9);
        let f = (s - self.cum[i - 1]) / span;
        let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
        (a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, heading)
    }

    /// The dense path samples (for drawing).
    pub fn points(&self) -> &[[f32; 2]] {
        &self.points
    }
}

/// Straight segments joined by circular arcs, sampled every [`STEP_M`].
fn rounded_polyline(w: &[[f32; 2]], radius: f32) -> Vec<[f32; 2]> {
    let unit = |a: [f32; 2], b: [f32; 2]| {
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let l = (dx * dx + dy * dy).sqrt();
        [dx / l, dy / l]
    };
    let mut out = vec![w[0]];
    let line_to = |out: &mut Vec<[f32; 2]>, p: [f32; 2]| {
        let a = *out.last().unwrap_or(&p);
        let l = ((p[0] - a[0]).powi(2) + (p[1] - a[1]).powi(2)).sqrt();
        let n = (l / STEP_M).ceil() as usize;
        for k in 1..=n {
            let f = k as f32 / n as f32;
            out.push([a[0] + (p[0] - a[0]) * f, a[1] + (p[1] - a[1]) * f]);
        }
    };
    for i in 1..w.len() - 1 {
        let (a, b) = (unit(w[i - 1], w[i]), unit(w[i], w[i + 1]));
        let cross = a[0] * b[1] - a[1] * b[0];
        let turn = cross.atan2(a[0] * b[0] + a[1] * b[1]);
        if turn.abs() < 1e-3 {
            continue;
        }
        let d = radius * (turn.abs() * 0.5).tan();
        let t1 = [w[i][0] - a[0] * d, w[i][1] - a[1] * d];
        line_to(&mut out, t1);
        // Centre of the arc: left of travel for a left turn, right for a right turn.
        let sgn = turn.signum();
        let c = [t1[0] - a[1] * radius * sgn, t1[1] + a[0] * radius * sgn];
        let phi0 = (t1[1] - c[1]).atan2(t1[0] - c[0]);
        let n = ((turn.abs() * radius) / STEP_M).ceil() as usize;
        for k in 1..=n {
            let phi = phi0 + turn * k as f32 / n as f32;
            out.push([c[0] + radius * phi.cos(), c[1] + radius * phi.sin()]);
        }
    }
    line_to(&mut out, w[w.len() - 1]);
    out
}

/// A query drive's smooth lateral offset along the route: two sinusoids of random phase,
/// at most `max_m` metres either way.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LateralOffset {
    amplitudes: [f32; 2],
    wavelengths: [f32; 2],
    phases: [f32; 2],
    max_m: f32,
}

impl LateralOffset {
    /// No offset (the mapping drive).
    pub const ZERO: Self = Self {
        amplitudes: [0.0; 2],
        wavelengths: [1.0; 2],
        phases: [0.0; 2],
        max_m: 0.0,
    };

    /// A random profile with peaks of about `max_m` metres.
    pub fn random(seed: u64, tag: u64, max_m: f32) -> Self {
        let mut rng = rng_for(seed, 0x4C41_5445, tag);
        Self {
            amplitudes: [0.68 * max_m, 0.32 * max_m],
            wavelengths: [rng.gen_range(180.0..240.0), rng.gen_range(70.0..95.0)],
            phases: [rng.gen_range(0.0..TAU), rng.gen_range(0.0..TAU)],
            max_m,
        }
    }

    /// Offset to the left of travel at arc length `s`, metres.
    pub fn at(&self, s: f32) -> f32 {
        let v: f32 = (0..2)
            .map(|k| self.amplitudes[k] * (TAU * s / self.wavelengths[k] + self.phases[k]).sin())
            .sum();
        v.clamp(-self.max_m, self.max_m)
    }

    /// d(offset)/ds at `s`.
    pub fn slope(&self, s: f32) -> f32 {
        (self.at(s + 0.05) - self.at(s - 0.05)) / 0.1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn route_is_smooth_and_in_the_right_lane() {
        let route = Route::new(&[[0.0, 0.0], [50.0, 0.0], [50.0, 40.0]], 8.0, 1.0);
        // Straight 42 m, then a quarter arc: the right lane of a left turn is on the outside,
        // so its radius is 8 + 1, then 32 m north.
        let expect = 42.0 + 9.0 * std::f32::consts::FRAC_PI_2 + 32.0;
        assert!((route.length() - expect).abs() < 0.1, "{}", route.length());
        let (x, y, h) = route.at(10.0);
        assert!((x - 10.0).abs() < 1e-3 && (y + 1.0).abs() < 1e-3 && h.abs() < 1e-3);
        let (x, _, h) = route.at(route.length() - 1.0);
        assert!((x - 51.0).abs() < 1e-3 && (h - std::f32::consts::FRAC_PI_2).abs() < 1e-3);
        let mut last = route.at(0.0).2;
        let mut s = 0.5;
        while s < route.length() {
            let h = route.at(s).2;
            assert!((h - last).abs() < 0.1, "heading jumps at {s}");
            last = h;
            s += 0.5;
        }
    }

    #[test]
    fn lateral_offset_is_bounded_and_smooth() {
        let off = LateralOffset::random(1, 1, 2.5);
        let mut peak: f32 = 0.0;
        for k in 0..2000 {
            let s = k as f32 * 0.5;
            assert!(off.at(s).abs() <= 2.5);
            assert!(off.slope(s).abs() < 0.15);
            peak = peak.max(off.at(s).abs());
        }
        assert!(peak > 1.5, "peak {peak}");
    }
}
