//! The arm: a serial chain read from URDF (base link to tool link, fixed joints folded in), its
//! forward kinematics and geometric Jacobian, and damped-least-squares inverse kinematics with
//! joint limits that reports failure instead of returning a bad solution.

use std::path::Path;

use matching_geometry::pose::{Pose3, Quat, Vec3};
use nalgebra::{DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};

/// The bundled generic 6-DoF arm (`robots/generic6.urdf`; base `base_link`, tool `tool0`).
pub const GENERIC6_URDF: &str = include_str!("../robots/generic6.urdf");

/// What went wrong with a robot model or an IK query.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum RobotError {
    /// The URDF does not parse.
    #[error("URDF: {0}")]
    Urdf(String),
    /// No chain between the two links.
    #[error("URDF: no chain of joints from link {base:?} to link {tip:?}")]
    NoChain {
        /// The base link.
        base: String,
        /// The tool link.
        tip: String,
    },
    /// A joint type the chain cannot use.
    #[error(
        "URDF joint {0:?} is {1}: only revolute, continuous, prismatic and fixed joints are supported"
    )]
    Unsupported(String, String),
    /// A joint with lower > upper or a non-positive velocity limit.
    #[error("URDF joint {0:?}: {1}")]
    BadLimit(String, String),
    /// IK did not reach the pose.
    #[error(
        "IK: pose not reached after {iterations} iterations (residual {residual_m:.4} m, {residual_rad:.4} rad): unreachable within the joint limits"
    )]
    Unreachable {
        /// Iterations used.
        iterations: usize,
        /// Position residual, metres.
        residual_m: f64,
        /// Rotation residual, radians.
        residual_rad: f64,
    },
    /// IK stopped where the chain is singular.
    #[error("IK: stuck in a singular configuration (manipulability {0:.2e})")]
    Singular(f64),
    /// The solution lies on another IK branch than the joints now.
    #[error("IK: the solution is on another branch (joint {joint} would jump {by_rad:.2} rad)")]
    BranchJump {
        /// Index of the joint that moves most.
        joint: usize,
        /// How far it would move, rad (or m).
        by_rad: f64,
    },
    /// A joint vector of the wrong length.
    #[error("{got} joint values for a chain of {want} joints")]
    JointCount {
        /// Values given.
        got: usize,
        /// Joints in the chain.
        want: usize,
    },
}

/// How a joint moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// About its axis, radians.
    Revolute,
    /// Along its axis, metres.
    Prismatic,
}

/// One moving joint of the chain.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainJoint {
    /// Its URDF name.
    pub name: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// `parent_from_joint` at zero (the previous joint's frame, fixed joints folded in).
    pub parent_from_joint: Isometry3<f64>,
    /// The unit axis in the joint frame.
    pub axis: Vector3<f64>,
    /// Lower limit.
    pub lower: f64,
    /// Upper limit.
    pub upper: f64,
    /// Velocity limit (rad/s or m/s).
    pub velocity: f64,
}

/// A serial arm.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    /// The moving joints from base to tool.
    pub joints: Vec<ChainJoint>,
    /// `last_joint_from_tool`.
    pub last_from_tool: Isometry3<f64>,
}

/// A pose of the workspace's (f32) type as an f64 isometry.
pub fn isometry_of(pose: &Pose3) -> Isometry3<f64> {
    let (t, q) = (pose.translation, pose.rotation);
    Isometry3::from_parts(
        Translation3::new(f64::from(t.x), f64::from(t.y), f64::from(t.z)),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f64::from(q.w),
            f64::from(q.x),
            f64::from(q.y),
            f64::from(q.z),
        )),
    )
}

fn pose_of(origin: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = *origin.xyz;
    let [r, p, yaw] = *origin.rpy;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(r, p, yaw),
    )
}

