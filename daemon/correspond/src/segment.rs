//! Object segmentation of a frame's views: the source's labels when it has them (the simulator
//! does), else the table plane by RANSAC, the gripper's box removed, and Euclidean clustering of
//! what stands on the plane, fused over all views.

use std::collections::HashMap;

use matching_geometry::pose::{Pose3, Vec3};

use crate::{
    CorrespondError,
    rgbd::{FIRST_OBJECT_LABEL, RgbdFrame, RgbdView},
};

/// "Not an object" in a [`Segmentation`] label image.
pub const NOT_OBJECT: u8 = 0;

/// Plane fitting and clustering settings for sources without labels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentConfig {
    /// A point within this distance of the plane is on it, metres.
    pub plane_tolerance_m: f32,
    /// Points less than this high above the plane are the table, metres.
    pub min_height_m: f32,
    /// Points closer than this join one cluster, metres.
    pub cluster_tolerance_m: f32,
    /// Clusters with fewer points are noise.
    pub min_cluster_points: usize,
    /// RANSAC plane hypotheses.
    pub ransac_iterations: usize,
    /// Half extents of the gripper's box in the gripper frame (x, y) and its z range, metres:
    /// points inside are the gripper.
    pub gripper_half_extent_m: [f32; 2],
    /// z range of the gripper's box in the gripper frame, metres.
    pub gripper_z_range_m: [f32; 2],
}

impl Default for SegmentConfig {
    fn default() -> Self {
        Self {
            plane_tolerance_m: 0.008,
            min_height_m: 0.008,
            cluster_tolerance_m: 0.015,
            min_cluster_points: 30,
            ransac_iterations: 200,
            gripper_half_extent_m: [0.035, 0.075],
            gripper_z_range_m: [-0.17, 0.005],
        }
    }
}

/// Per view, each pixel's object label ([`NOT_OBJECT`] or from [`FIRST_OBJECT_LABEL`] on); only
/// pixels with depth are labelled.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmentation {
    /// `labels[view][pixel]`.
    pub labels: Vec<Vec<u8>>,
    /// Whether the labels are the source's (the same object has the same label in every frame)
    /// rather than clusters (labels ordered by size, frame by frame).
    pub from_source: bool,
}

impl Segmentation {
    /// The object labels present, ascending.
    pub fn objects(&self) -> Vec<u8> {
        let mut seen = [false; 256];
        for &l in self.labels.iter().flatten() {
            seen[l as usize] = true;
        }
        (FIRST_OBJECT_LABEL..=u8::MAX)
            .filter(|l| seen[*l as usize])
            .collect()
    }

    /// The pixels of `object` in `view`.
    pub fn mask(&self, view: usize, object: u8) -> Vec<u32> {
        self.labels[view]
            .iter()
            .enumerate()
            .filter(|(_, l)| **l == object)
            .map(|(i, _)| i as u32)
            .collect()
    }
}

/// Segments `frame`: its source labels where every view has them, else plane and clusters.
pub fn segment(frame: &RgbdFrame, config: &SegmentConfig) -> Result<Segmentation, CorrespondError> {
    if frame.views.is_empty() {
        return Err(CorrespondError::BadView {
            reason: "a frame without views".into(),
        });
    }
    if let Some((v, _)) = frame
        .views
        .iter()
        .enumerate()
        .find(|(_, v)| v.depth_pixels() == 0)
    {
        return Err(CorrespondError::NoDepth { view: v });
    }
    if frame.views.iter().all(|v| v.labels.is_some()) {
        return Ok(Segmentation {
            labels: frame.views.iter().map(source_labels).collect(),
            from_source: true,
        });
    }
    cluster(frame, config)
}

fn source_labels(view: &RgbdView) -> Vec<u8> {
    let labels = view.labels.as_deref().unwrap_or(&[]);
    labels
        .iter()
        .zip(&view.depth_m)
        .map(|(l, d)| {
            if *l >= FIRST_OBJECT_LABEL && *d > 0.0 {
                *l
            } else {
                NOT_OBJECT
            }
        })
        .collect()
}

