//! The 2-D lidar (paper §II-B, observation 3): M rays evenly over 2π relative to the heading,
//! range R, seeing obstacles and other agents alike; its observation is the shortest return
//! d_im = min d_i and its bearing θ_im, or, with `lidar.mask_teammates`, the shortest return
//! that is not on a teammate ([`Lidar::nearest_in`]).
//!
//! Rays are cast with parry2d (`Ball` and `Cuboid` ray casts). A scan does not test every ray
//! against every entity: the world's [`ObstacleGrid`] (a uniform grid, the broad phase) yields
//! only obstacles within reach, and for each entity only the rays inside its angular window are
//! cast — a target of bounding radius r at distance d subtends the bearings α ± asin(r/d), which
//! at the paper's defaults is a handful of the 60 rays.

use parry2d::math::{Pose, Vector};
use parry2d::query::{PointQuery, Ray, RayCast};
use parry2d::shape::{Ball, Cuboid};
use std::f32::consts::TAU;

use crate::config::SimConfig;
use crate::kinematics::{length, wrap_angle};

/// An obstacle: a circle (MVE's cylinders seen from above).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    pub centre: [f32; 2],
    pub radius: f32,
}

/// Something a ray can hit.
#[derive(Debug, Clone, Copy)]
pub enum Target {
    Circle(Circle),
    /// An agent's body: centre, heading, half length and half width.
    Body {
        centre: [f32; 2],
        heading: f32,
        half_extents: [f32; 2],
    },
}

impl Target {
    fn centre(&self) -> [f32; 2] {
        match self {
            Target::Circle(c) => c.centre,
            Target::Body { centre, .. } => *centre,
        }
    }

    fn bounding_radius(&self) -> f32 {
        match self {
            Target::Circle(c) => c.radius,
            Target::Body { half_extents, .. } => half_extents[0].hypot(half_extents[1]),
        }
    }

    /// Whether `point` lies inside (or on) the target.
    fn contains(&self, point: [f32; 2]) -> bool {
        let o = Vector::new(point[0], point[1]);
        match self {
            Target::Circle(c) => {
                Ball::new(c.radius).contains_point(&Pose::translation(c.centre[0], c.centre[1]), o)
            }
            Target::Body {
                centre,
                heading,
                half_extents,
            } => Cuboid::new(Vector::new(half_extents[0], half_extents[1]))
                .contains_point(&Pose::new(Vector::new(centre[0], centre[1]), *heading), o),
        }
    }
}

/// The sensor: ray count, range and the unit directions of its rays in the vehicle's frame.
#[derive(Debug, Clone)]
pub struct Lidar {
    range: f32,
    /// (cos, sin) of ray k's bearing 2πk/M.
    directions: Vec<[f32; 2]>,
    /// Returns within this distance of a teammate's centre are passed over
    /// (`lidar.mask_teammates` plus the body's bounding radius); `None`: every return counts.
    teammate_mask_radius: Option<f32>,
}

/// The shortest return of a scan: distance and bearing relative to the heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NearestReturn {
    pub distance: f32,
    pub bearing: f32,
}

impl Lidar {
    pub fn new(rays: usize, range: f32) -> Self {
        let directions = (0..rays)
            .map(|k| {
                let (s, c) = (TAU * k as f32 / rays as f32).sin_cos();
                [c, s]
            })
            .collect();
        Lidar {
            range,
            directions,
            teammate_mask_radius: None,
        }
    }

    /// The lidar `config` describes, its teammate mask (`lidar.mask_teammates`) sized for the
    /// vehicles' bodies.
    pub fn of(config: &SimConfig) -> Self {
        let [length, width] = config.vehicle.body;
        Lidar {
            teammate_mask_radius: config
                .lidar
                .mask_teammates
                .map(|margin| 0.5 * length.hypot(width) + margin),
            ..Lidar::new(config.lidar.rays, config.lidar.range)
        }
    }

    /// Whether returns on teammates are passed over ([`Lidar::nearest_in`]).
    pub fn masks_teammates(&self) -> bool {
        self.teammate_mask_radius.is_some()
    }

