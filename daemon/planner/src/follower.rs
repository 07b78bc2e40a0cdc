//! The Cartesian follower: the pose actually commanded follows the reference of a
//! [`ChunkStream`](crate::ChunkStream) under velocity and acceleration limits, so the command stream
//! is continuous in position and velocity everywhere, corners and chunk handovers included (the
//! reference turns at a waypoint; the follower rounds the corner within the acceleration limit),
//! and near the workspace's faces, where braking before a face and following the reference
//! share one acceleration budget.

use matching_geometry::pose::{Pose3, Quat, Vec3};

use crate::{Limits, braking_speed};

/// Translation within which the follower counts as settled on a resting reference, metres.
pub const SETTLED_M: f32 = 5e-4;
/// Rotation within which the follower counts as settled, radians.
pub const SETTLED_RAD: f32 = 5e-3;

/// Position, velocity and their rotational counterparts of the commanded pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianFollower {
    pose: Pose3,
    /// Linear velocity in the world frame, m/s.
    velocity: Vec3,
    /// Angular velocity in the world frame, rad/s.
    angular: Vec3,
    /// The reference of the previous step (for its velocity).
    last_reference: Option<Pose3>,
    limits: Limits,
    workspace: Option<(Vec3, Vec3)>,
    /// Fraction of the speed limits allowed now (the joints' pace, see [`Self::slow_to`]).
    pace: f32,
}

/// One axis-free component of the follower: the velocity wanted toward `gap` (feed-forward of
/// the reference's own velocity, plus closing the gap no faster than allows stopping on it),
/// limited in magnitude.
fn wanted_velocity(gap: Vec3, feed_forward: Vec3, max_speed: f32, max_accel: f32, dt: f32) -> Vec3 {
    let distance = gap.length();
    let closing = if distance > 1e-9 {
        let speed = braking_speed(f64::from(distance), f64::from(max_accel), f64::from(dt)) as f32;
        gap * (speed.min(distance / dt) / distance)
    } else {
        Vec3::ZERO
    };
    (feed_forward + closing).clamp_length_max(max_speed)
}

/// The velocity one step after `velocity`, toward `wanted`, within the per-axis bounds
/// `lo..=hi`, changed by at most `max_change` in all: the change the bounds force (a velocity
/// above a bound brought back onto it) comes first, the rest of the budget goes toward
/// `wanted` (kept within the bounds). Bounds that force more than `max_change` are kept all
/// the same (the caller's braking bounds never do).
fn accelerate(velocity: Vec3, wanted: Vec3, lo: Vec3, hi: Vec3, max_change: f32) -> Vec3 {
    let inside = velocity.clamp(lo, hi);
    let forced = inside - velocity;
    let free = wanted.clamp(lo, hi) - inside;
    // The largest s in 0..=1 with |forced + s·free| ≤ max_change.
    let (gg, fg, ff) = (free.dot(free), forced.dot(free), forced.dot(forced));
    let budget = max_change * max_change - ff;
    let s = if budget <= 0.0 || gg <= 1e-18 {
        0.0
    } else {
        ((-fg + (fg * fg + gg * budget).sqrt()) / gg).clamp(0.0, 1.0)
    };
    inside + free * s
}

impl CartesianFollower {
    /// A follower at rest at `start`.
    pub fn new(start: Pose3, limits: Limits) -> Self {
        Self {
            pose: start,
            velocity: Vec3::ZERO,
            angular: Vec3::ZERO,
            last_reference: None,
            limits,
            workspace: None,
            pace: 1.0,
        }
    }

    /// The same follower kept inside the box `min`..`max` (world frame, metres): toward each face
    /// it moves no faster than allows braking before it, so the box holds without a jump in
    /// velocity.
    pub fn within(mut self, min: Vec3, max: Vec3) -> Self {
        self.workspace = Some((min, max));
        self
    }

    /// The commanded pose.
    pub fn pose(&self) -> Pose3 {
        self.pose
    }

    /// Whether the follower rests on `reference` (within [`SETTLED_M`] and [`SETTLED_RAD`], and
    /// slower than one step of acceleration).
    pub fn settled_on(&self, reference: &Pose3) -> bool {
        let (gap, turn) = self.gap(reference);
        gap.length() < SETTLED_M
            && turn.length() < SETTLED_RAD
            && self.velocity.length() < self.limits.max_acceleration_m_s2 * 0.02
            && self.angular.length() < self.limits.max_angular_acceleration_rad_s2 * 0.02
    }

    /// Translation and rotation (world-frame rotation vector) from the commanded pose to `reference`.
    fn gap(&self, reference: &Pose3) -> (Vec3, Vec3) {
        let turn = shortest(reference.rotation * self.pose.rotation.inverse()).to_scaled_axis();
        (reference.translation - self.pose.translation, turn)
    }