/// A plane `n · p = offset`, `n` unit, oriented towards the cameras.
#[derive(Debug, Clone, Copy)]
struct Plane {
    normal: Vec3,
    offset: f32,
}

impl Plane {
    fn height(&self, p: Vec3) -> f32 {
        self.normal.dot(p) - self.offset
    }
}

/// A small deterministic generator for RANSAC samples.
struct XorShift(u64);

impl XorShift {
    fn below(&mut self, n: usize) -> usize {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 % n as u64) as usize
    }
}

/// The plane with the most inliers among `iterations` hypotheses from point triples, normal
/// oriented towards `viewpoint`.
fn ransac_plane(
    points: &[Vec3],
    viewpoint: Vec3,
    tolerance_m: f32,
    iterations: usize,
) -> Option<Plane> {
    if points.len() < 3 {
        return None;
    }
    let stride = (points.len() / 2000).max(1);
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    let mut best: Option<(usize, Plane)> = None;
    for _ in 0..iterations {
        let [a, b, c] = [0; 3].map(|_| points[rng.below(points.len())]);
        let n = (b - a).cross(c - a);
        if n.length() < 1e-9 {
            continue;
        }
        let mut normal = n.normalize();
        if normal.dot(viewpoint - a) < 0.0 {
            normal = -normal;
        }
        let plane = Plane {
            normal,
            offset: normal.dot(a),
        };
        let inliers = points
            .iter()
            .step_by(stride)
            .filter(|p| plane.height(**p).abs() < tolerance_m)
            .count();
        if best.is_none_or(|(n, _)| inliers > n) {
            best = Some((inliers, plane));
        }
    }
    best.map(|(_, p)| p)
}

/// The table: the RANSAC plane of `points` (the frame's, world), oriented towards the cameras.
fn table_plane(
    frame: &RgbdFrame,
    points: &[Vec3],
    config: &SegmentConfig,
) -> Result<Plane, CorrespondError> {
    let viewpoint = frame
        .views
        .iter()
        .map(|v| v.world_from_camera.translation)
        .sum::<Vec3>()
        / frame.views.len().max(1) as f32;
    ransac_plane(
        points,
        viewpoint,
        config.plane_tolerance_m,
        config.ransac_iterations,
    )
    .ok_or(CorrespondError::Segmentation {
        reason: format!("no table plane among {} points", points.len()),
    })
}

fn in_gripper(gripper_from_world: &Pose3, p: Vec3, config: &SegmentConfig) -> bool {
    in_box_grown(*gripper_from_world * p, config, 0.0)
}

/// Whether `q` (gripper frame) lies in the gripper's box grown by `margin_m` on every side.
fn in_box_grown(q: Vec3, config: &SegmentConfig, margin_m: f32) -> bool {
    let [hx, hy] = config.gripper_half_extent_m;
    let [z0, z1] = config.gripper_z_range_m;
    q.x.abs() < hx + margin_m
        && q.y.abs() < hy + margin_m
        && q.z > z0 - margin_m
        && q.z < z1 + margin_m
}

/// How one camera sees the gripper where the robot state puts it: the hand–eye check of a
/// calibration. With the gripper in free space (nothing else within the margin), a camera whose
/// pose is right sees the gripper's points inside its box; one whose pose is off sees them
/// spill around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperSighting {
    /// Points inside the gripper's box.
    pub inside: usize,
    /// Points off the table within the margin around the box, not inside it.
    pub around: usize,
    /// The mean of the points inside and around, in the gripper frame, metres.
    pub centroid_in_gripper: Option<Vec3>,
}

impl GripperSighting {
    /// The share of the points seen at the gripper that lie inside its box (0 when none).
    pub fn inside_share(&self) -> f32 {
        let seen = self.inside + self.around;
        if seen == 0 {
            0.0
        } else {
            self.inside as f32 / seen as f32
        }
    }
}

