//! Intra-scene point tracking behind [`PointTracker`], per view: the built-in pyramidal
//! Lucas-Kanade tracker with a forward-backward check and depth consistency. A learned tracker
//! (an ONNX CoTracker) implements the same trait.

use rayon::prelude::*;

use crate::rgbd::RgbdView;

/// A tracked point in the current image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    /// Image point (column, row), pixels; the last position where it was seen while not
    /// visible.
    pub uv: [f32; 2],
    /// Tracked into this image and seen there.
    pub visible: bool,
}

/// A point tracker for one camera's stream.
pub trait PointTracker: Send {
    /// Its name, for logs and reports.
    fn name(&self) -> &str;
    /// Starts tracking `points` (image points, pixels) from `view`.
    fn start(&mut self, view: &RgbdView, points: &[[f32; 2]]);
    /// Follows the points into the next `view` of the same camera.
    fn step(&mut self, view: &RgbdView) -> Vec<Track>;
}

/// Pyramidal Lucas-Kanade settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LucasKanadeConfig {
    /// Pyramid levels (1 = the image only).
    pub levels: usize,
    /// Half the side of the square window, pixels.
    pub half_window: i32,
    /// Gauss-Newton iterations per level.
    pub iterations: usize,
    /// Iterations stop once the update is below this, pixels.
    pub epsilon_px: f32,
    /// A point fails when tracking it back lands farther than this from where it started,
    /// pixels.
    pub forward_backward_px: f32,
    /// A point fails when its depth differs from its last seen depth by more, metres.
    pub max_depth_change_m: f32,
    /// A window whose gradient matrix has a smaller mean eigenvalue is untrackable.
    pub min_eigenvalue: f32,
}

impl Default for LucasKanadeConfig {
    fn default() -> Self {
        Self {
            levels: 3,
            half_window: 3,
            iterations: 8,
            epsilon_px: 0.02,
            forward_backward_px: 1.0,
            max_depth_change_m: 0.03,
            min_eigenvalue: 1e-5,
        }
    }
}

/// One level of an image pyramid: grey levels and their central-difference gradients.
#[derive(Debug, Clone)]
struct Level {
    width: usize,
    height: usize,
    grey: Vec<f32>,
    gradient_x: Vec<f32>,
    gradient_y: Vec<f32>,
}

