//! Pose paths through waypoints at a fixed spacing (MatchingEngine's trajectory synthesis: linear,
//! cubic and spherical interpolation at 1 cm and 3°).

use crate::{
    GeometryError,
    pose::{Pose3, Vec3, rotation_angle_between},
};

/// How a segment between two waypoints is shaped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Interpolation {
    /// Straight line in translation, slerp in rotation.
    Linear,
    /// Catmull-Rom spline through the neighbouring waypoints in translation, slerp in rotation.
    Cubic,
    /// A circular arc in the vertical plane through both ends, bulging upward with a sagitta of a
    /// quarter of the chord (a free-space hop); slerp in rotation. Degenerates to a line for
    /// vertical segments.
    Spherical,
}

/// The largest step allowed between consecutive poses of a path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spacing {
    /// Largest translation per step, metres.
    pub translation_m: f32,
    /// Largest rotation per step, radians.
    pub rotation_rad: f32,
}

impl Default for Spacing {
    /// 1 cm and 3°, as MatchingEngine and Instant Policy use.
    fn default() -> Self {
        Self {
            translation_m: 0.01,
            rotation_rad: 3f32.to_radians(),
        }
    }
}

impl Spacing {
    fn validate(&self) -> Result<(), GeometryError> {
        let ok = |v: f32| v.is_finite() && v > 0.0;
        if ok(self.translation_m) && ok(self.rotation_rad) {
            Ok(())
        } else {
            Err(GeometryError::InvalidSpacing {
                translation_m: self.translation_m,
                rotation_rad: self.rotation_rad,
            })
        }
    }
}

/// The translation of segment `i` (from `points[i]` to `points[i + 1]`) at parameter `s ∈ [0, 1]`.
fn segment_point(points: &[Vec3], i: usize, s: f32, mode: Interpolation) -> Vec3 {
    let a = points[i];
    let b = points[i + 1];
    match mode {
        Interpolation::Linear => a.lerp(b, s),
        Interpolation::Cubic => {
            let p0 = if i == 0 { a } else { points[i - 1] };
            let p3 = points.get(i + 2).copied().unwrap_or(b);
            let s2 = s * s;
            let s3 = s2 * s;
            0.5 * ((2.0 * a)
                + (b - p0) * s
                + (2.0 * p0 - 5.0 * a + 4.0 * b - p3) * s2
                + (3.0 * a - p0 - 3.0 * b + p3) * s3)
        }
        Interpolation::Spherical => {
            let chord = b - a;
            let horizontal = Vec3::new(chord.x, chord.y, 0.0);
            if horizontal.length() < 1e-4 {
                return a.lerp(b, s);
            }
            // Arc bulging upward: the sagitta profile 4 s (1 − s) reaches chord/4 at mid-segment.
            let sagitta = 0.25 * chord.length();
            a.lerp(b, s) + Vec3::Z * (sagitta * 4.0 * s * (1.0 - s))
        }
    }
}

/// Samples of segment `i` used to parameterise it by arc length.
const ARC_SAMPLES: usize = 64;

/// The cumulative arc length of segment `i` at `ARC_SAMPLES + 1` uniform parameter values.
fn arc_table(points: &[Vec3], i: usize, mode: Interpolation) -> Vec<f32> {
    let mut table = Vec::with_capacity(ARC_SAMPLES + 1);
    table.push(0.0);
    let mut prev = points[i];
    for k in 1..=ARC_SAMPLES {
        let p = segment_point(points, i, k as f32 / ARC_SAMPLES as f32, mode);
        let last = table.last().copied().unwrap_or(0.0);
        table.push(last + (p - prev).length());
        prev = p;
    }
    table
}

/// The curve parameter at arc-length fraction `f` of a segment.
fn parameter_at(table: &[f32], f: f32) -> f32 {
    let total = table.last().copied().unwrap_or(0.0);
    if total <= 0.0 {
        return f;
    }
    let target = f * total;
    let k = table
        .partition_point(|&l| l < target)
        .clamp(1, table.len() - 1);
    let (a, b) = (table[k - 1], table[k]);
    let s = if b > a { (target - a) / (b - a) } else { 0.0 };
    ((k - 1) as f32 + s) / (table.len() - 1) as f32
}

