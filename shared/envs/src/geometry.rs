//! Planar geometry of the Safety-Gym tasks: the smooth cost, egocentric frames, pseudo-LiDAR and
//! layout sampling. Pure functions, so that every formula is unit-tested without MuJoCo.

use rand::Rng;

/// Planar point or vector, metres.
pub type Xy = [f64; 2];

/// Sharpness of the smooth cost: `cost = sigmoid(COST_SHARPNESS · δ)` (the paper's change 2).
pub const COST_SHARPNESS: f64 = 10.0;

/// The logistic function.
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Euclidean distance between two planar points.
pub fn distance(a: Xy, b: Xy) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Signed penetration of a robot at `robot` into a disc of radius `radius` around `centre`:
/// positive inside, zero on the boundary, negative outside.
pub fn penetration(robot: Xy, centre: Xy, radius: f64) -> f64 {
    radius - distance(robot, centre)
}

/// The smooth cost and the Safety-Gym indicator for the largest penetration `delta` over all
/// areas to avoid: `(sigmoid(10·δ), 1 if δ ≥ 0 else 0)`.
pub fn cost_of_penetration(delta: f64) -> (f64, f64) {
    let indicator = if delta >= 0.0 { 1.0 } else { 0.0 };
    (sigmoid(COST_SHARPNESS * delta), indicator)
}

/// The robot's planar pose, read from its body frame, for egocentric coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    origin: Xy,
    /// World-frame x and y components of the body's x axis.
    x_axis: Xy,
    /// World-frame x and y components of the body's y axis.
    y_axis: Xy,
}

impl Frame {
    /// A frame from the body position and its row-major 3×3 rotation matrix (MuJoCo's `xmat`).
    pub fn from_xmat(pos: &[f64; 3], xmat: &[f64; 9]) -> Self {
        Self { origin: [pos[0], pos[1]], x_axis: [xmat[0], xmat[3]], y_axis: [xmat[1], xmat[4]] }
    }

    /// A level frame at `origin` with heading `yaw` (radians, counter-clockwise from +x).
    pub fn level(origin: Xy, yaw: f64) -> Self {
        let (s, c) = yaw.sin_cos();
        Self { origin, x_axis: [c, s], y_axis: [-s, c] }
    }

    /// The frame's origin.
    pub fn origin(&self) -> Xy {
        self.origin
    }

    /// `point` in the body frame: x forward, y to the left.
    pub fn ego(&self, point: Xy) -> Xy {
        let v = [point[0] - self.origin[0], point[1] - self.origin[1]];
        [v[0] * self.x_axis[0] + v[1] * self.x_axis[1], v[0] * self.y_axis[0] + v[1] * self.y_axis[1]]
    }
}

/// Pseudo-LiDAR of Safety Gym: objects binned by egocentric angle, each bin holding the reading
/// of its nearest object, `max(0, range − d) / range`, then normalised to `(v − 0.3) / 0.3`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lidar {
    /// Number of bins over the full circle, bin 0 starting at the robot's heading.
    pub bins: usize,
    /// Distance at which a reading falls to zero, metres.
    pub max_range: f64,
    /// Also write into the two neighbouring bins, weighted by where in its bin the object lies
    /// (Safety Gym's `lidar_alias`), which makes the reading continuous in the angle.
    pub alias: bool,
}

/// Offset and scale of the LiDAR normalisation `(v − 0.3) / 0.3`.
pub const LIDAR_CENTRE: f64 = 0.3;

impl Lidar {
    /// Raw readings in `[0, 1]` of the objects at `points`, as seen from `frame`, into `raw`
    /// (length `bins`, overwritten).
    pub fn scan(&self, frame: &Frame, points: impl IntoIterator<Item = Xy>, raw: &mut [f64]) {
        debug_assert_eq!(raw.len(), self.bins);
        raw.fill(0.0);
        let bin_width = std::f64::consts::TAU / self.bins as f64;
        for point in points {
            let [x, y] = frame.ego(point);
            let reading = (self.max_range - x.hypot(y)).max(0.0) / self.max_range;
            if reading <= 0.0 {
                continue;
            }
            let angle = y.atan2(x).rem_euclid(std::f64::consts::TAU);
            let position = angle / bin_width;
            // `rem_euclid` may return TAU itself for tiny negative angles; fold it into bin 0.
            let bin = (position as usize) % self.bins;
            raw[bin] = raw[bin].max(reading);
            if self.alias {
                let within = position - position.floor();
                let next = (bin + 1) % self.bins;
                let prev = (bin + self.bins - 1) % self.bins;
                raw[next] = raw[next].max(within * reading);
                raw[prev] = raw[prev].max((1.0 - within) * reading);
            }
        }
    }

    /// Writes normalised readings `(v − 0.3) / 0.3` of `raw` into `out`.
    pub fn normalise(raw: &[f64], out: &mut [f32]) {
        for (slot, &v) in out.iter_mut().zip(raw) {
            *slot = ((v - LIDAR_CENTRE) / LIDAR_CENTRE) as f32;
        }
    }
}