    /// One step of `dt` seconds toward `reference`; returns the commanded pose.
    pub fn step(&mut self, reference: &Pose3, dt: f32) -> Pose3 {
        let l = self.limits;
        let (feed_v, feed_w) = match self.last_reference {
            Some(last) => (
                (reference.translation - last.translation) / dt,
                shortest(reference.rotation * last.rotation.inverse()).to_scaled_axis() / dt,
            ),
            None => (Vec3::ZERO, Vec3::ZERO),
        };
        let (gap, turn) = self.gap(reference);
        let wanted = wanted_velocity(
            gap,
            feed_v,
            l.max_speed_m_s * self.pace,
            l.max_acceleration_m_s2,
            dt,
        );
        // Toward each face of the workspace no faster than allows braking before it, at a
        // deceleration per axis that keeps braking onto three faces at once (a corner) within
        // the acceleration limit.
        let (lo, hi) = match self.workspace {
            Some((min, max)) => {
                let p = self.pose.translation;
                let a = f64::from(l.max_acceleration_m_s2) / 3f64.sqrt();
                let brake = |d: Vec3| {
                    Vec3::from_array(
                        d.to_array()
                            .map(|d| braking_speed(f64::from(d), a, f64::from(dt)) as f32),
                    )
                };
                (-brake(p - min), brake(max - p))
            }
            None => (Vec3::NEG_INFINITY, Vec3::INFINITY),
        };
        self.velocity = accelerate(self.velocity, wanted, lo, hi, l.max_acceleration_m_s2 * dt);
        let wanted_angular = wanted_velocity(
            turn,
            feed_w,
            l.max_rotation_rad_s * self.pace,
            l.max_angular_acceleration_rad_s2,
            dt,
        );
        self.angular = accelerate(
            self.angular,
            wanted_angular,
            Vec3::NEG_INFINITY,
            Vec3::INFINITY,
            l.max_angular_acceleration_rad_s2 * dt,
        );
        let mut next = self.pose.translation + self.velocity * dt;
        if let Some((min, max)) = self.workspace {
            // Braking may leave a rounding sliver past a face: stop on it.
            next = next.clamp(min, max);
        }
        self.pose = Pose3::from_parts(
            next,
            (Quat::from_scaled_axis(self.angular * dt) * self.pose.rotation).normalize(),
        );
        self.last_reference = Some(*reference);
        self.pose
    }

    /// Allows only `fraction` (0..=1) of the speed limits from the next step on, reached within
    /// the acceleration limits: the joints cannot keep up with the pose here.
    pub fn slow_to(&mut self, fraction: f32) {
        self.pace = fraction.clamp(0.0, 1.0);
    }

    /// Stops at once at `pose` (a fault hold: the next step starts from rest there).
    pub fn halt_at(&mut self, pose: Pose3) {
        self.pose = pose;
        self.velocity = Vec3::ZERO;
        self.angular = Vec3::ZERO;
    }
}

/// `q` or `-q`, whichever turns by at most π.
fn shortest(q: Quat) -> Quat {
    if q.w < 0.0 { -q } else { q }
}

#[cfg(test)]
mod tests {
    use super::*;
    use matching_geometry::pose::rotation_angle_between;

    #[test]
    fn a_resting_reference_is_reached_and_settled_on() {
        let limits = Limits::default();
        let mut f = CartesianFollower::new(Pose3::IDENTITY, limits);
        let target = Pose3::from_parts(Vec3::new(0.1, -0.05, 0.2), Quat::from_rotation_z(0.8));
        for _ in 0..400 {
            f.step(&target, 0.01);
        }
        assert!((f.pose().translation - target.translation).length() < 1e-4);
        assert!(rotation_angle_between(f.pose().rotation, target.rotation) < 1e-3);
        assert!(f.settled_on(&target));
    }

    /// Heading down at the table (the default workspace's floor, z = 0) and sideways at once, as
    /// a grasp low on an object does: the braking onto the floor and the sideways motion share
    /// one acceleration budget, step by step (a fault benchmark found 2.48 m/s² here).
    #[test]
    fn braking_onto_the_floor_while_moving_sideways_stays_within_the_acceleration_limit() {
        let limits = Limits::default();
        let dt = 0.01;
        let (min, max) = (Vec3::new(-0.1, -0.7, 0.0), Vec3::new(1.1, 0.7, 1.0));
        let start = Pose3::from_parts(Vec3::new(0.47, -0.07, 0.06), Quat::IDENTITY);
        // A reference sweeping sideways on the table and 2 cm under it.
        for depth in [0.0, -0.02] {
            let mut f = CartesianFollower::new(start, limits).within(min, max);
            let mut last = f.pose().translation;
            let mut last_v = Vec3::ZERO;
            for k in 0..150 {
                let t = k as f32 * dt;
                let reference = Pose3::from_parts(
                    Vec3::new(0.47 - 0.05 * t, -0.07 - 0.2 * t, depth),
                    Quat::IDENTITY,
                );
                let p = f.step(&reference, dt).translation;
                let v = (p - last) / dt;
                let change = (v - last_v).length();
                assert!(
                    change <= limits.max_acceleration_m_s2 * dt * 1.001,
                    "step {k}: the velocity changed by {change} m/s ({} m/s²) at {p}",
                    change / dt
                );
                assert!(p.z >= 0.0, "step {k}: below the floor at {p}");
                (last, last_v) = (p, v);
            }
        }
    }
}
