//! Parametric surfaces of the procedural objects. Every surface maps `(u, v) ∈ [0, 1]²` to a point
//! in its part's frame, so the same `(part, u, v)` names the same semantic point on every instance
//! of a category: the ground truth of cross-instance correspondences.

use glamx::Vec3;

/// Target edge length of a tessellation, metres.
const TESSELLATION_EDGE_M: f32 = 0.012;

/// A parametric surface in its part's frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Surface {
    /// A surface of revolution about the part's z axis. `profile` is a polyline of
    /// `[radius, height]` points; `u` is the angle (a full turn), `v` the arc-length fraction along
    /// the profile.
    Revolution {
        /// The profile polyline, `[radius_m, height_m]`.
        profile: Vec<[f32; 2]>,
    },
    /// An axis-aligned box centred on the part's origin. `u` selects the face (six equal ranges:
    /// +x, −x, +y, −y, +z, −z) and the first face coordinate; `v` is the second face coordinate.
    Cuboid {
        /// Half extents, metres.
        half_extents: Vec3,
    },
    /// A circular tube swept along a polyline lying in the plane normal to `plane_normal`; `u` is
    /// the arc-length fraction along the path, `v` the angle around the tube.
    Tube {
        /// The path's points, metres.
        path: Vec<Vec3>,
        /// The tube radius, metres.
        radius: f32,
        /// Normal of the plane the path lies in.
        plane_normal: Vec3,
    },
}

/// Arc-length parameters of a polyline's vertices, normalised to `[0, 1]`.
fn arc_parameters<const D: usize>(points: &[[f32; D]]) -> Vec<f32> {
    let mut acc = vec![0.0f32; points.len()];
    for i in 1..points.len() {
        let d: f32 = (0..D)
            .map(|k| (points[i][k] - points[i - 1][k]).powi(2))
            .sum::<f32>()
            .sqrt();
        acc[i] = acc[i - 1] + d;
    }
    let total = acc.last().copied().unwrap_or(0.0).max(1e-9);
    acc.iter().map(|a| a / total).collect()
}

/// The point at arc-length fraction `t` of a polyline, with its segment's direction.
fn polyline_at<const D: usize>(
    points: &[[f32; D]],
    params: &[f32],
    t: f32,
) -> ([f32; D], [f32; D]) {
    let t = t.clamp(0.0, 1.0);
    let n = points.len();
    if n < 2 {
        return (points.first().copied().unwrap_or([0.0; D]), [0.0; D]);
    }
    let mut i = params.partition_point(|&p| p <= t).clamp(1, n - 1);
    while i < n - 1 && params[i] - params[i - 1] < 1e-9 {
        i += 1;
    }
    let (a, b) = (points[i - 1], points[i]);
    let span = (params[i] - params[i - 1]).max(1e-9);
    let s = ((t - params[i - 1]) / span).clamp(0.0, 1.0);
    let mut p = [0.0; D];
    let mut d = [0.0; D];
    for k in 0..D {
        p[k] = a[k] + (b[k] - a[k]) * s;
        d[k] = b[k] - a[k];
    }
    (p, d)
}

fn tube_frame(direction: Vec3, plane_normal: Vec3) -> (Vec3, Vec3) {
    let t = direction.normalize_or_zero();
    let n = plane_normal.normalize_or_zero();
    let side = n.cross(t).normalize_or_zero();
    (side, n)
}