/// Per view of `frame`, the points at the gripper (inside its box, or within `margin_m` around
/// it and above the table plane) relative to the gripper pose of the frame's robot state.
pub fn gripper_sightings(
    frame: &RgbdFrame,
    config: &SegmentConfig,
    margin_m: f32,
) -> Result<Vec<GripperSighting>, CorrespondError> {
    // Each view's world points, once: the plane is fitted to all of them.
    let per_view: Vec<Vec<Vec3>> = frame
        .views
        .iter()
        .map(|v| {
            (0..v.depth_m.len())
                .filter_map(|i| v.point_in_world(i))
                .collect()
        })
        .collect();
    let plane = table_plane(frame, &per_view.concat(), config)?;
    let gripper_from_world = frame.world_from_gripper.inverse();
    Ok(per_view
        .iter()
        .map(|points| {
            let (mut inside, mut around, mut sum) = (0, 0, Vec3::ZERO);
            for &p in points {
                let q = gripper_from_world * p;
                if in_box_grown(q, config, 0.0) {
                    inside += 1;
                } else if in_box_grown(q, config, margin_m) && plane.height(p) > config.min_height_m
                {
                    around += 1;
                } else {
                    continue;
                }
                sum += q;
            }
            GripperSighting {
                inside,
                around,
                centroid_in_gripper: (inside + around > 0).then(|| sum / (inside + around) as f32),
            }
        })
        .collect())
}

/// Euclidean clusters of `points` (indices), largest first, each of at least `min_points`.
fn euclidean_clusters(points: &[Vec3], tolerance_m: f32, min_points: usize) -> Vec<Vec<usize>> {
    let cell = |p: Vec3| {
        (
            (p.x / tolerance_m).floor() as i32,
            (p.y / tolerance_m).floor() as i32,
            (p.z / tolerance_m).floor() as i32,
        )
    };
    let mut grid: HashMap<(i32, i32, i32), Vec<usize>> = HashMap::new();
    for (i, p) in points.iter().enumerate() {
        grid.entry(cell(*p)).or_default().push(i);
    }
    let tolerance_sq = tolerance_m * tolerance_m;
    let mut assigned = vec![false; points.len()];
    let mut clusters = Vec::new();
    for seed in 0..points.len() {
        if assigned[seed] {
            continue;
        }
        assigned[seed] = true;
        let mut members = vec![seed];
        let mut next = 0;
        while next < members.len() {
            let p = points[members[next]];
            next += 1;
            let (cx, cy, cz) = cell(p);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let Some(ids) = grid.get(&(cx + dx, cy + dy, cz + dz)) else {
                            continue;
                        };
                        for &j in ids {
                            if !assigned[j] && (points[j] - p).length_squared() < tolerance_sq {
                                assigned[j] = true;
                                members.push(j);
                            }
                        }
                    }
                }
            }
        }
        if members.len() >= min_points {
            clusters.push(members);
        }
    }
    clusters.sort_by_key(|c| std::cmp::Reverse(c.len()));
    clusters
}

