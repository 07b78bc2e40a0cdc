//! One codec per hop: each module holds both directions of one message — the library value to
//! its wire struct, and the wire struct back to a library value that is valid (schema version
//! checked, every float finite, counts within their capacities, stamps not in the future beyond
//! [`FUTURE_SKEW_NANOS`], quaternions unit length). A message that fails decoding is a
//! [`Rejection`]: the role drops it and counts it by reason in its heartbeat
//! (`crate::heartbeat::Heart::reject`), and nothing derived
//! from it reaches the arm.

pub mod arm_command;
pub mod chunk;
pub mod chunk_request;
pub mod demo;
pub mod episode;
pub mod keypoint_graph;
pub mod robot_state;
pub mod scene_frame;

use matching_geometry::pose::{Pose3, PoseArray, Quat, Vec3};
use matching_ipc_schema::{MessageHeader, SCHEMA_VERSION, drop_reason};

/// How far a stamp may lie ahead of the receiver's monotonic clock (clock skew between the
/// host's processes is nil; this covers a sender that stamps just before a receiver reads its
/// clock), nanoseconds.
pub const FUTURE_SKEW_NANOS: u64 = 50_000_000;

/// How far a quaternion's norm may lie from 1 (a sender's f32 rounding is far below it).
pub const QUATERNION_NORM_TOLERANCE: f32 = 1e-3;

/// Why a wire message was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, thiserror::Error)]
pub enum Rejection {
    /// Its schema version is not this build's `SCHEMA_VERSION`.
    #[error("schema version {0} (this build speaks {SCHEMA_VERSION})")]
    UnknownVersion(u32),
    /// A float is NaN or infinite.
    #[error("a non-finite {0}")]
    NonFinite(&'static str),
    /// A quaternion is far from unit length (or zero).
    #[error("a quaternion of {0} that is not unit length")]
    NotNormalised(&'static str),
    /// A count exceeds its capacity.
    #[error("{field} = {count} over its capacity {capacity}")]
    OverCapacity {
        /// The count's field.
        field: &'static str,
        /// Its value.
        count: u32,
        /// Its capacity.
        capacity: usize,
    },
    /// A count disagrees with the message's other counts.
    #[error("{field} = {count} where the header says {expected}")]
    CountMismatch {
        /// The count's field.
        field: &'static str,
        /// Its value.
        count: usize,
        /// What the other counts make it.
        expected: usize,
    },
    /// An enumerated field holds a code this build does not know.
    #[error("{field} = {code}, not a known code")]
    UnknownCode {
        /// The field.
        field: &'static str,
        /// Its value.
        code: u32,
    },
    /// Stamped later than the receiver's clock allows.
    #[error("stamped {ahead_nanos} ns in the future")]
    FutureStamp {
        /// How far ahead.
        ahead_nanos: u64,
    },
}

impl Rejection {
    /// Its [`drop_reason`] (the index a heartbeat counts it under).
    pub fn code(&self) -> usize {
        match self {
            Rejection::UnknownVersion(_) => drop_reason::UNKNOWN_VERSION,
            Rejection::NonFinite(_) => drop_reason::NON_FINITE,
            Rejection::NotNormalised(_) => drop_reason::NOT_NORMALISED,
            Rejection::OverCapacity { .. } => drop_reason::OVER_CAPACITY,
            Rejection::CountMismatch { .. } => drop_reason::COUNT_MISMATCH,
            Rejection::UnknownCode { .. } => drop_reason::UNKNOWN_CODE,
            Rejection::FutureStamp { .. } => drop_reason::FUTURE_STAMP,
        }
    }

    /// A short name per kind of rejection (the heartbeat's and the log's).
    pub fn reason(&self) -> &'static str {
        drop_reason::NAMES[self.code()]
    }
}

/// Checks a header: this build's schema version, a stamp no later than `now_nanos` plus
/// [`FUTURE_SKEW_NANOS`] (`None`: the receiver has no clock of its own to compare with, as in
/// lockstep, where the simulator's stamps are the time).
pub fn check_header(header: &MessageHeader, now_nanos: Option<u64>) -> Result<(), Rejection> {
    if header.schema_version != SCHEMA_VERSION {
        return Err(Rejection::UnknownVersion(header.schema_version));
    }
    if let Some(now) = now_nanos {
        let ahead = header.capture_stamp_nanos.saturating_sub(now);
        if ahead > FUTURE_SKEW_NANOS {
            return Err(Rejection::FutureStamp { ahead_nanos: ahead });
        }
    }
    Ok(())
}

/// A pose from its wire layout `[x, y, z, qx, qy, qz, qw]`, refused when a value is not finite
/// or the quaternion is not unit length; `what` names it in the rejection.
pub fn decode_pose(a: &PoseArray, what: &'static str) -> Result<Pose3, Rejection> {
    if a.iter().any(|v| !v.is_finite()) {
        return Err(Rejection::NonFinite(what));
    }
    let q = Quat::from_xyzw(a[3], a[4], a[5], a[6]);
    if (q.length() - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(Rejection::NotNormalised(what));
    }
    Ok(Pose3::from_parts(
        Vec3::new(a[0], a[1], a[2]),
        q.normalize(),
    ))
}

/// A count within `capacity`, else a rejection naming `field`.
pub fn check_count(count: u32, capacity: usize, field: &'static str) -> Result<usize, Rejection> {
    let n = count as usize;
    if n > capacity {
        return Err(Rejection::OverCapacity {
            field,
            count,
            capacity,
        });
    }
    Ok(n)
}

/// The first `count` of `slots` (joint positions or targets, rad or m) as f64, refused when
/// `count` exceeds the slots (`count_field`) or a value is not finite (`what`).
pub fn decode_joints(
    count: u32,
    slots: &[f32],
    count_field: &'static str,
    what: &'static str,
) -> Result<Vec<f64>, Rejection> {
    let joints = &slots[..check_count(count, slots.len(), count_field)?];
    if joints.iter().any(|q| !q.is_finite()) {
        return Err(Rejection::NonFinite(what));
    }
    Ok(joints.iter().map(|q| f64::from(*q)).collect())
}

#[cfg(test)]
pub(crate) mod strategies {
    //! Proptest strategies of library values shared by the codecs' round-trip tests.
    use matching_geometry::pose::{Pose3, Quat, Vec3};
    use proptest::prelude::*;

