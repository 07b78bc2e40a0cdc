//! Rigid fits and point sampling: the least-squares rigid transform (Horn's closed form, in f64),
//! farthest point sampling.

use crate::pose::{Pose3, Quat, Vec3};

/// The rigid transform `T` minimising `Σ |T · from_i − to_i|²`: Horn's closed-form solution (the
/// rotation is the unit quaternion of the largest eigenvalue of a symmetric 4×4 matrix built from
/// the cross-covariance), computed in f64, so it never returns a reflection and stays exact for
/// planar sets and for clusters whose spread is nearly the same along two axes (where an f32 SVD's
/// singular vectors drift: a 2 cm puck moved by 3 cm came out turned by 16°). `None` with fewer
/// than 3 pairs, mismatched lengths or a degenerate (collinear) configuration.
pub fn rigid_fit(from: &[Vec3], to: &[Vec3]) -> Option<Pose3> {
    if from.len() != to.len() || from.len() < 3 {
        return None;
    }
    let f64s = |v: &Vec3| [f64::from(v.x), f64::from(v.y), f64::from(v.z)];
    let n = from.len() as f64;
    let mean = |points: &[Vec3]| {
        points.iter().fold([0.0f64; 3], |m, p| {
            let p = f64s(p);
            [m[0] + p[0] / n, m[1] + p[1] / n, m[2] + p[2] / n]
        })
    };
    let (ca, cb) = (mean(from), mean(to));
    // S[i][j] = Σ (a − ā)_i (b − b̄)_j
    let mut s = [[0.0f64; 3]; 3];
    for (a, b) in from.iter().zip(to) {
        let (a, b) = (f64s(a), f64s(b));
        for i in 0..3 {
            for j in 0..3 {
                s[i][j] += (a[i] - ca[i]) * (b[j] - cb[j]);
            }
        }
    }
    let [[sxx, sxy, sxz], [syx, syy, syz], [szx, szy, szz]] = s;
    let horn = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let (values, vectors) = symmetric_eigen4(horn);
    let mut order = [0, 1, 2, 3];
    order.sort_by(|&i, &j| values[j].total_cmp(&values[i]));
    let (best, second) = (values[order[0]], values[order[1]]);
    // Collinear points leave the rotation about their line undefined: a double top eigenvalue.
    let scale = horn[0][0].abs().max(f64::MIN_POSITIVE);
    let gap = best - second;
    if gap.is_nan() || gap <= 1e-6 * scale {
        return None;
    }
    let q = vectors[order[0]];
    let rotation = Quat::from_xyzw(q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32).normalize();
    let rotated = rotate(q, ca);
    let translation = Vec3::new(
        (cb[0] - rotated[0]) as f32,
        (cb[1] - rotated[1]) as f32,
        (cb[2] - rotated[2]) as f32,
    );
    let fit = Pose3::from_parts(translation, rotation);
    fit.is_finite().then_some(fit)
}

/// `v` rotated by the unit quaternion `q = [w, x, y, z]`, in f64.
fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let norm = (q.iter().map(|x| x * x).sum::<f64>()).sqrt();
    let [w, x, y, z] = q.map(|c| c / norm);
    // v + 2 w (u × v) + 2 u × (u × v), u = (x, y, z)
    let uv = [
        y * v[2] - z * v[1],
        z * v[0] - x * v[2],
        x * v[1] - y * v[0],
    ];
    let uuv = [
        y * uv[2] - z * uv[1],
        z * uv[0] - x * uv[2],
        x * uv[1] - y * uv[0],
    ];
    [
        v[0] + 2.0 * (w * uv[0] + uuv[0]),
        v[1] + 2.0 * (w * uv[1] + uuv[1]),
        v[2] + 2.0 * (w * uv[2] + uuv[2]),
    ]
}

/// Eigenvalues and unit eigenvectors (`vectors[k]` for `values[k]`) of a symmetric 4×4 matrix, by
/// cyclic Jacobi rotations.
fn symmetric_eigen4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0f64; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let norm: f64 = a.iter().flatten().map(|x| x * x).sum::<f64>().sqrt();
    for _sweep in 0..64 {
        let off: f64 = (0..4)
            .flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum::<f64>()
            .sqrt();
        if off <= 1e-15 * norm || off == 0.0 {
            break;
        }
        for p in 0..3 {
            for q in p + 1..4 {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in &mut a {
                    let (akp, akq) = (row[p], row[q]);
                    row[p] = c * akp - s * akq;
                    row[q] = s * akp + c * akq;
                }
                let (row_p, row_q) = (a[p], a[q]);
                for k in 0..4 {
                    a[p][k] = c * row_p[k] - s * row_q[k];
                    a[q][k] = s * row_p[k] + c * row_q[k];
                }
                for row in &mut v {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let values = [a[0][0], a[1][1], a[2][2], a[3][3]];
    let vectors = std::array::from_fn(|k| [v[0][k], v[1][k], v[2][k], v[3][k]]);
    (values, vectors)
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
    fn rigid_fit_is_exact_on_a_small_translated_cluster() {
        // Seven surface points of a 2 cm puck, moved by (2.7, 1.3, 0) cm (seen in Meta-World).
        let from = [
            Vec3::new(-0.059395798, 0.6062947, 0.0034749657),
            Vec3::new(-0.061692446, 0.61743486, 0.04000622),
            Vec3::new(-0.024052115, 0.6129179, -5.2452087e-6),
            Vec3::new(-0.034469273, 0.5992334, 0.027651794),
            Vec3::new(-0.03394757, 0.63537055, 0.007657051),
            Vec3::new(-0.054260317, 0.60105705, 0.023462206),
            Vec3::new(-0.02448366, 0.6125426, 0.03999497),
        ];
        let shift = Vec3::new(0.0268006, 0.0127105, 0.0);
        let to: Vec<Vec3> = from.iter().map(|p| *p + shift).collect();
        let fit = rigid_fit(&from, &to).expect("fit");
        for (p, q) in from.iter().zip(&to) {
            assert!(
                (fit * *p - *q).length() < 1e-4,
                "{:?} -> {:?}, want {q:?}",
                p,
                fit * *p
            );
        }
    }

    #[test]
    fn fit_never_reflects_and_needs_three_points() {
        let from = [Vec3::X, Vec3::Y, Vec3::Z, Vec3::ZERO];
        let mirrored: Vec<Vec3> = from.iter().map(|p| Vec3::new(-p.x, p.y, p.z)).collect();
        let fit = rigid_fit(&from, &mirrored).unwrap();
        assert!(glamx::Mat3::from_quat(fit.rotation).determinant() > 0.0);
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