fn cluster(frame: &RgbdFrame, config: &SegmentConfig) -> Result<Segmentation, CorrespondError> {
    // (view, pixel, world point) of every pixel with depth.
    let mut pixels: Vec<(usize, usize, Vec3)> = Vec::new();
    for (v, view) in frame.views.iter().enumerate() {
        pixels.extend(
            (0..view.depth_m.len()).filter_map(|i| view.point_in_world(i).map(|p| (v, i, p))),
        );
    }
    let points: Vec<Vec3> = pixels.iter().map(|p| p.2).collect();
    let plane = table_plane(frame, &points, config)?;
    let gripper_from_world = frame.world_from_gripper.inverse();
    let standing: Vec<usize> = (0..points.len())
        .filter(|&i| {
            plane.height(points[i]) > config.min_height_m
                && !in_gripper(&gripper_from_world, points[i], config)
        })
        .collect();
    let standing_points: Vec<Vec3> = standing.iter().map(|&i| points[i]).collect();
    let clusters = euclidean_clusters(
        &standing_points,
        config.cluster_tolerance_m,
        config.min_cluster_points,
    );
    let mut labels: Vec<Vec<u8>> = frame
        .views
        .iter()
        .map(|v| vec![NOT_OBJECT; v.depth_m.len()])
        .collect();
    let max_objects = (u8::MAX - FIRST_OBJECT_LABEL) as usize + 1;
    for (k, members) in clusters.iter().take(max_objects).enumerate() {
        for &m in members {
            let (v, i, _) = pixels[standing[m]];
            labels[v][i] = FIRST_OBJECT_LABEL + k as u8;
        }
    }
    Ok(Segmentation {
        labels,
        from_source: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use matching_geometry::camera::{PinholeIntrinsics, look_at};

    /// A top-down camera over a table at z = 0 with two boxes standing on it, rendered
    /// analytically (no labels).
    fn two_boxes() -> RgbdFrame {
        let k = PinholeIntrinsics::from_vertical_fov(160, 120, 1.0).unwrap();
        let pose = look_at(Vec3::new(0.0, 0.0, 1.0), Vec3::ZERO, Vec3::Y).unwrap();
        let mut depth = vec![0.0; k.pixel_count()];
        for (i, d) in depth.iter_mut().enumerate() {
            let ray = pose.rotation * k.ray_in_camera(k.pixel_centre(i).0, k.pixel_centre(i).1);
            // The ray from z = 1 reaches height h at t = (1 - h) / -ray.z (in world units).
            let hit = |h: f32| {
                let t = (1.0 - h) / -ray.z;
                pose.translation + ray * t
            };
            let top = hit(0.05);
            let on_box = |x0: f32, x1: f32| top.x > x0 && top.x < x1 && top.y.abs() < 0.05;
            let world = if on_box(-0.2, -0.1) || on_box(0.1, 0.15) {
                top
            } else {
                hit(0.0)
            };
            *d = (pose.inverse() * world).z;
        }
        let view = RgbdView::new(k, pose, depth, vec![[128; 3]; k.pixel_count()], None).unwrap();
        RgbdFrame {
            world_from_gripper: Pose3::from_translation(Vec3::new(0.0, 0.0, 5.0)),
            gripper_closed: false,
            stamp_nanos: 0,
            views: vec![view],
        }
    }

    #[test]
    fn clusters_the_objects_standing_on_the_table_largest_first() {
        let frame = two_boxes();
        let s = segment(&frame, &SegmentConfig::default()).unwrap();
        assert!(!s.from_source);
        assert_eq!(
            s.objects(),
            vec![FIRST_OBJECT_LABEL, FIRST_OBJECT_LABEL + 1]
        );
        let big = s.mask(0, FIRST_OBJECT_LABEL);
        let small = s.mask(0, FIRST_OBJECT_LABEL + 1);
        assert!(
            big.len() > small.len() && small.len() > 30,
            "{} {}",
            big.len(),
            small.len()
        );
        for i in big {
            let p = frame.views[0].point_in_world(i as usize).unwrap();
            assert!(p.x < -0.09 && (p.z - 0.05).abs() < 1e-3, "{p}");
        }
    }

    #[test]
    fn the_gripper_box_is_not_an_object_and_source_labels_win() {
        let mut frame = two_boxes();
        frame.world_from_gripper = look_at(
            Vec3::new(-0.15, 0.0, 0.04),
            Vec3::new(-0.15, 0.0, -1.0),
            Vec3::X,
        )
        .unwrap();
        let wide_gripper = SegmentConfig {
            gripper_half_extent_m: [0.06, 0.06],
            ..SegmentConfig::default()
        };
        let s = segment(&frame, &wide_gripper).unwrap();
        assert_eq!(
            s.objects(),
            vec![FIRST_OBJECT_LABEL],
            "only the other box is left"
        );
        let n = frame.views[0].depth_m.len();
        frame.views[0].labels = Some((0..n).map(|i| if i < 10 { 7 } else { 1 }).collect());
        let s = segment(&frame, &SegmentConfig::default()).unwrap();
        assert!(s.from_source);
        assert_eq!(s.mask(0, 7), (0..10).collect::<Vec<u32>>());
        frame.views[0].depth_m.iter_mut().for_each(|d| *d = 0.0);
        assert_eq!(
            segment(&frame, &SegmentConfig::default()).unwrap_err(),
            CorrespondError::NoDepth { view: 0 }
        );
    }
}