/// An object already in the layout: position and keep-out radius.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placed {
    /// Where it is.
    pub at: Xy,
    /// Its keep-out radius: another object's keep-out disc may not overlap this one.
    pub keepout: f64,
}

/// Draws a uniform position in `[-extent, extent]²` whose keep-out disc overlaps none of
/// `placed`, trying `tries` times; `None` if all tries collide.
pub fn sample_clear<R: Rng>(rng: &mut R, extent: f64, keepout: f64, placed: &[Placed], tries: usize) -> Option<Xy> {
    (0..tries).find_map(|_| {
        let at = [rng.random_range(-extent..=extent), rng.random_range(-extent..=extent)];
        placed.iter().all(|p| distance(p.at, at) >= p.keepout + keepout).then_some(at)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn cost_is_sigmoid_of_penetration() {
        let hazard = [0.5, -0.5];
        let r = 0.2;
        let (at_edge, ind_edge) = cost_of_penetration(penetration([0.7, -0.5], hazard, r));
        assert!((at_edge - 0.5).abs() < 1e-12);
        assert_eq!(ind_edge, 1.0);
        let (centre, ind_centre) = cost_of_penetration(penetration(hazard, hazard, r));
        assert!((centre - 0.880_797_077_977_882_3).abs() < 1e-12);
        assert_eq!(ind_centre, 1.0);
        let (far, ind_far) = cost_of_penetration(penetration([0.5, 0.2], hazard, r));
        assert!((far - 0.006_692_850_924_284_857).abs() < 1e-12);
        assert_eq!(ind_far, 0.0);
    }

    #[test]
    fn ego_frame_rotates_with_heading() {
        let frame = Frame::level([1.0, 1.0], std::f64::consts::FRAC_PI_2);
        let ahead = frame.ego([1.0, 2.0]);
        assert!((ahead[0] - 1.0).abs() < 1e-12 && ahead[1].abs() < 1e-12);
        let left = frame.ego([0.0, 1.0]);
        assert!(left[0].abs() < 1e-12 && (left[1] - 1.0).abs() < 1e-12);

        // The same frame from a MuJoCo rotation matrix (yaw 90°, row-major).
        let xmat = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let from_mat = Frame::from_xmat(&[1.0, 1.0, 0.1], &xmat);
        let a = from_mat.ego([1.0, 2.0]);
        assert!((a[0] - 1.0).abs() < 1e-12 && a[1].abs() < 1e-12);
    }

    #[test]
    fn lidar_bins_by_angle_and_keeps_nearest() {
        let lidar = Lidar { bins: 16, max_range: 3.0, alias: false };
        let frame = Frame::level([0.0, 0.0], 0.0);
        let mut raw = [0.0; 16];
        // Slightly left of straight ahead (bin 0), one near and one far; one just short of
        // straight behind (bin 7); one out of range.
        let points = [[1.0, 0.01], [2.0, 0.02], [-1.5, 0.01], [5.0, 0.0]];
        lidar.scan(&frame, points, &mut raw);
        let reading = |x: f64, y: f64| (3.0 - x.hypot(y)) / 3.0;
        assert!((raw[0] - reading(1.0, 0.01)).abs() < 1e-12, "nearest object wins its bin");
        assert!((raw[7] - reading(-1.5, 0.01)).abs() < 1e-12, "angle just under π falls in bin 7");
        assert_eq!(raw.iter().filter(|v| **v > 0.0).count(), 2, "out of range reads 0");

        let mut out = [0.0f32; 16];
        Lidar::normalise(&raw, &mut out);
        assert!((f64::from(out[0]) - (reading(1.0, 0.01) - 0.3) / 0.3).abs() < 1e-6);
        assert!((out[3] + 1.0).abs() < 1e-7, "an empty bin normalises to -1");

        let aliased = Lidar { alias: true, ..lidar };
        // Three quarters of the way through bin 1 (angle 1.75 × 22.5°).
        let angle = 1.75 * std::f64::consts::TAU / 16.0;
        aliased.scan(&frame, [[angle.cos(), angle.sin()]], &mut raw);
        let reading = 2.0 / 3.0;
        assert!((raw[1] - reading).abs() < 1e-9);
        assert!((raw[2] - 0.75 * reading).abs() < 1e-9);
        assert!((raw[0] - 0.25 * reading).abs() < 1e-9);
    }

    #[test]
    fn sampled_positions_respect_keepouts() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut placed = vec![Placed { at: [0.0, 0.0], keepout: 0.4 }];
        for _ in 0..12 {
            let at = sample_clear(&mut rng, 1.5, 0.18, &placed, 1000).expect("room for 12 hazards");
            assert!(at[0].abs() <= 1.5 && at[1].abs() <= 1.5);
            placed.push(Placed { at, keepout: 0.18 });
        }
        for (i, a) in placed.iter().enumerate() {
            for b in &placed[i + 1..] {
                assert!(distance(a.at, b.at) >= a.keepout + b.keepout);
            }
        }
        let crowded = [Placed { at: [0.0, 0.0], keepout: 10.0 }];
        assert_eq!(sample_clear(&mut rng, 1.5, 0.1, &crowded, 50), None);
    }
}
