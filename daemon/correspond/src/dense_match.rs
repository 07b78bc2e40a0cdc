//! Inter-scene matching at episode start, per object: the paper's two-stage matcher (view
//! alignment by pooled descriptors, then dense nearest neighbours inside the masks of the top two
//! aligned view pairs) and the naive baseline (descriptors fused in 3D across views, matched in
//! 3D).

use std::collections::BTreeMap;

use matching_geometry::{fit::farthest_point_sampling, pose::Vec3};

use crate::{
    CorrespondError,
    descriptor::{DenseDescriptor, MaskDescriptors, normalise},
    rgbd::RgbdFrame,
    segment::Segmentation,
};

/// How demo points are matched to the scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatchingMethod {
    /// View alignment, then dense 2D matching on the top two aligned view pairs.
    TwoStage,
    /// Features fused in 3D across views, matched in 3D (the ablation baseline).
    Naive,
}

/// Aligned view pairs used by the two-stage matcher.
pub const ALIGNED_PAIRS: usize = 2;
/// A 3D point's feature is averaged over the views that see it within this distance, metres.
pub const FUSION_TOLERANCE_M: f32 = 0.02;
/// Most fused points kept per object on the side searched by the naive matcher.
const MAX_FUSED_POINTS: usize = 2048;

/// One object's descriptors in each view of a frame (`None` where the view does not see it).
pub type ObjectDescriptors = Vec<Option<MaskDescriptors>>;

/// A frame's descriptors: per object label, per view.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDescriptors {
    /// `objects[label][view]`.
    pub objects: BTreeMap<u8, ObjectDescriptors>,
}

/// A pixel of a frame: view and pixel index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ViewPixel {
    /// The view (camera) index.
    pub view: usize,
    /// The pixel index, row-major.
    pub pixel: u32,
}