/// Bilinear sample of a `width × height` image, clamped at the border.
fn bilinear(image: &[f32], width: usize, height: usize, x: f32, y: f32) -> f32 {
    let x = x.clamp(0.0, (width - 1) as f32);
    let y = y.clamp(0.0, (height - 1) as f32);
    let (x0, y0) = (x as usize, y as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |x: usize, y: usize| image[y * width + x];
    (at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx) * (1.0 - fy)
        + (at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx) * fy
}

impl Level {
    fn new(width: usize, height: usize, grey: Vec<f32>) -> Self {
        let at = |x: usize, y: usize| grey[y * width + x];
        let mut gradient_x = vec![0.0; grey.len()];
        let mut gradient_y = vec![0.0; grey.len()];
        for y in 0..height {
            for x in 0..width {
                let (l, r) = (x.saturating_sub(1), (x + 1).min(width - 1));
                let (u, d) = (y.saturating_sub(1), (y + 1).min(height - 1));
                gradient_x[y * width + x] = (at(r, y) - at(l, y)) / (r - l).max(1) as f32;
                gradient_y[y * width + x] = (at(x, d) - at(x, u)) / (d - u).max(1) as f32;
            }
        }
        Self {
            width,
            height,
            grey,
            gradient_x,
            gradient_y,
        }
    }

    fn sample(&self, x: f32, y: f32) -> f32 {
        bilinear(&self.grey, self.width, self.height, x, y)
    }

    fn sample_gradient(&self, x: f32, y: f32) -> [f32; 2] {
        [
            bilinear(&self.gradient_x, self.width, self.height, x, y),
            bilinear(&self.gradient_y, self.width, self.height, x, y),
        ]
    }

    fn half(&self) -> Level {
        let (width, height) = ((self.width / 2).max(1), (self.height / 2).max(1));
        let at = |x: usize, y: usize| {
            self.grey[y.min(self.height - 1) * self.width + x.min(self.width - 1)]
        };
        let grey = (0..width * height)
            .map(|i| {
                let (x, y) = (2 * (i % width), 2 * (i / width));
                0.25 * (at(x, y) + at(x + 1, y) + at(x, y + 1) + at(x + 1, y + 1))
            })
            .collect();
        Level::new(width, height, grey)
    }
}

fn pyramid(view: &RgbdView, levels: usize) -> Vec<Level> {
    let mut out = vec![Level::new(view.width(), view.height(), view.grey())];
    while out.len() < levels.max(1) {
        let next = out[out.len() - 1].half();
        out.push(next);
    }
    out
}

/// Tracks image point `p` (pixels, pixel centres at +0.5) from `from` to `to`.
fn lucas_kanade(
    from: &[Level],
    to: &[Level],
    p: [f32; 2],
    c: &LucasKanadeConfig,
) -> Option<[f32; 2]> {
    let mut guess = [0.0f32; 2];
    let side = (2 * c.half_window + 1) as usize;
    let mut template = vec![0.0f32; side * side];
    let mut gradient = vec![[0.0f32; 2]; side * side];
    for level in (0..from.len()).rev() {
        let scale = 1.0 / (1u32 << level) as f32;
        // Sample positions in the level's pixel grid (centre at integer + 0.5 → subtract 0.5).
        let (px, py) = (p[0] * scale - 0.5, p[1] * scale - 0.5);
        let (a, b) = (&from[level], &to[level]);
        let (mut gxx, mut gxy, mut gyy) = (0.0f32, 0.0f32, 0.0f32);
        for (k, (t, g)) in template.iter_mut().zip(gradient.iter_mut()).enumerate() {
            let dx = (k % side) as f32 - c.half_window as f32;
            let dy = (k / side) as f32 - c.half_window as f32;
            let (x, y) = (px + dx, py + dy);
            *t = a.sample(x, y);
            *g = a.sample_gradient(x, y);
            let [ix, iy] = *g;
            gxx += ix * ix;
            gxy += ix * iy;
            gyy += iy * iy;
        }
        let det = gxx * gyy - gxy * gxy;
        let area = (side * side) as f32;
        let min_eigen = 0.5 * (gxx + gyy - ((gxx - gyy).powi(2) + 4.0 * gxy * gxy).sqrt()) / area;
        if min_eigen < c.min_eigenvalue || det.abs() < 1e-12 {
            return None;
        }
        let mut d = [0.0f32; 2];
        for _ in 0..c.iterations {
            let (mut bx, mut by) = (0.0f32, 0.0f32);
            for (k, (t, g)) in template.iter().zip(&gradient).enumerate() {
                let dx = (k % side) as f32 - c.half_window as f32;
                let dy = (k / side) as f32 - c.half_window as f32;
                let j = b.sample(px + guess[0] + d[0] + dx, py + guess[1] + d[1] + dy);
                let e = t - j;
                bx += e * g[0];
                by += e * g[1];
            }
            let step = [(gyy * bx - gxy * by) / det, (gxx * by - gxy * bx) / det];
            d[0] += step[0];
            d[1] += step[1];
            if step[0].abs() < c.epsilon_px && step[1].abs() < c.epsilon_px {
                break;
            }
        }
        if level > 0 {
            guess = [2.0 * (guess[0] + d[0]), 2.0 * (guess[1] + d[1])];
        } else {
            guess = [guess[0] + d[0], guess[1] + d[1]];
        }
    }
    let q = [p[0] + guess[0], p[1] + guess[1]];
    let (w, h) = (from[0].width as f32, from[0].height as f32);
    (q[0] >= 0.0 && q[1] >= 0.0 && q[0] < w && q[1] < h && q.iter().all(|v| v.is_finite()))
        .then_some(q)
}

/// The built-in tracker: pyramidal Lucas-Kanade, forward-backward checked, each point's depth
/// required to stay near its last seen depth. A point that fails keeps its last position and is
/// tried again from there in the next image (so it comes back once uncovered).
#[derive(Debug, Clone)]
pub struct LucasKanadeTracker {
    config: LucasKanadeConfig,
    previous: Vec<Level>,
    tracks: Vec<Track>,
    last_depth_m: Vec<f32>,
}

impl LucasKanadeTracker {
    /// A tracker with `config`.
    pub fn new(config: LucasKanadeConfig) -> Self {
        Self {
            config,
            previous: Vec::new(),
            tracks: Vec::new(),
            last_depth_m: Vec::new(),
        }
    }
}

fn depth_at(view: &RgbdView, uv: [f32; 2]) -> Option<f32> {
    let i = view.pixel_at(uv[0], uv[1])?;
    let d = view.depth_m[i];
    (d > 0.0).then_some(d)
}

impl PointTracker for LucasKanadeTracker {
    fn name(&self) -> &str {
        "lucas-kanade"
    }

    fn start(&mut self, view: &RgbdView, points: &[[f32; 2]]) {
        self.previous = pyramid(view, self.config.levels);
        self.last_depth_m = points
            .iter()
            .map(|p| depth_at(view, *p).unwrap_or(0.0))
            .collect();
        self.tracks = points
            .iter()
            .zip(&self.last_depth_m)
            .map(|(p, d)| Track {
                uv: *p,
                visible: *d > 0.0,
            })
            .collect();
    }

    fn step(&mut self, view: &RgbdView) -> Vec<Track> {
        let next = pyramid(view, self.config.levels);
        let c = self.config;
        let (previous, tracks, last_depth) = (&self.previous, &self.tracks, &self.last_depth_m);
        let updated: Vec<(Track, f32)> = tracks
            .par_iter()
            .zip(last_depth.par_iter())
            .map(|(t, &last)| {
                let found = lucas_kanade(previous, &next, t.uv, &c).and_then(|q| {
                    let back = lucas_kanade(&next, previous, q, &c)?;
                    let fb = ((back[0] - t.uv[0]).powi(2) + (back[1] - t.uv[1]).powi(2)).sqrt();
                    let depth = depth_at(view, q)?;
                    let consistent = last <= 0.0 || (depth - last).abs() < c.max_depth_change_m;
                    (fb < c.forward_backward_px && consistent).then_some((q, depth))
                });
                match found {
                    Some((uv, depth)) => (Track { uv, visible: true }, depth),
                    None => (
                        Track {
                            uv: t.uv,
                            visible: false,
                        },
                        last,
                    ),
                }
            })
            .collect();
        self.tracks = updated.iter().map(|u| u.0).collect();
        self.last_depth_m = updated.iter().map(|u| u.1).collect();
        self.previous = next;
        self.tracks.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use matching_geometry::{camera::PinholeIntrinsics, pose::Pose3};

    /// A smooth textured image shifted by `(sx, sy)` pixels, with depth 1 m except a hole.
    fn textured(sx: f32, sy: f32) -> RgbdView {
        let k = PinholeIntrinsics::from_vertical_fov(80, 60, 1.0).unwrap();
        let rgb = (0..k.pixel_count())
            .map(|i| {
                let (x, y) = ((i % 80) as f32 + 0.5 - sx, (i / 80) as f32 + 0.5 - sy);
                let g = 128.0
                    + 60.0 * (x * 0.31).sin() * (y * 0.23).cos()
                    + 40.0 * (0.17 * (x + y)).sin();
                [g as u8; 3]
            })
            .collect();
        let mut depth = vec![1.0; k.pixel_count()];
        depth[29 * 80 + 60] = 0.0;
        RgbdView::new(k, Pose3::IDENTITY, depth, rgb, None).unwrap()
    }

    #[test]
    fn follows_a_shifted_texture_and_drops_points_without_depth() {
        let mut tracker = LucasKanadeTracker::new(LucasKanadeConfig::default());
        let points = [[40.5, 30.5], [20.5, 15.5], [57.5, 30.5]];
        tracker.start(&textured(0.0, 0.0), &points);
        let tracks = tracker.step(&textured(2.6, -1.4));
        for t in &tracks[..2] {
            assert!(t.visible);
        }
        for (t, p) in tracks[..2].iter().zip(&points) {
            assert!((t.uv[0] - p[0] - 2.6).abs() < 0.25, "{:?} from {p:?}", t.uv);
            assert!((t.uv[1] - p[1] + 1.4).abs() < 0.25, "{:?} from {p:?}", t.uv);
        }
        // The third lands on the pixel without depth: kept where it was, not visible.
        assert!(!tracks[2].visible);
        assert_eq!(tracks[2].uv, points[2]);
    }

    #[test]
    fn a_depth_jump_is_an_occlusion_not_a_track() {
        let mut tracker = LucasKanadeTracker::new(LucasKanadeConfig::default());
        tracker.start(&textured(0.0, 0.0), &[[40.5, 30.5]]);
        let mut nearer = textured(1.0, 0.0);
        nearer.depth_m.iter_mut().for_each(|d| *d = 0.5);
        assert!(!tracker.step(&nearer)[0].visible);
    }
}