impl Surface {
    /// The point at `(u, v)` in the part frame.
    pub fn point(&self, u: f32, v: f32) -> Vec3 {
        match self {
            Surface::Revolution { profile } => {
                let params = arc_parameters(profile);
                let ([r, z], _) = polyline_at(profile, &params, v);
                let theta = 2.0 * std::f32::consts::PI * u;
                Vec3::new(r * theta.cos(), r * theta.sin(), z)
            }
            Surface::Cuboid { half_extents: h } => {
                let scaled = (u.clamp(0.0, 0.999_999) * 6.0).min(5.999_999);
                let face = scaled.floor() as usize;
                let a = 2.0 * (scaled - face as f32) - 1.0;
                let b = 2.0 * v.clamp(0.0, 1.0) - 1.0;
                match face {
                    0 => Vec3::new(h.x, a * h.y, b * h.z),
                    1 => Vec3::new(-h.x, a * h.y, b * h.z),
                    2 => Vec3::new(a * h.x, h.y, b * h.z),
                    3 => Vec3::new(a * h.x, -h.y, b * h.z),
                    4 => Vec3::new(a * h.x, b * h.y, h.z),
                    _ => Vec3::new(a * h.x, b * h.y, -h.z),
                }
            }
            Surface::Tube {
                path,
                radius,
                plane_normal,
            } => {
                let raw: Vec<[f32; 3]> = path.iter().map(|p| p.to_array()).collect();
                let params = arc_parameters(&raw);
                let (c, d) = polyline_at(&raw, &params, u);
                let (side, normal) = tube_frame(Vec3::from_array(d), *plane_normal);
                let phi = 2.0 * std::f32::consts::PI * v;
                Vec3::from_array(c) + *radius * (phi.cos() * side + phi.sin() * normal)
            }
        }
    }

    /// A triangle mesh of the surface: vertices and counter-clockwise triangles. Degenerate
    /// triangles (on the axis of a revolution) are left out.
    pub fn tessellate(&self) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        match self {
            Surface::Cuboid { half_extents: h } => cuboid_mesh(*h),
            Surface::Revolution { profile } => {
                let max_r = profile.iter().map(|p| p[0]).fold(0.0f32, f32::max);
                let around = ((2.0 * std::f32::consts::PI * max_r / TESSELLATION_EDGE_M).ceil()
                    as usize)
                    .clamp(12, 40);
                let rows = refine_polyline(profile);
                grid_mesh(&rows, around, true, |[r, z], u| {
                    let theta = 2.0 * std::f32::consts::PI * u;
                    Vec3::new(r * theta.cos(), r * theta.sin(), z)
                })
            }
            Surface::Tube {
                path,
                radius,
                plane_normal,
            } => {
                let raw: Vec<[f32; 3]> = path.iter().map(|p| p.to_array()).collect();
                let params = arc_parameters(&raw);
                let length: f32 = path.windows(2).map(|w| (w[1] - w[0]).length()).sum();
                let along = ((length / TESSELLATION_EDGE_M).ceil() as usize).clamp(4, 48);
                let rows: Vec<f32> = (0..=along).map(|i| i as f32 / along as f32).collect();
                let ring = 8;
                let mut vertices = Vec::new();
                for &t in &rows {
                    let (c, d) = polyline_at(&raw, &params, t);
                    let (side, normal) = tube_frame(Vec3::from_array(d), *plane_normal);
                    for k in 0..ring {
                        let phi = 2.0 * std::f32::consts::PI * k as f32 / ring as f32;
                        vertices.push(
                            Vec3::from_array(c) + *radius * (phi.cos() * side + phi.sin() * normal),
                        );
                    }
                }
                let mut triangles = Vec::new();
                for i in 0..rows.len() - 1 {
                    for k in 0..ring {
                        let a = (i * ring + k) as u32;
                        let b = (i * ring + (k + 1) % ring) as u32;
                        let c = a + ring as u32;
                        let d = b + ring as u32;
                        triangles.push([a, b, d]);
                        triangles.push([a, d, c]);
                    }
                }
                (vertices, triangles)
            }
        }
    }
}

/// Subdivides a profile so no segment is longer than the tessellation edge; keeps every corner.
fn refine_polyline(profile: &[[f32; 2]]) -> Vec<[f32; 2]> {
    let mut rows = Vec::new();
    for (i, w) in profile.windows(2).enumerate() {
        let len = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
        let n = ((len / TESSELLATION_EDGE_M).ceil() as usize).max(1);
        let start = if i == 0 { 0 } else { 1 };
        for k in start..=n {
            let s = k as f32 / n as f32;
            rows.push([
                w[0][0] + (w[1][0] - w[0][0]) * s,
                w[0][1] + (w[1][1] - w[0][1]) * s,
            ]);
        }
    }
    if rows.is_empty() {
        rows.extend_from_slice(profile);
    }
    rows
}