    /// Poses within a metre, any rotation.
    pub fn pose() -> impl Strategy<Value = Pose3> {
        (
            prop::array::uniform3(-1.0f32..1.0),
            prop::array::uniform4(-1.0f32..1.0),
        )
            .prop_filter_map("a quaternion away from zero", |(t, q)| {
                let q = Quat::from_xyzw(q[0], q[1], q[2], q[3]);
                (q.length() > 0.1).then(|| Pose3::from_parts(Vec3::from(t), q.normalize()))
            })
    }

    /// Actions on [`pose`]s, the gripper either way.
    pub fn action() -> impl Strategy<Value = matching_policy::Action> {
        (pose(), any::<bool>()).prop_map(|(p, g)| matching_policy::Action {
            current_from_action: p,
            gripper_closed: g,
        })
    }

    /// Whether two poses agree to f32 rounding.
    pub fn same_pose(a: &Pose3, b: &Pose3) -> bool {
        (a.translation - b.translation).length() < 1e-6
            && a.rotation.dot(b.rotation).abs() > 1.0 - 1e-6
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_of_another_version_or_from_the_future_is_refused() {
        let now = 1_000_000_000;
        assert_eq!(check_header(&MessageHeader::new(1, now), Some(now)), Ok(()));
        let soon = MessageHeader::new(1, now + FUTURE_SKEW_NANOS);
        assert_eq!(check_header(&soon, Some(now)), Ok(()), "within the skew");
        let hour = MessageHeader::new(1, now + 3_600_000_000_000);
        assert_eq!(
            check_header(&hour, Some(now)),
            Err(Rejection::FutureStamp {
                ahead_nanos: 3_600_000_000_000
            })
        );
        assert_eq!(
            check_header(&hour, None),
            Ok(()),
            "no clock to compare with"
        );
        let other = MessageHeader {
            schema_version: SCHEMA_VERSION + 1,
            ..MessageHeader::new(1, now)
        };
        assert_eq!(
            check_header(&other, Some(now)),
            Err(Rejection::UnknownVersion(SCHEMA_VERSION + 1))
        );
    }

    #[test]
    fn poses_must_be_finite_with_a_unit_quaternion() {
        let ok = [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0];
        assert!(decode_pose(&ok, "pose").is_ok());
        let mut nan = ok;
        nan[1] = f32::NAN;
        assert_eq!(decode_pose(&nan, "pose"), Err(Rejection::NonFinite("pose")));
        let mut inf = ok;
        inf[6] = f32::INFINITY;
        assert_eq!(decode_pose(&inf, "pose"), Err(Rejection::NonFinite("pose")));
        let zero = [0.0; 7];
        assert_eq!(
            decode_pose(&zero, "pose"),
            Err(Rejection::NotNormalised("pose"))
        );
        let long = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.1];
        assert_eq!(
            decode_pose(&long, "pose"),
            Err(Rejection::NotNormalised("pose"))
        );
    }

    #[test]
    fn each_rejection_has_its_own_reason() {
        let all = [
            Rejection::UnknownVersion(9),
            Rejection::NonFinite("pose"),
            Rejection::NotNormalised("pose"),
            Rejection::OverCapacity {
                field: "count",
                count: 9,
                capacity: 8,
            },
            Rejection::CountMismatch {
                field: "frames",
                count: 1,
                expected: 2,
            },
            Rejection::UnknownCode {
                field: "gripper_closed",
                code: 7,
            },
            Rejection::FutureStamp { ahead_nanos: 1 },
        ];
        let codes: std::collections::BTreeSet<usize> = all.iter().map(Rejection::code).collect();
        assert_eq!(codes.len(), all.len());
        assert_eq!(all[1].reason(), "non-finite");
        assert_eq!(
            check_count(9, 8, "count"),
            Err(Rejection::OverCapacity {
                field: "count",
                count: 9,
                capacity: 8
            })
        );
    }
}