    /// The shortest return of `scan` (one distance per ray; at or beyond the range: nothing)
    /// within range, the lowest ray on ties — passing over, when the lidar masks teammates,
    /// every return whose point lies within the mask's radius of one of `teammates` (their
    /// centres in the vehicle's frame, m: x ahead, y to the left). The simulator's masked
    /// observation and a deployed car's runtime both take it from here.
    pub fn nearest_in(&self, scan: &[f32], teammates: &[[f32; 2]]) -> Option<NearestReturn> {
        debug_assert_eq!(scan.len(), self.rays());
        // Squared distances: no root per ray and teammate.
        let on_teammate = |ray: usize, d: f32| {
            self.teammate_mask_radius.is_some_and(|radius| {
                let [c, s] = self.directions[ray];
                teammates.iter().any(|t| {
                    let (dx, dy) = (d * c - t[0], d * s - t[1]);
                    dx * dx + dy * dy < radius * radius
                })
            })
        };
        let mut nearest = Nearest::new(self.range);
        for (ray, &d) in scan.iter().enumerate() {
            if d < self.range && !on_teammate(ray, d) {
                nearest.offer(ray, d);
            }
        }
        nearest.get(self)
    }

    pub fn rays(&self) -> usize {
        self.directions.len()
    }

    pub fn range(&self) -> f32 {
        self.range
    }

    /// Bearing of ray k relative to the heading, in [−π, π).
    pub fn bearing(&self, ray: usize) -> f32 {
        wrap_angle(TAU * ray as f32 / self.rays() as f32)
    }

    /// The contact reading of a sensor at `origin` inside `target`: distance 0 along the ray
    /// nearest the bearing of the target's centre, or `None` when `origin` is outside it.
    ///
    /// Inside, every ray returns 0 ([`Lidar::cast`]) and the shortest return's tie would go to
    /// ray 0, straight ahead, whatever the obstacle's side: an agent that drove into one read
    /// the same "0 ahead" until it came out (traced at level 4: up to 24 decision steps).
    /// The centre's bearing is the one the shortest return had as the body reached the surface
    /// from outside, so the reading stays continuous across it.
    pub fn contact_ray(&self, origin: [f32; 2], heading: f32, target: &Target) -> Option<usize> {
        let m = self.rays();
        let c = target.centre();
        // The bounding circle first, squared (no root on the step's path): most targets of a
        // scan are well outside it.
        let (dx, dy, r) = (c[0] - origin[0], c[1] - origin[1], target.bounding_radius());
        let outside_bound = dx * dx + dy * dy > r * r;
        if m == 0 || outside_bound || !target.contains(origin) {
            return None;
        }
        let bearing = (c[1] - origin[1]).atan2(c[0] - origin[0]) - heading;
        Some(((bearing / (TAU / m as f32)).round() as i64).rem_euclid(m as i64) as usize)
    }

    /// Casts the rays of the sensor at `origin` with `heading` that can reach `target`, calling
    /// `visit(ray, distance)` for each ray that hits it within range.
    pub fn cast(
        &self,
        origin: [f32; 2],
        heading: f32,
        target: &Target,
        visit: &mut impl FnMut(usize, f32),
    ) {
        let m = self.rays();
        if m == 0 {
            return;
        }
        let c = target.centre();
        let (dx, dy) = (c[0] - origin[0], c[1] - origin[1]);
        let d = length(dx, dy);
        let r = target.bounding_radius();
        if d - r > self.range {
            return;
        }
        let step = TAU / m as f32;
        let (first, last) = if d <= r {
            (0, m as i64 - 1)
        } else {
            let alpha = dy.atan2(dx) - heading;
            let half = (r / d).asin();
            (
                ((alpha - half) / step).ceil() as i64,
                ((alpha + half) / step).floor() as i64,
            )
        };
        let (sin_h, cos_h) = heading.sin_cos();
        let o = Vector::new(origin[0], origin[1]);
        let last = last.min(first + m as i64 - 1);
        for k in first..=last {
            let ray = k.rem_euclid(m as i64) as usize;
            let [cx, sx] = self.directions[ray];
            let dir = Vector::new(cos_h * cx - sin_h * sx, sin_h * cx + cos_h * sx);
            let hit = match target {
                Target::Circle(circle) => Ball::new(circle.radius).cast_ray(
                    &Pose::translation(circle.centre[0], circle.centre[1]),
                    &Ray::new(o, dir),
                    self.range,
                    true,
                ),
                Target::Body {
                    centre,
                    heading,
                    half_extents,
                } => Cuboid::new(Vector::new(half_extents[0], half_extents[1])).cast_ray(
                    &Pose::new(Vector::new(centre[0], centre[1]), *heading),
                    &Ray::new(o, dir),
                    self.range,
                    true,
                ),
            };
            if let Some(distance) = hit {
                visit(ray, distance);
            }
        }
    }
}

/// Accumulates the shortest return over the targets of one scan.
#[derive(Debug, Clone, Copy)]
pub struct Nearest {
    distance: f32,
    ray: Option<usize>,
}

impl Nearest {
    pub fn new(range: f32) -> Self {
        Nearest {
            distance: range,
            ray: None,
        }
    }

