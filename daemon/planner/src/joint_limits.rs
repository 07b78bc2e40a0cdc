//! Joint-space limits on the command stream: each step moves every joint toward its target no
//! faster than its velocity limit, changes its velocity by no more than the acceleration limit
//! allows, and brakes early enough that it never passes its position limits.

use crate::{braking_speed, robot::Robot};

/// The limiter's state: the joints' last commanded positions and velocities.
#[derive(Debug, Clone, PartialEq)]
pub struct JointLimiter {
    lower: Vec<f64>,
    upper: Vec<f64>,
    velocity: Vec<f64>,
    acceleration: f64,
    q: Vec<f64>,
    v: Vec<f64>,
    /// The previous step's target (for the target's velocity).
    last_target: Option<Vec<f64>>,
}

impl JointLimiter {
    /// A limiter for `robot`'s joints (their position and velocity limits) with
    /// `acceleration` (rad/s² or m/s², every joint), at rest at `start` (clamped into the limits).
    pub fn new(robot: &Robot, acceleration: f64, start: &[f64]) -> Self {
        let lower: Vec<f64> = robot.joints.iter().map(|j| j.lower).collect();
        let upper: Vec<f64> = robot.joints.iter().map(|j| j.upper).collect();
        let q = start
            .iter()
            .zip(lower.iter().zip(&upper))
            .map(|(v, (l, u))| v.clamp(*l, *u))
            .collect();
        Self {
            velocity: robot.joints.iter().map(|j| j.velocity).collect(),
            acceleration: acceleration.max(1e-6),
            v: vec![0.0; lower.len()],
            last_target: None,
            lower,
            upper,
            q,
        }
    }

    /// The last commanded joint positions.
    pub fn positions(&self) -> &[f64] {
        &self.q
    }

    /// The last commanded joint velocities.
    pub fn velocities(&self) -> &[f64] {
        &self.v
    }

    /// One step of `dt` seconds toward `target`; returns the commanded positions.
    pub fn step(&mut self, target: &[f64], dt: f64) -> &[f64] {
        let a = self.acceleration;
        // Six parallel per-joint arrays: an index reads clearer than a six-way zip.
        #[allow(clippy::needless_range_loop)]
        for i in 0..self.q.len() {
            let up = braking_speed(self.upper[i] - self.q[i], a, dt).min(self.velocity[i]);
            let down = braking_speed(self.q[i] - self.lower[i], a, dt).min(self.velocity[i]);
            // The target's own velocity (feed-forward, so a moving target is followed without
            // lag), plus closing the gap as fast as allows stopping on it; never past a limit.
            let moving = self
                .last_target
                .as_ref()
                .map_or(0.0, |t| (target[i] - t[i]) / dt)
                .clamp(-self.velocity[i], self.velocity[i]);
            let toward = target[i] - self.q[i];
            let closing = if toward >= 0.0 {
                braking_speed(toward, a, dt).min(toward / dt)
            } else {
                -braking_speed(-toward, a, dt).min(-toward / dt)
            };
            let mut v = (moving + closing).clamp(-down, up);
            v = v.clamp(self.v[i] - a * dt, self.v[i] + a * dt);
            // Decelerating may still leave a sliver past the limit after rounding: stop at it.
            let q = (self.q[i] + v * dt).clamp(self.lower[i], self.upper[i]);
            self.v[i] = (q - self.q[i]) / dt;
            self.q[i] = q;
        }
        match &mut self.last_target {
            Some(t) => t.copy_from_slice(target),
            None => self.last_target = Some(target.to_vec()),
        }
        &self.q
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Random targets (inside and far outside the limits) never drive a joint past its
        /// position, velocity or acceleration limit.
        #[test]
        fn limits_are_never_exceeded(
            targets in proptest::collection::vec(proptest::array::uniform6(-6.0f64..6.0), 1..40),
            hold in 1usize..30,
        ) {
            let robot = Robot::generic6();
            let (a, dt) = (8.0, 0.01);
            let mut limiter = JointLimiter::new(&robot, a, &robot.rest());
            let mut previous_v = [0.0; 6];
            for target in &targets {
                for _ in 0..hold {
                    limiter.step(target, dt);
                    for (i, j) in robot.joints.iter().enumerate() {
                        let (q, v) = (limiter.positions()[i], limiter.velocities()[i]);
                        prop_assert!(q >= j.lower - 1e-9 && q <= j.upper + 1e-9, "position of {}", j.name);
                        prop_assert!(v.abs() <= j.velocity + 1e-9, "velocity of {}: {v}", j.name);
                        prop_assert!((v - previous_v[i]).abs() <= a * dt + 1e-9, "acceleration of {}", j.name);
                        previous_v[i] = v;
                    }
                }
            }
        }
    }

    #[test]
    fn a_moving_target_is_followed_without_lag() {
        let robot = Robot::generic6();
        let mut limiter = JointLimiter::new(&robot, 8.0, &[0.0; 6]);
        let mut gap: f64 = 0.0;
        for i in 0..300 {
            // 0.5 rad/s on every joint, within the velocity limits.
            let target = [0.005 * i as f64; 6];
            limiter.step(&target, 0.01);
            if i > 100 {
                gap = gap.max((limiter.positions()[0] - target[0]).abs());
            }
        }
        // One 10 ms step behind (0.005 rad) at most.
        assert!(gap < 0.0075, "lag {gap}");
    }

    #[test]
    fn a_reachable_target_is_reached() {
        let robot = Robot::generic6();
        let mut limiter = JointLimiter::new(&robot, 8.0, &[0.0; 6]);
        let target = [0.5, -0.3, 0.8, 0.1, -0.2, 0.4];
        for _ in 0..500 {
            limiter.step(&target, 0.01);
        }
        for (q, t) in limiter.positions().iter().zip(&target) {
            assert!((q - t).abs() < 1e-3, "{q} vs {t}");
        }
    }
}