/// Describes every object of `segmentation` in every view of `frame` that sees it; an object no
/// view sees with depth is an error naming it.
pub fn describe_frame(
    descriptor: &dyn DenseDescriptor,
    frame: &RgbdFrame,
    segmentation: &Segmentation,
) -> Result<FrameDescriptors, CorrespondError> {
    let mut objects = BTreeMap::new();
    for object in segmentation.objects() {
        let per_view = frame
            .views
            .iter()
            .enumerate()
            .map(|(v, view)| {
                let mask = segmentation.mask(v, object);
                if mask.is_empty() {
                    Ok(None)
                } else {
                    descriptor.describe(view, &mask).map(Some)
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        if per_view.iter().all(Option::is_none) {
            return Err(CorrespondError::EmptyMask { object });
        }
        objects.insert(object, per_view);
    }
    Ok(FrameDescriptors { objects })
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The best assignment of one object's demo views to scene views.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewAlignment {
    /// `S(π)`: mean over demo views of the pooled-descriptor dot product with its scene view
    /// (0 for a view pair where either side does not see the object).
    pub score: f32,
    /// `(demo view, scene view, pooled dot)` of the assignment, best pair first.
    pub pairs: Vec<(usize, usize, f32)>,
}

/// All injective maps of `n` items into `m` slots.
fn assignments(n: usize, m: usize) -> Vec<Vec<usize>> {
    let mut out = Vec::new();
    let mut current = Vec::new();
    fn extend(n: usize, m: usize, current: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
        if current.len() == n {
            out.push(current.clone());
            return;
        }
        for s in 0..m {
            if !current.contains(&s) {
                current.push(s);
                extend(n, m, current, out);
                current.pop();
            }
        }
    }
    extend(n.min(m), m, &mut current, &mut out);
    out
}

/// View alignment: the assignment π of demo views to scene views maximising the mean pooled
/// descriptor dot product.
pub fn align_views(demo: &ObjectDescriptors, scene: &ObjectDescriptors) -> ViewAlignment {
    let pool = |d: &ObjectDescriptors| -> Vec<Option<Vec<f32>>> {
        d.iter()
            .map(|v| v.as_ref().map(MaskDescriptors::pooled))
            .collect()
    };
    let (demo_pooled, scene_pooled) = (pool(demo), pool(scene));
    let mut best = ViewAlignment {
        score: f32::MIN,
        pairs: Vec::new(),
    };
    for pi in assignments(demo.len(), scene.len()) {
        let pairs: Vec<(usize, usize, f32)> = pi
            .iter()
            .enumerate()
            .map(|(d, &s)| {
                let score = match (&demo_pooled[d], &scene_pooled[s]) {
                    (Some(a), Some(b)) => dot(a, b),
                    _ => 0.0,
                };
                (d, s, score)
            })
            .collect();
        let score = pairs.iter().map(|p| p.2).sum::<f32>() / demo.len().max(1) as f32;
        if score > best.score {
            best = ViewAlignment { score, pairs };
        }
    }
    best.pairs.sort_by(|a, b| b.2.total_cmp(&a.2));
    best
}

/// For each query row of `from`, the pixel of `to` with the highest descriptor dot product.
fn nearest(from: &[&[f32]], to: &MaskDescriptors) -> Vec<(u32, f32)> {
    from.iter()
        .map(|q| {
            (0..to.pixels.len())
                .map(|k| (to.pixels[k], dot(q, to.row(k))))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((u32::MAX, f32::MIN))
        })
        .collect()
}

/// Up to `per_view` query pixels of `object` in each view, spread by farthest point sampling
/// over their world points.
pub fn sample_queries(
    frame: &RgbdFrame,
    descriptors: &ObjectDescriptors,
    per_view: usize,
) -> Vec<ViewPixel> {
    let mut out = Vec::new();
    for (v, d) in descriptors.iter().enumerate() {
        let Some(d) = d else { continue };
        let points: Vec<Vec3> = d
            .pixels
            .iter()
            .map(|&p| {
                frame.views[v]
                    .point_in_world(p as usize)
                    .unwrap_or(Vec3::ZERO)
            })
            .collect();
        let mut picked = farthest_point_sampling(&points, per_view, 0);
        picked.sort_unstable();
        out.extend(picked.into_iter().map(|k| ViewPixel {
            view: v,
            pixel: d.pixels[k],
        }));
    }
    out
}

/// Two-stage matching of `queries` (pixels of one object in `from`) to `to`: align the views,
/// then match each query of a view among the top two aligned pairs densely within the paired
/// view's mask; queries in other views get `None`. Returns the match and its dot product.
pub fn match_two_stage(
    from: &ObjectDescriptors,
    to: &ObjectDescriptors,
    queries: &[ViewPixel],
) -> Vec<Option<(ViewPixel, f32)>> {
    let alignment = align_views(from, to);
    let mut out = vec![None; queries.len()];
    for &(from_view, to_view, _) in alignment.pairs.iter().take(ALIGNED_PAIRS) {
        let (Some(a), Some(b)) = (&from[from_view], &to[to_view]) else {
            continue;
        };
        let (slots, rows): (Vec<usize>, Vec<&[f32]>) = queries
            .iter()
            .enumerate()
            .filter(|(_, q)| q.view == from_view)
            .filter_map(|(k, q)| a.at(q.pixel).map(|r| (k, r)))
            .unzip();
        for (slot, (pixel, score)) in slots.into_iter().zip(nearest(&rows, b)) {
            out[slot] = Some((
                ViewPixel {
                    view: to_view,
                    pixel,
                },
                score,
            ));
        }
    }
    out
}

/// Every described pixel of an object, view after view.
fn described_pixels(d: &ObjectDescriptors) -> Vec<ViewPixel> {
    d.iter()
        .enumerate()
        .flat_map(|(v, m)| {
            m.iter().flat_map(move |m| {
                m.pixels
                    .iter()
                    .map(move |&pixel| ViewPixel { view: v, pixel })
            })
        })
        .collect()
}

/// The fused descriptor of each of `pixels` lifted to the world: the mean descriptor of the
/// views that see its point unoccluded (their pixel at its projection lies within
/// [`FUSION_TOLERANCE_M`]), normalised.
fn fuse(frame: &RgbdFrame, d: &ObjectDescriptors, pixels: &[ViewPixel]) -> Vec<Vec<f32>> {
    let camera_from_world: Vec<_> = frame
        .views
        .iter()
        .map(|v| v.world_from_camera.inverse())
        .collect();
    let dim = d.iter().flatten().next().map(|m| m.dim).unwrap_or(0);
    pixels
        .iter()
        .map(|s| {
            let p = frame.views[s.view]
                .point_in_world(s.pixel as usize)
                .unwrap_or(Vec3::ZERO);
            let mut sum = vec![0.0; dim];
            for (v, view) in frame.views.iter().enumerate() {
                let Some(m) = &d[v] else { continue };
                let Some((u, w)) = view.intrinsics.project(camera_from_world[v] * p) else {
                    continue;
                };
                let Some(j) = view.pixel_at(u, w) else {
                    continue;
                };
                let seen = view
                    .point_in_world(j)
                    .is_some_and(|q| (q - p).length() < FUSION_TOLERANCE_M);
                if let (true, Some(row)) = (seen, m.at(j as u32)) {
                    sum.iter_mut().zip(row).for_each(|(a, b)| *a += b);
                }
            }
            normalise(&mut sum);
            sum
        })
        .collect()
}

/// The naive baseline: `queries`' fused descriptors matched to the nearest fused descriptor of
/// `to`'s object cloud (fused over all its views, subsampled to at most 2048 points), in 3D.
/// Queries that `from` does not describe get `None`.
pub fn match_naive(
    from_frame: &RgbdFrame,
    from: &ObjectDescriptors,
    to_frame: &RgbdFrame,
    to: &ObjectDescriptors,
    queries: &[ViewPixel],
) -> Vec<Option<(ViewPixel, f32)>> {
    let mut targets = described_pixels(to);
    let stride = targets.len().div_ceil(MAX_FUSED_POINTS).max(1);
    targets = targets.into_iter().step_by(stride).collect();
    let target = fuse(to_frame, to, &targets);
    let source = fuse(from_frame, from, queries);
    queries
        .iter()
        .zip(&source)
        .map(|(q, query)| {
            from.get(q.view)?.as_ref()?.at(q.pixel)?;
            target
                .iter()
                .enumerate()
                .map(|(t, d)| (t, dot(query, d)))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(t, score)| (targets[t], score))
        })
        .collect()
}

/// Which demo object each scene object is: the same label when both segmentations are the
/// source's, else greedily by the mean of the pooled descriptors over views.
pub fn associate_objects(
    demo: &FrameDescriptors,
    demo_from_source: bool,
    scene: &FrameDescriptors,
    scene_from_source: bool,
) -> Vec<(u8, u8)> {
    if demo_from_source && scene_from_source {
        return scene
            .objects
            .keys()
            .filter(|l| demo.objects.contains_key(l))
            .map(|l| (*l, *l))
            .collect();
    }
    let pooled = |d: &ObjectDescriptors| {
        let mut sum: Vec<f32> = Vec::new();
        for p in d.iter().flatten().map(MaskDescriptors::pooled) {
            sum.resize(p.len(), 0.0);
            sum.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
        }
        normalise(&mut sum);
        sum
    };
    let mut scores: Vec<(f32, u8, u8)> = Vec::new();
    for (s, sd) in &scene.objects {
        let sp = pooled(sd);
        for (d, dd) in &demo.objects {
            scores.push((dot(&sp, &pooled(dd)), *s, *d));
        }
    }
    scores.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut pairs: Vec<(u8, u8)> = Vec::new();
    for (_, s, d) in scores {
        if pairs.iter().all(|(ps, pd)| *ps != s && *pd != d) {
            pairs.push((s, d));
        }
    }
    pairs.sort_unstable();
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;

    fn descriptors(pixels: &[u32], rows: &[[f32; 2]]) -> MaskDescriptors {
        MaskDescriptors {
            dim: 2,
            pixels: pixels.to_vec(),
            data: rows.iter().flatten().copied().collect(),
        }
    }

    #[test]
    fn view_alignment_picks_the_permutation_of_most_similar_pooled_views() {
        let a = descriptors(&[0], &[[1.0, 0.0]]);
        let b = descriptors(&[0], &[[0.0, 1.0]]);
        let demo = vec![Some(a.clone()), Some(b.clone()), None];
        let scene = vec![None, Some(b), Some(a)];
        let alignment = align_views(&demo, &scene);
        assert_eq!(&alignment.pairs[..2], &[(0, 2, 1.0), (1, 1, 1.0)]);
        assert!((alignment.score - 2.0 / 3.0).abs() < 1e-6);
        assert_eq!(assignments(3, 3).len(), 6);
        assert_eq!(assignments(2, 3).len(), 6);
    }

    #[test]
    fn two_stage_matches_inside_the_aligned_view_only() {
        let demo = vec![
            Some(descriptors(&[1, 2], &[[1.0, 0.0], [0.0, 1.0]])),
            Some(descriptors(&[5], &[[-1.0, 0.0]])),
        ];
        let scene = vec![
            Some(descriptors(&[7], &[[-1.0, 0.0]])),
            Some(descriptors(&[3, 4], &[[0.0, 1.0], [0.9, 0.1]])),
        ];
        let queries = [
            ViewPixel { view: 0, pixel: 1 },
            ViewPixel { view: 0, pixel: 2 },
            ViewPixel { view: 1, pixel: 5 },
        ];
        let m = match_two_stage(&demo, &scene, &queries);
        assert_eq!(m[0].unwrap().0, ViewPixel { view: 1, pixel: 4 });
        assert_eq!(m[1].unwrap().0, ViewPixel { view: 1, pixel: 3 });
        assert_eq!(m[2].unwrap().0, ViewPixel { view: 0, pixel: 7 });
    }

    #[test]
    fn clusters_are_associated_by_pooled_descriptors() {
        let frame = |rows: [[f32; 2]; 2]| FrameDescriptors {
            objects: [
                (3, vec![Some(descriptors(&[0], &[rows[0]]))]),
                (4, vec![Some(descriptors(&[0], &[rows[1]]))]),
            ]
            .into_iter()
            .collect(),
        };
        let demo = frame([[1.0, 0.0], [0.0, 1.0]]);
        let scene = frame([[0.1, 0.9], [0.9, 0.1]]);
        assert_eq!(
            associate_objects(&demo, false, &scene, false),
            vec![(3, 4), (4, 3)]
        );
        assert_eq!(
            associate_objects(&demo, true, &scene, true),
            vec![(3, 3), (4, 4)]
        );
    }
}