impl Robot {
    /// The chain of `urdf` (text) from link `base` to link `tip`.
    pub fn from_urdf(urdf: &str, base: &str, tip: &str) -> Result<Self, RobotError> {
        let robot = urdf_rs::read_from_string(urdf).map_err(|e| RobotError::Urdf(e.to_string()))?;
        // Walk from the tip to the base through each link's parent joint.
        let mut chain = Vec::new();
        let mut link = tip.to_owned();
        while link != base {
            let joint = robot
                .joints
                .iter()
                .find(|j| j.child.link == link)
                .ok_or_else(|| RobotError::NoChain {
                    base: base.into(),
                    tip: tip.into(),
                })?;
            chain.push(joint);
            link.clone_from(&joint.parent.link);
            if chain.len() > robot.joints.len() {
                return Err(RobotError::NoChain {
                    base: base.into(),
                    tip: tip.into(),
                });
            }
        }
        chain.reverse();
        let mut joints = Vec::new();
        let mut pending = Isometry3::identity();
        for j in chain {
            let origin = pending * pose_of(&j.origin);
            let kind = match j.joint_type {
                urdf_rs::JointType::Fixed => {
                    pending = origin;
                    continue;
                }
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                    JointKind::Revolute
                }
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                ref other => {
                    return Err(RobotError::Unsupported(
                        j.name.clone(),
                        format!("{other:?}"),
                    ));
                }
            };
            let (lower, upper) = if matches!(j.joint_type, urdf_rs::JointType::Continuous) {
                (f64::NEG_INFINITY, f64::INFINITY)
            } else {
                (j.limit.lower, j.limit.upper)
            };
            if lower > upper {
                return Err(RobotError::BadLimit(
                    j.name.clone(),
                    format!("lower {lower} > upper {upper}"),
                ));
            }
            if j.limit.velocity <= 0.0 {
                return Err(RobotError::BadLimit(
                    j.name.clone(),
                    "velocity limit must be positive".into(),
                ));
            }
            let [ax, ay, az] = *j.axis.xyz;
            let axis = Vector3::new(ax, ay, az);
            if axis.norm() < 1e-9 {
                return Err(RobotError::BadLimit(j.name.clone(), "zero axis".into()));
            }
            joints.push(ChainJoint {
                name: j.name.clone(),
                kind,
                parent_from_joint: origin,
                axis: axis.normalize(),
                lower,
                upper,
                velocity: j.limit.velocity,
            });
            pending = Isometry3::identity();
        }
        Ok(Self {
            joints,
            last_from_tool: pending,
        })
    }

    /// The chain of a URDF file.
    pub fn from_urdf_file(path: &Path, base: &str, tip: &str) -> Result<Self, RobotError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| RobotError::Urdf(format!("{}: {e}", path.display())))?;
        Self::from_urdf(&text, base, tip)
    }

    /// The bundled generic 6-DoF arm.
    pub fn generic6() -> Self {
        #[allow(clippy::expect_used)]
        Self::from_urdf(GENERIC6_URDF, "base_link", "tool0").expect("the bundled URDF is valid")
    }

    fn check(&self, q: &[f64]) -> Result<(), RobotError> {
        if q.len() == self.joints.len() {
            Ok(())
        } else {
            Err(RobotError::JointCount {
                got: q.len(),
                want: self.joints.len(),
            })
        }
    }

    /// `base_from_joint` of every joint (after its motion) and `base_from_tool`.
    fn frames(&self, q: &[f64]) -> (Vec<Isometry3<f64>>, Isometry3<f64>) {
        let mut t = Isometry3::identity();
        let mut frames = Vec::with_capacity(self.joints.len());
        for (j, &v) in self.joints.iter().zip(q) {
            t *= j.parent_from_joint;
            frames.push(t);
            t *= match j.kind {
                JointKind::Revolute => Isometry3::from_parts(
                    Translation3::identity(),
                    UnitQuaternion::from_scaled_axis(j.axis * v),
                ),
                JointKind::Prismatic => Isometry3::from_parts(
                    Translation3::from(j.axis * v),
                    UnitQuaternion::identity(),
                ),
            };
        }
        (frames, t * self.last_from_tool)
    }

    /// Forward kinematics: `base_from_tool` at joint values `q`.
    pub fn forward(&self, q: &[f64]) -> Result<Isometry3<f64>, RobotError> {
        self.check(q)?;
        Ok(self.frames(q).1)
    }

    /// The geometric Jacobian (6 × n, linear rows first) of the tool in the base frame.
    pub fn jacobian(&self, q: &[f64]) -> Result<DMatrix<f64>, RobotError> {
        self.check(q)?;
        let (frames, tool) = self.frames(q);
        let p = tool.translation.vector;
        let mut jac = DMatrix::zeros(6, self.joints.len());
        for (c, (j, f)) in self.joints.iter().zip(&frames).enumerate() {
            let axis = f.rotation * j.axis;
            let (lin, ang) = match j.kind {
                JointKind::Revolute => (axis.cross(&(p - f.translation.vector)), axis),
                JointKind::Prismatic => (axis, Vector3::zeros()),
            };
            jac.fixed_view_mut::<3, 1>(0, c).copy_from(&lin);
            jac.fixed_view_mut::<3, 1>(3, c).copy_from(&ang);
        }
        Ok(jac)
    }

    /// A start for IK when no joint state is known: every joint at the middle of its range (0 for
    /// an unlimited one), bent by 0.3 (rad or m, within the limits) so the chain is not singular.
    pub fn rest(&self) -> Vec<f64> {
        self.joints
            .iter()
            .map(|j| {
                let mid = if j.lower.is_finite() && j.upper.is_finite() {
                    0.5 * (j.lower + j.upper)
                } else {
                    0.0
                };
                (mid + 0.3).clamp(j.lower, j.upper)
            })
            .collect()
    }

    /// IK without a good seed (no joint state yet): [`Robot::inverse`] from [`Robot::rest`], then
    /// from `tries` deterministic spread-out seeds within the limits; the first that converges.
    pub fn inverse_anywhere(
        &self,
        target: &Isometry3<f64>,
        tries: usize,
    ) -> Result<Vec<f64>, RobotError> {
        let mut last = match self.inverse(target, &self.rest()) {
            Ok(q) => return Ok(q),
            Err(e) => e,
        };
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..tries {
            let seed: Vec<f64> = self
                .joints
                .iter()
                .map(|j| {
                    state = state
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1);
                    let u = (state >> 11) as f64 / (1u64 << 53) as f64;
                    let (lo, hi) = (
                        j.lower.max(-std::f64::consts::PI),
                        j.upper.min(std::f64::consts::PI),
                    );
                    lo + (hi - lo) * u
                })
                .collect();
            match self.inverse(target, &seed) {
                Ok(q) => return Ok(q),
                Err(e) => last = e,
            }
        }
        Err(last)
    }

    /// [`Robot::inverse`] for a gripper pose of the workspace's (f32) pose type.
    pub fn inverse_pose(
        &self,
        base_from_tool: &Pose3,
        seed: &[f64],
    ) -> Result<Vec<f64>, RobotError> {
        self.inverse(&isometry_of(base_from_tool), seed)
    }

    /// [`Robot::forward`] as the workspace's (f32) pose type.
    pub fn forward_pose(&self, q: &[f64]) -> Result<Pose3, RobotError> {
        let t = self.forward(q)?;
        let (v, r) = (t.translation.vector, t.rotation);
        Ok(Pose3::from_parts(
            Vec3::new(v.x as f32, v.y as f32, v.z as f32),
            Quat::from_xyzw(r.i as f32, r.j as f32, r.k as f32, r.w as f32).normalize(),
        ))
    }

    /// Damped-least-squares IK for `base_from_tool`, from `seed` (the current joints), with the
    /// result inside the joint limits; an error when the pose is not reached to 1e-5 m and
    /// 1e-4 rad.
    pub fn inverse(&self, target: &Isometry3<f64>, seed: &[f64]) -> Result<Vec<f64>, RobotError> {
        self.check(seed)?;
        const ITERATIONS: usize = 500;
        const DAMPING: f64 = 0.1;
        let mut q: Vec<f64> = seed
            .iter()
            .zip(&self.joints)
            .map(|(v, j)| v.clamp(j.lower, j.upper))
            .collect();
        let mut stalled = 0;
        let mut best = f64::INFINITY;
        for _ in 0..ITERATIONS {
            let current = self.forward(&q)?;
            let dp = target.translation.vector - current.translation.vector;
            let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
            if dp.norm() < 1e-5 && dr.norm() < 1e-4 {
                return Ok(q);
            }
            let error = Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z);
            let jac = self.jacobian(&q)?;
            let jjt = &jac * jac.transpose();
            // Damping that fades as the error does: robust far away, Gauss–Newton near the goal.
            let lambda = DAMPING * error.norm().min(1.0) + 1e-6;
            let damped = jjt + DMatrix::identity(6, 6) * (lambda * lambda);
            let Some(solve) = damped.cholesky() else {
                return Err(RobotError::Singular(0.0));
            };
            let step = jac.transpose() * solve.solve(&DVector::from_column_slice(error.as_slice()));
            for ((v, j), d) in q.iter_mut().zip(&self.joints).zip(step.iter()) {
                *v = (*v + d).clamp(j.lower, j.upper);
            }
            let residual = dp.norm() + 0.1 * dr.norm();
            if residual < best * 0.999 {
                best = residual;
                stalled = 0;
            } else {
                stalled += 1;
                if stalled > 60 {
                    break;
                }
            }
        }
        // Stuck where the Jacobian has lost rank: singular, not (necessarily) out of reach.
        let jac = self.jacobian(&q)?;
        let manipulability = (&jac * jac.transpose()).determinant().max(0.0).sqrt();
        if manipulability < 1e-9 {
            return Err(RobotError::Singular(manipulability));
        }
        let reached = self.forward(&q)?;
        Err(RobotError::Unreachable {
            iterations: ITERATIONS,
            residual_m: (target.translation.vector - reached.translation.vector).norm(),
            residual_rad: (target.rotation * reached.rotation.inverse()).angle(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn the_bundled_arm_has_six_joints_and_a_tool() {
        let robot = Robot::generic6();
        assert_eq!(robot.joints.len(), 6);
        let home = robot.forward(&[0.0; 6]).unwrap();
        // Straight up: 0.15 + 0.10 + 0.45 + 0.42 + 0.08 + 0.06 + 0.12 m.
        assert!((home.translation.vector.z - 1.38).abs() < 1e-9);
    }

    #[test]
    fn ik_without_a_seed_finds_a_top_down_grasp_pose() {
        let robot = Robot::generic6();
        // The gripper pointing down (tool z along −z world) over the table.
        for (x, y, z, yaw) in [
            (0.5, 0.1, 0.25, 0.3),
            (0.35, 0.0, 0.35, 0.0),
            (0.6, -0.2, 0.1, -1.0),
        ] {
            let target = Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
                    * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
            );
            let q = robot.inverse_anywhere(&target, 64).unwrap();
            let reached = robot.forward(&q).unwrap();
            assert!((reached.translation.vector - target.translation.vector).norm() < 1e-4);
        }
    }

    #[test]
    fn poses_convert_both_ways() {
        let robot = Robot::generic6();
        let q = robot.rest();
        let pose = robot.forward_pose(&q).unwrap();
        let back = robot.inverse_pose(&pose, &q).unwrap();
        let again = robot.forward_pose(&back).unwrap();
        assert!((again.translation - pose.translation).length() < 1e-4);
        assert!(again.rotation.angle_between(pose.rotation) < 1e-3);
        // And the conversion itself keeps the rotation.
        let iso = isometry_of(&pose);
        let fk = robot.forward(&q).unwrap();
        assert!((iso.rotation.angle_to(&fk.rotation)) < 1e-5);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let robot = Robot::generic6();
        let q = [0.3, -0.4, 0.9, 0.2, -0.5, 0.7];
        let jac = robot.jacobian(&q).unwrap();
        let h = 1e-6;
        for c in 0..6 {
            let mut up = q;
            up[c] += h;
            let (a, b) = (robot.forward(&q).unwrap(), robot.forward(&up).unwrap());
            let dp = (b.translation.vector - a.translation.vector) / h;
            let dr = (b.rotation * a.rotation.inverse()).scaled_axis() / h;
            for r in 0..3 {
                assert!((jac[(r, c)] - dp[r]).abs() < 1e-4, "linear {r},{c}");
                assert!((jac[(r + 3, c)] - dr[r]).abs() < 1e-4, "angular {r},{c}");
            }
        }
    }

    proptest! {
        #[test]
        fn ik_of_a_reachable_pose_gives_it_back(
            q in proptest::array::uniform6(-1.2f64..1.2),
            nudge in proptest::array::uniform6(-0.2f64..0.2),
        ) {
            let robot = Robot::generic6();
            let target = robot.forward(&q).unwrap();
            let seed: Vec<f64> = q.iter().zip(&nudge).map(|(a, b)| a + b).collect();
            let solution = robot.inverse(&target, &seed).unwrap();
            let reached = robot.forward(&solution).unwrap();
            prop_assert!((reached.translation.vector - target.translation.vector).norm() < 1e-4);
            prop_assert!((reached.rotation * target.rotation.inverse()).angle() < 1e-3);
            for (v, j) in solution.iter().zip(&robot.joints) {
                prop_assert!(*v >= j.lower && *v <= j.upper);
            }
        }
    }

    #[test]
    fn unreachable_poses_and_bad_models_are_reported() {
        let robot = Robot::generic6();
        let far = Isometry3::translation(3.0, 0.0, 0.5);
        let err = robot
            .inverse(&far, &[0.1, 0.5, 0.8, 0.3, 0.2, 0.4])
            .unwrap_err();
        assert!(matches!(err, RobotError::Unreachable { .. }), "{err}");
        assert!(err.to_string().contains("unreachable"));
        assert_eq!(
            robot.forward(&[0.0; 5]).unwrap_err(),
            RobotError::JointCount { got: 5, want: 6 }
        );
        let missing = Robot::from_urdf(GENERIC6_URDF, "base_link", "nope").unwrap_err();
        assert!(missing.to_string().contains("nope"), "{missing}");
        let broken = Robot::from_urdf("<robot", "a", "b").unwrap_err();
        assert!(matches!(broken, RobotError::Urdf(_)));
    }
}
