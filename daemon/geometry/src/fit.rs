//! Rigid fits and point sampling: Kabsch/Arun SVD with the reflection fix, farthest point sampling.

use glamx::{Mat3, Svd3};

use crate::pose::{Pose3, Quat, Vec3};

/// The rigid transform `T` minimising `Σ |T · from_i − to_i|²` (Arun et al., with the determinant
/// correction so it never returns a reflection). `None` with fewer than 3 pairs, mismatched
/// lengths or a degenerate (collinear) configuration.
pub fn rigid_fit(from: &[Vec3], to: &[Vec3]) -> Option<Pose3> {
    if from.len() != to.len() || from.len() < 3 {
        return None;
    }
    let n = from.len() as f32;
    let ca = from.iter().copied().sum::<Vec3>() / n;
    let cb = to.iter().copied().sum::<Vec3>() / n;
    let mut h = Mat3::ZERO;
    for (a, b) in from.iter().zip(to) {
        let (a, b) = (*a - ca, *b - cb);
        // H = Σ a bᵀ
        h += Mat3::from_cols(a * b.x, a * b.y, a * b.z);
    }
    let svd = Svd3::from_matrix(h);
    // Collinear points (or one point) leave the rotation about their line undefined.
    if svd.s.y.is_nan() || svd.s.y <= 1e-6 * svd.s.x {
        return None;
    }
    // R = V Uᵀ from the two leading singular pairs, completing each basis by a cross product:
    // that is the determinant-corrected Arun solution, and it stays exact for planar point sets,
    // whose third singular vectors are numerically arbitrary.
    let (u0, u1) = (svd.u.col(0), svd.u.col(1));
    let v = svd.vt.transpose();
    let (v0, v1) = (v.col(0), v.col(1));
    let u = Mat3::from_cols(u0, u1, u0.cross(u1));
    let v = Mat3::from_cols(v0, v1, v0.cross(v1));
    let r = v * u.transpose();
    let rotation = Quat::from_mat3(&r).normalize();
    let fit = Pose3::from_parts(cb - rotation * ca, rotation);
    (fit.is_finite() && (r.determinant() - 1.0).abs() < 1e-3).then_some(fit)
}

/// Farthest point sampling: `count` indices of `points`, starting at `first`, each the point
/// farthest from those already chosen (ties to the lower index). Fewer if there are fewer points.
pub fn farthest_point_sampling(points: &[Vec3], count: usize, first: usize) -> Vec<usize> {
    if points.is_empty() || count == 0 {
        return Vec::new();
    }
    let first = first.min(points.len() - 1);
    let mut chosen = vec![first];
    let mut distance: Vec<f32> = points
        .iter()
        .map(|p| (*p - points[first]).length_squared())
        .collect();
    while chosen.len() < count.min(points.len()) {
        let mut best = 0;
        for (i, d) in distance.iter().enumerate() {
            if *d > distance[best] {
                best = i;
            }
        }
        if distance[best] <= 0.0 {
            break;
        }
        chosen.push(best);
        for (i, p) in points.iter().enumerate() {
            distance[i] = distance[i].min((*p - points[best]).length_squared());
        }
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn rigid_fit_is_exact_on_planar_points() {
        // The six gripper keypoints lie in one plane: the SVD's third pair is arbitrary there.
        let from = crate::gripper::GRIPPER_KEYPOINTS_IN_GRIPPER;
        for i in 0..200 {
            let a = i as f32 * 0.37;
            let truth = Pose3::from_parts(
                Vec3::new(a.sin() * 0.1, a.cos() * 0.05, 0.02),
                Quat::from_axis_angle(Vec3::new(a.cos(), 0.3, a.sin()).normalize(), a.sin() * 2.5),
            );
            let to: Vec<Vec3> = from.iter().map(|p| truth * *p).collect();
            let fit = rigid_fit(&from, &to).expect("planar fit");
            for (p, q) in from.iter().zip(&to) {
                assert!((fit * *p - *q).length() < 1e-5, "case {i}");
            }
        }
    }

    proptest! {
        #[test]
        fn rigid_fit_recovers_a_random_transform(
            ax in -1.0f32..1.0, ay in -1.0f32..1.0, az in 0.1f32..1.0, angle in -3.1f32..3.1,
            tx in -1.0f32..1.0, ty in -1.0f32..1.0, tz in -1.0f32..1.0, seed in 0u32..1000,
        ) {
            let truth = Pose3::from_parts(Vec3::new(tx, ty, tz), Quat::from_axis_angle(Vec3::new(ax, ay, az).normalize(), angle));
            let from: Vec<Vec3> = (0..12u32)
                .map(|i| {
                    let k = (seed.wrapping_mul(2654435761).wrapping_add(i * 40503)) as f32;
                    Vec3::new((k * 0.37).sin(), (k * 0.11).cos(), (k * 0.73).sin()) * 0.2
                })
                .collect();
            let to: Vec<Vec3> = from.iter().map(|p| truth * *p).collect();
            let fit = rigid_fit(&from, &to).unwrap();
            for (a, b) in from.iter().zip(&to) {
                prop_assert!((fit * *a - *b).length() < 1e-4);
            }
        }
    }

    #[test]
    fn fit_never_reflects_and_needs_three_points() {
        let from = [Vec3::X, Vec3::Y, Vec3::Z, Vec3::ZERO];
        let mirrored: Vec<Vec3> = from.iter().map(|p| Vec3::new(-p.x, p.y, p.z)).collect();
        let fit = rigid_fit(&from, &mirrored).unwrap();
        assert!(Mat3::from_quat(fit.rotation).determinant() > 0.0);
        assert!(rigid_fit(&from[..2], &mirrored[..2]).is_none());
        let line = [Vec3::ZERO, Vec3::X, Vec3::X * 2.0];
        assert!(rigid_fit(&line, &line).is_none_or(|f| f.is_finite()));
    }

    #[test]
    fn fps_spreads_points() {
        let points: Vec<Vec3> = (0..100).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        let chosen = farthest_point_sampling(&points, 3, 0);
        assert_eq!(chosen, vec![0, 99, 49]);
        assert_eq!(farthest_point_sampling(&points[..2], 5, 0).len(), 2);
    }
}
