//! Straight-line motion as GRBL's planner shapes it: a trapezoidal speed
//! profile along the line, its top speed and acceleration limited so that
//! no axis exceeds its `$11x` rate or `$12x` acceleration.
//!
//! The driver uses it to bound how long a move may take; the simulator to
//! move its carriage (both from rest to rest: GRBL would blend the corners
//! of queued jogs, so a path takes at most the sum of its segments).

use crate::protocol::Axes;

/// A speed profile along a line: accelerate, cruise, decelerate to rest.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trapezoid {
    /// Speed at the start, mm/s (0 from rest; a braking profile starts fast).
    pub start_speed: f64,
    /// Top speed reached, mm/s.
    pub peak_speed: f64,
    /// Acceleration and deceleration, mm/s².
    pub accel: f64,
    /// Seconds accelerating.
    pub t_accel: f64,
    /// Seconds at the top speed.
    pub t_cruise: f64,
    /// Seconds decelerating.
    pub t_decel: f64,
}

impl Trapezoid {
    /// From rest over `length` mm to rest, at most `max_speed` mm/s with
    /// `accel` mm/s²: `d/v + v/a` if the top speed is reached
    /// (`d ≥ v²/a`), else `2√(d/a)`.
    pub fn rest_to_rest(length: f64, max_speed: f64, accel: f64) -> Self {
        if !(length > 0.0 && max_speed > 0.0 && accel > 0.0) {
            return Self::still();
        }
        let (peak, t_cruise) = if length >= max_speed * max_speed / accel {
            (max_speed, length / max_speed - max_speed / accel)
        } else {
            ((accel * length).sqrt(), 0.0)
        };
        Self {
            start_speed: 0.0,
            peak_speed: peak,
            accel,
            t_accel: peak / accel,
            t_cruise,
            t_decel: peak / accel,
        }
    }

    /// Decelerating from `speed` to rest at `accel` (a hold or jog cancel).
    pub fn braking(speed: f64, accel: f64) -> Self {
        if !(speed > 0.0 && accel > 0.0) {
            return Self::still();
        }
        Self {
            start_speed: speed,
            peak_speed: speed,
            accel,
            t_accel: 0.0,
            t_cruise: 0.0,
            t_decel: speed / accel,
        }
    }

    fn still() -> Self {
        Self {
            start_speed: 0.0,
            peak_speed: 0.0,
            accel: 1.0,
            t_accel: 0.0,
            t_cruise: 0.0,
            t_decel: 0.0,
        }
    }

    /// Seconds from start to rest.
    pub fn duration(&self) -> f64 {
        self.t_accel + self.t_cruise + self.t_decel
    }

    /// The whole distance, mm.
    pub fn length(&self) -> f64 {
        self.distance_at(self.duration())
    }

    /// Distance covered `t` seconds after the start, mm.
    pub fn distance_at(&self, t: f64) -> f64 {
        let t = t.clamp(0.0, self.duration());
        let (v0, vp, a) = (self.start_speed, self.peak_speed, self.accel);
        let ta = t.min(self.t_accel);
        let mut d = v0 * ta + 0.5 * a * ta * ta;
        let tc = (t - self.t_accel).clamp(0.0, self.t_cruise);
        d += vp * tc;
        let td = (t - self.t_accel - self.t_cruise).clamp(0.0, self.t_decel);
        d + vp * td - 0.5 * a * td * td
    }

    /// Speed `t` seconds after the start, mm/s.
    pub fn speed_at(&self, t: f64) -> f64 {
        if t < 0.0 || t >= self.duration() {
            return 0.0;
        }
        if t < self.t_accel {
            self.start_speed + self.accel * t
        } else if t < self.t_accel + self.t_cruise {
            self.peak_speed
        } else {
            (self.peak_speed - self.accel * (t - self.t_accel - self.t_cruise)).max(0.0)
        }
    }
}

/// A straight move between two machine positions.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearMove {
    /// Start, mm.
    pub from: Axes,
    /// End, mm.
    pub to: Axes,
    /// Speed along the line over time.
    pub profile: Trapezoid,
}