/// Interpolates a path through `waypoints`, each segment shaped by `modes[i]` (the segment from
/// waypoint `i` to `i + 1`), so that no step exceeds `spacing`. The result starts at the first
/// waypoint, passes through every waypoint exactly and ends at the last.
///
/// Returns, for each output pose, the index of the waypoint segment it belongs to (the pose equal
/// to waypoint `i` carries index `i`).
pub fn interpolate_path(
    waypoints: &[Pose3],
    modes: &[Interpolation],
    spacing: Spacing,
) -> Result<Vec<(Pose3, usize)>, GeometryError> {
    spacing.validate()?;
    let Some(first) = waypoints.first() else {
        return Err(GeometryError::EmptyPath);
    };
    let points: Vec<Vec3> = waypoints.iter().map(|w| w.translation).collect();
    let mut path = vec![(*first, 0)];
    for i in 0..waypoints.len() - 1 {
        let mode = modes.get(i).copied().unwrap_or(Interpolation::Linear);
        let (a, b) = (waypoints[i], waypoints[i + 1]);
        let table = arc_table(&points, i, mode);
        let length = table.last().copied().unwrap_or(0.0);
        let angle = rotation_angle_between(a.rotation, b.rotation);
        let steps = ((length / spacing.translation_m).ceil())
            .max((angle / spacing.rotation_rad).ceil())
            .max(1.0) as usize;
        for k in 1..=steps {
            let s = k as f32 / steps as f32;
            let pose = if k == steps {
                b
            } else {
                Pose3::from_parts(
                    segment_point(&points, i, parameter_at(&table, s), mode),
                    a.rotation.slerp(b.rotation, s),
                )
            };
            path.push((pose, if k == steps { i + 1 } else { i }));
        }
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::{Quat, top_down_gripper};

    fn waypoints() -> Vec<Pose3> {
        vec![
            top_down_gripper(Vec3::new(0.3, 0.0, 0.3), 0.0),
            top_down_gripper(Vec3::new(0.5, 0.1, 0.1), 0.5),
            Pose3::from_parts(Vec3::new(0.5, 0.1, 0.02), Quat::from_rotation_x(2.0)),
            top_down_gripper(Vec3::new(0.6, -0.2, 0.2), -1.0),
        ]
    }

    #[test]
    fn every_mode_respects_spacing_and_hits_waypoints() {
        let wps = waypoints();
        for mode in [
            Interpolation::Linear,
            Interpolation::Cubic,
            Interpolation::Spherical,
        ] {
            let spacing = Spacing::default();
            let path = interpolate_path(&wps, &[mode; 3], spacing).unwrap();
            for pair in path.windows(2) {
                let (a, b) = (pair[0].0, pair[1].0);
                assert!((b.translation - a.translation).length() <= spacing.translation_m * 1.05);
                assert!(
                    rotation_angle_between(a.rotation, b.rotation) <= spacing.rotation_rad * 1.05
                );
            }
            for (i, w) in wps.iter().enumerate() {
                assert!(
                    path.iter().any(
                        |(p, idx)| *idx == i && (p.translation - w.translation).length() < 1e-6
                    )
                );
            }
            assert_eq!(path.last().unwrap().0, *wps.last().unwrap());
        }
    }

    #[test]
    fn spherical_bulges_up() {
        let wps = [
            top_down_gripper(Vec3::new(0.3, 0.0, 0.1), 0.0),
            top_down_gripper(Vec3::new(0.7, 0.0, 0.1), 0.0),
        ];
        let path = interpolate_path(&wps, &[Interpolation::Spherical], Spacing::default()).unwrap();
        let top = path
            .iter()
            .map(|(p, _)| p.translation.z)
            .fold(f32::MIN, f32::max);
        assert!((top - 0.2).abs() < 0.01, "apex {top}");
    }

    #[test]
    fn bad_spacing_and_empty_paths_fail() {
        let bad = Spacing {
            translation_m: 0.0,
            rotation_rad: 0.1,
        };
        assert!(interpolate_path(&waypoints(), &[], bad).is_err());
        assert_eq!(
            interpolate_path(&[], &[], Spacing::default()).unwrap_err(),
            GeometryError::EmptyPath
        );
    }
}