/// A mesh over `rows × around` samples, wrapping around in `u`.
fn grid_mesh(
    rows: &[[f32; 2]],
    around: usize,
    skip_axis: bool,
    f: impl Fn([f32; 2], f32) -> Vec3,
) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let mut vertices = Vec::with_capacity(rows.len() * around);
    for &row in rows {
        for k in 0..around {
            vertices.push(f(row, k as f32 / around as f32));
        }
    }
    let mut triangles = Vec::new();
    for i in 0..rows.len().saturating_sub(1) {
        for k in 0..around {
            let a = (i * around + k) as u32;
            let b = (i * around + (k + 1) % around) as u32;
            let c = a + around as u32;
            let d = b + around as u32;
            let on_axis = |row: usize| skip_axis && rows[row][0].abs() < 1e-6;
            if !on_axis(i) {
                triangles.push([a, b, d]);
            }
            if !on_axis(i + 1) {
                triangles.push([a, d, c]);
            }
        }
    }
    (vertices, triangles)
}

fn cuboid_mesh(h: Vec3) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let vertices: Vec<Vec3> = (0..8)
        .map(|i| {
            Vec3::new(
                if i & 1 == 0 { -h.x } else { h.x },
                if i & 2 == 0 { -h.y } else { h.y },
                if i & 4 == 0 { -h.z } else { h.z },
            )
        })
        .collect();
    let faces = [
        [1, 3, 7, 5], // +x
        [0, 4, 6, 2], // −x
        [2, 6, 7, 3], // +y
        [0, 1, 5, 4], // −y
        [4, 5, 7, 6], // +z
        [0, 2, 3, 1], // −z
    ];
    let mut triangles = Vec::new();
    for f in faces {
        triangles.push([f[0], f[1], f[2]]);
        triangles.push([f[0], f[2], f[3]]);
    }
    (vertices, triangles)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn revolution_points_lie_on_profile_radius() {
        let s = Surface::Revolution {
            profile: vec![[0.0, 0.0], [0.05, 0.0], [0.05, 0.1]],
        };
        for (u, v) in [(0.0, 0.9), (0.3, 0.7), (0.75, 1.0)] {
            let p = s.point(u, v);
            let r = (p.x * p.x + p.y * p.y).sqrt();
            assert!((r - 0.05).abs() < 1e-5, "r = {r}");
        }
        assert!((s.point(0.2, 0.0) - Vec3::ZERO).length() < 1e-6);
        let (vertices, triangles) = s.tessellate();
        assert!(
            triangles
                .iter()
                .all(|t| t.iter().all(|&i| (i as usize) < vertices.len()))
        );
    }

    #[test]
    fn cuboid_points_lie_on_faces_and_tube_points_at_radius() {
        let h = Vec3::new(0.1, 0.2, 0.3);
        let s = Surface::Cuboid { half_extents: h };
        for i in 0..60 {
            let p = s.point(i as f32 / 60.0, 0.37);
            let on_face = (p.x.abs() - h.x).abs() < 1e-5
                || (p.y.abs() - h.y).abs() < 1e-5
                || (p.z.abs() - h.z).abs() < 1e-5;
            assert!(on_face, "{p}");
        }
        let tube = Surface::Tube {
            path: vec![
                Vec3::ZERO,
                Vec3::new(0.1, 0.0, 0.0),
                Vec3::new(0.1, 0.0, 0.1),
            ],
            radius: 0.01,
            plane_normal: Vec3::Y,
        };
        let p = tube.point(0.25, 0.4);
        let axis_point = Vec3::new(0.05, 0.0, 0.0);
        assert!(((p - axis_point).length() - 0.01).abs() < 1e-5);
    }
}