impl LinearMove {
    /// Plans `from` → `to` at `feed_mm_min` like GRBL's planner: the
    /// speed along the line and its acceleration are cut so that each
    /// axis stays within its `max_rate_mm_min` and `accel_mm_s2`.
    pub fn plan(
        from: Axes,
        to: Axes,
        feed_mm_min: f64,
        max_rate_mm_min: Axes,
        accel_mm_s2: Axes,
    ) -> Self {
        let delta = [to[0] - from[0], to[1] - from[1], to[2] - from[2]];
        let length = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
        let (mut speed, mut accel) = (feed_mm_min / 60.0, f64::INFINITY);
        if length > 0.0 {
            for i in 0..3 {
                let share = delta[i].abs() / length;
                if share > 1e-12 {
                    speed = speed.min(max_rate_mm_min[i] / 60.0 / share);
                    accel = accel.min(accel_mm_s2[i] / share);
                }
            }
        }
        Self {
            from,
            to,
            profile: Trapezoid::rest_to_rest(length, speed, accel),
        }
    }

    /// Seconds from start to rest.
    pub fn duration(&self) -> f64 {
        self.profile.duration()
    }

    /// Length of the line, mm.
    pub fn length(&self) -> f64 {
        let d: f64 = (0..3).map(|i| (self.to[i] - self.from[i]).powi(2)).sum();
        d.sqrt()
    }

    /// The position `t` seconds after the start.
    pub fn position_at(&self, t: f64) -> Axes {
        let length = self.length();
        if !(length > 0.0) {
            return self.to;
        }
        if t >= self.duration() {
            return self.to;
        }
        let f = (self.profile.distance_at(t) / length).min(1.0);
        [0, 1, 2].map(|i| self.from[i] + (self.to[i] - self.from[i]) * f)
    }

    /// Where it comes to rest if told to stop `t` seconds after the
    /// start (decelerating at the line's acceleration), and when.
    pub fn stop_at(&self, t: f64) -> (Axes, f64) {
        let length = self.length();
        let v = self.profile.speed_at(t);
        let braking = Trapezoid::braking(v, self.profile.accel);
        if !(length > 0.0) || t >= self.duration() {
            return (self.to, 0.0);
        }
        let travelled = (self.profile.distance_at(t) + braking.length()).min(length);
        let f = travelled / length;
        (
            [0, 1, 2].map(|i| self.from[i] + (self.to[i] - self.from[i]) * f),
            braking.duration().min(self.duration() - t),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn a_long_move_cruises_and_a_short_one_does_not() {
        // 10 mm/s, 100 mm/s²: 0.1 s to top speed, 0.5 mm each ramp.
        let t = Trapezoid::rest_to_rest(100.0, 10.0, 100.0);
        assert!(close(t.duration(), 10.1));
        assert!(close(t.length(), 100.0));
        assert!(close(t.distance_at(0.1), 0.5));
        assert!(close(t.speed_at(5.0), 10.0));
        assert!(close(t.distance_at(20.0), 100.0));
        let short = Trapezoid::rest_to_rest(0.25, 10.0, 100.0);
        assert!(close(short.duration(), 0.1)); // 2 √(0.25 / 100)
        assert!(close(short.peak_speed, 5.0));
        assert!(close(short.length(), 0.25));
        let brake = Trapezoid::braking(10.0, 100.0);
        assert!(close(brake.duration(), 0.1) && close(brake.length(), 0.5));
    }

    #[test]
    fn the_slowest_axis_limits_a_diagonal_line() {
        let m = LinearMove::plan(
            [0.0; 3],
            [30.0, 40.0, 0.0],
            6000.0,
            [600.0, 300.0, 300.0],
            [100.0, 100.0, 100.0],
        );
        // Y carries 4/5 of the line: its 5 mm/s cap the line at 6.25 mm/s.
        assert!(close(m.profile.peak_speed, 6.25));
        assert!(close(m.profile.accel, 125.0));
        assert!(close(m.length(), 50.0));
        assert!(close(m.duration(), 50.0 / 6.25 + 6.25 / 125.0));
        let mid = m.position_at(m.duration() / 2.0);
        assert!(close(mid[0], 15.0) && close(mid[1], 20.0));
        // Stopping mid-way brakes over v²/2a.
        let (rest, after) = m.stop_at(m.duration() / 2.0);
        let extra = 6.25 * 6.25 / 250.0;
        assert!(close(rest[0], (25.0 + extra) * 0.6), "{rest:?}");
        assert!(close(after, 0.05));
        assert_eq!(m.position_at(1e9), [30.0, 40.0, 0.0]);
    }
}
