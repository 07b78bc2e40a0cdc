//! Selection of the L demo frames of a trajectory (METHOD.md, "demo frames L"): the start, the end,
//! every gripper change and every slow-down point, then frames filled in uniformly by path length.

use crate::{GeometryError, pose::Vec3};

/// A step is a slow-down point when the gripper moves less than this far (metres) from the previous
/// step while it moved at least twice as far into it.
const SLOW_DOWN_STEP_M: f32 = 1e-3;

/// Picks `count` step indices (sorted, distinct) of a trajectory of gripper positions and gripper
/// states. Mandatory frames (start, end, gripper changes, slow-downs) come first in that priority;
/// if there are more than `count`, the lowest-priority ones are dropped. The rest are filled in at
/// uniform arc length. A trajectory with fewer than `count` steps yields all of its steps.
pub fn select_keyframes(
    positions: &[Vec3],
    gripper_closed: &[bool],
    count: usize,
) -> Result<Vec<usize>, GeometryError> {
    if count == 0 {
        return Err(GeometryError::InvalidKeyframeRequest(
            "asked for zero frames".into(),
        ));
    }
    if positions.len() != gripper_closed.len() {
        return Err(GeometryError::InvalidKeyframeRequest(format!(
            "{} positions but {} gripper states",
            positions.len(),
            gripper_closed.len()
        )));
    }
    let n = positions.len();
    if n <= count {
        return Ok((0..n).collect());
    }
    let mut chosen: Vec<usize> = vec![0, n - 1];
    let push = |i: usize, chosen: &mut Vec<usize>| {
        if chosen.len() < count && !chosen.contains(&i) {
            chosen.push(i);
        }
    };
    for i in 1..n {
        if gripper_closed[i] != gripper_closed[i - 1] {
            push(i, &mut chosen);
        }
    }
    for i in 1..n - 1 {
        let before = (positions[i] - positions[i - 1]).length();
        let after = (positions[i + 1] - positions[i]).length();
        if after < SLOW_DOWN_STEP_M && before >= 2.0 * SLOW_DOWN_STEP_M {
            push(i, &mut chosen);
        }
    }
    // Fill by arc length: repeatedly take the step at the middle of the longest gap.
    let mut arc = vec![0.0f32; n];
    for i in 1..n {
        arc[i] = arc[i - 1] + (positions[i] - positions[i - 1]).length();
    }
    while chosen.len() < count {
        chosen.sort_unstable();
        let mut best: Option<(f32, usize)> = None;
        for pair in chosen.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            if b - a < 2 {
                continue;
            }
            let target = 0.5 * (arc[a] + arc[b]);
            let gap = arc[b] - arc[a];
            let gap_steps = (b - a) as f32 * 1e-6; // break ties between zero-length gaps by steps
            let mid = (a + 1..b)
                .min_by(|&x, &y| (arc[x] - target).abs().total_cmp(&(arc[y] - target).abs()))
                .unwrap_or(a + 1);
            if best.is_none_or(|(g, _)| gap + gap_steps > g) {
                best = Some((gap + gap_steps, mid));
            }
        }
        match best {
            Some((_, mid)) => chosen.push(mid),
            None => break,
        }
    }
    chosen.sort_unstable();
    Ok(chosen)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_start_end_and_gripper_changes() {
        let positions: Vec<Vec3> = (0..100)
            .map(|i| Vec3::new(i as f32 * 0.01, 0.0, 0.0))
            .collect();
        let mut closed = vec![false; 100];
        closed[40..70].iter_mut().for_each(|c| *c = true);
        let frames = select_keyframes(&positions, &closed, 10).unwrap();
        assert_eq!(frames.len(), 10);
        for must in [0, 40, 70, 99] {
            assert!(frames.contains(&must), "{frames:?} lacks {must}");
        }
        assert!(frames.windows(2).all(|w| w[0] < w[1]));
        // Filled uniformly: no gap is much longer than the average.
        let max_gap = frames.windows(2).map(|w| w[1] - w[0]).max().unwrap();
        assert!(max_gap <= 20, "{frames:?}");
    }

    #[test]
    fn short_trajectories_return_every_step_and_bad_requests_fail() {
        let positions = vec![Vec3::ZERO; 4];
        assert_eq!(
            select_keyframes(&positions, &[false; 4], 10).unwrap(),
            vec![0, 1, 2, 3]
        );
        assert!(select_keyframes(&positions, &[false; 4], 0).is_err());
        assert!(select_keyframes(&positions, &[false; 3], 2).is_err());
    }
}