    #[inline]
    pub fn offer(&mut self, ray: usize, distance: f32) {
        // Ties go to the lower ray index so a scan does not depend on target order.
        if distance < self.distance
            || (distance == self.distance && self.ray.is_some_and(|r| ray < r))
        {
            self.distance = distance;
            self.ray = Some(ray);
        }
    }

    /// The shortest return, or `None` when nothing is within range.
    pub fn get(&self, lidar: &Lidar) -> Option<NearestReturn> {
        self.ray.map(|ray| NearestReturn {
            distance: self.distance,
            bearing: lidar.bearing(ray),
        })
    }
}

/// A uniform grid over the obstacles (the lidar's and the collision test's broad phase).
/// Obstacles are static within an episode, so it is rebuilt once per reset, reusing its buffers.
#[derive(Debug, Clone, Default)]
pub struct ObstacleGrid {
    circles: Vec<Circle>,
    origin: [f32; 2],
    cell: f32,
    cols: usize,
    rows: usize,
    /// Obstacles of cell c are `members[starts[c]..starts[c + 1]]` (compressed rows).
    starts: Vec<u32>,
    members: Vec<u32>,
    max_radius: f32,
}

impl ObstacleGrid {
    /// Replaces the obstacles and rebuilds the grid with square cells of side `cell`.
    pub fn rebuild(&mut self, circles: &[Circle], cell: f32) {
        self.circles.clear();
        self.circles.extend_from_slice(circles);
        self.starts.clear();
        self.members.clear();
        self.max_radius = circles.iter().map(|c| c.radius).fold(0.0, f32::max);
        if circles.is_empty() {
            self.cols = 0;
            self.rows = 0;
            return;
        }
        let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
        for c in circles {
            for a in 0..2 {
                lo[a] = lo[a].min(c.centre[a]);
                hi[a] = hi[a].max(c.centre[a]);
            }
        }
        self.origin = lo;
        self.cell = cell;
        self.cols = ((hi[0] - lo[0]) / cell) as usize + 1;
        self.rows = ((hi[1] - lo[1]) / cell) as usize + 1;
        let cells = self.cols * self.rows;
        self.starts.resize(cells + 1, 0);
        for c in circles {
            let idx = self.cell_of(c.centre);
            self.starts[idx + 1] += 1;
        }
        for i in 0..cells {
            self.starts[i + 1] += self.starts[i];
        }
        self.members.resize(circles.len(), 0);
        let mut fill: Vec<u32> = self.starts[..cells].to_vec();
        for (k, c) in circles.iter().enumerate() {
            let idx = self.cell_of(c.centre);
            self.members[fill[idx] as usize] = k as u32;
            fill[idx] += 1;
        }
    }

    fn cell_of(&self, p: [f32; 2]) -> usize {
        let col = (((p[0] - self.origin[0]) / self.cell) as usize).min(self.cols - 1);
        let row = (((p[1] - self.origin[1]) / self.cell) as usize).min(self.rows - 1);
        row * self.cols + col
    }

    /// All obstacles.
    pub fn circles(&self) -> &[Circle] {
        &self.circles
    }

    /// Calls `visit` with every obstacle whose disc may come within `reach` of `p` (a superset:
    /// the caller's exact test decides).
    #[inline]
    pub fn for_each_near(&self, p: [f32; 2], reach: f32, mut visit: impl FnMut(&Circle)) {
        if self.circles.is_empty() {
            return;
        }
        let reach = reach + self.max_radius;
        let span = |x: f32, o: f32, n: usize| -> Option<(usize, usize)> {
            let lo = ((x - reach - o) / self.cell).floor();
            let hi = ((x + reach - o) / self.cell).floor();
            if hi < 0.0 || lo >= n as f32 {
                None
            } else {
                Some((lo.max(0.0) as usize, (hi as usize).min(n - 1)))
            }
        };
        let (Some((c0, c1)), Some((r0, r1))) = (
            span(p[0], self.origin[0], self.cols),
            span(p[1], self.origin[1], self.rows),
        ) else {
            return;
        };
        for row in r0..=r1 {
            let base = row * self.cols;
            let (from, to) = (
                self.starts[base + c0] as usize,
                self.starts[base + c1 + 1] as usize,
            );
            for &k in &self.members[from..to] {
                let c = &self.circles[k as usize];
                let (dx, dy) = (c.centre[0] - p[0], c.centre[1] - p[1]);
                let limit = reach - self.max_radius + c.radius;
                if dx * dx + dy * dy <= limit * limit {
                    visit(c);
                }
            }
        }
    }
}
