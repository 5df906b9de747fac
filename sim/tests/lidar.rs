//! Lidar ranges against analytically placed circles and boxes, and the obstacle broad phase.

use sim::lidar::{Circle, Lidar, Nearest, ObstacleGrid, Target};
use std::f32::consts::{FRAC_PI_2, PI};

fn scan(lidar: &Lidar, origin: [f32; 2], heading: f32, targets: &[Target]) -> Vec<f32> {
    let mut ranges = vec![lidar.range(); lidar.rays()];
    for t in targets {
        lidar.cast(origin, heading, t, &mut |k, d| ranges[k] = ranges[k].min(d));
    }
    ranges
}

/// Distance along a unit ray to a circle, solved analytically (smaller root of |o + s·u − c| = r).
fn ray_circle(o: [f32; 2], a: f32, c: [f32; 2], r: f32) -> Option<f32> {
    let (ux, uy) = (a.cos(), a.sin());
    let (fx, fy) = (o[0] - c[0], o[1] - c[1]);
    let b = fx * ux + fy * uy;
    let disc = b * b - (fx * fx + fy * fy - r * r);
    (disc >= 0.0)
        .then(|| -b - disc.sqrt())
        .filter(|&s| s >= 0.0)
}

#[test]
fn ranges_match_the_analytic_ray_circle_intersection() {
    let sut = Lidar::new(360, 12.0);
    let circles = [
        Circle {
            centre: [3.0, 0.5],
            radius: 0.5,
        },
        Circle {
            centre: [-2.0, -4.0],
            radius: 1.2,
        },
        Circle {
            centre: [0.0, 11.5],
            radius: 0.3,
        },
    ];
    let (origin, heading) = ([0.2, -0.1], 0.37);
    let targets: Vec<Target> = circles.iter().map(|c| Target::Circle(*c)).collect();
    let ranges = scan(&sut, origin, heading, &targets);
    for (k, &got) in ranges.iter().enumerate() {
        let a = heading + sut.bearing(k);
        let expected = circles
            .iter()
            .filter_map(|c| ray_circle(origin, a, c.centre, c.radius))
            .filter(|&s| s <= 12.0)
            .fold(12.0f32, f32::min);
        assert!(
            (got - expected).abs() < 1e-4,
            "ray {k}: {got} vs {expected}"
        );
    }
}

#[test]
fn a_box_straight_ahead_returns_the_distance_to_its_face() {
    let sut = Lidar::new(4, 5.0);
    // A 1 × 0.5 box (half extents 0.5, 0.25) centred 2 m ahead, aligned with the ray.
    let target = Target::Body {
        centre: [2.0, 0.0],
        heading: 0.0,
        half_extents: [0.5, 0.25],
    };
    let ranges = scan(&sut, [0.0, 0.0], 0.0, &[target]);
    assert!(
        (ranges[0] - 1.5).abs() < 1e-5,
        "front face at 1.5 m, got {}",
        ranges[0]
    );
    assert_eq!(&ranges[1..], &[5.0, 5.0, 5.0], "the other rays see nothing");
    // Turned by π/2, the box's half extent along the ray is its half width: the face is 1.75 m away.
    let turned = Target::Body {
        centre: [2.0, 0.0],
        heading: FRAC_PI_2,
        half_extents: [0.5, 0.25],
    };
    let ranges = scan(&sut, [0.0, 0.0], 0.0, &[turned]);
    assert!((ranges[0] - 1.75).abs() < 1e-5, "got {}", ranges[0]);
}

#[test]
fn rays_are_relative_to_the_heading() {
    let sut = Lidar::new(4, 5.0);
    let target = Target::Circle(Circle {
        centre: [0.0, 3.0],
        radius: 0.5,
    });
    // Facing +y, the circle is on ray 0; facing +x, it is on ray 1 (bearing +π/2).
    assert!((scan(&sut, [0.0, 0.0], FRAC_PI_2, &[target])[0] - 2.5).abs() < 1e-5);
    let facing_x = scan(&sut, [0.0, 0.0], 0.0, &[target]);
    assert!((facing_x[1] - 2.5).abs() < 1e-5 && facing_x[0] == 5.0);
    let mut nearest = Nearest::new(5.0);
    sut.cast([0.0, 0.0], 0.0, &target, &mut |k, d| nearest.offer(k, d));
    let hit = nearest.get(&sut).unwrap();
    assert!((hit.bearing - FRAC_PI_2).abs() < 1e-6 && (hit.distance - 2.5).abs() < 1e-5);
}

#[test]
fn the_angular_window_casts_the_same_rays_as_casting_all_of_them() {
    // A target behind the agent straddles the ±π wrap of the ray indices.
    let sut = Lidar::new(60, 2.0);
    let target = Target::Circle(Circle {
        centre: [-1.5, 0.05],
        radius: 0.4,
    });
    let windowed = scan(&sut, [0.0, 0.0], 0.0, &[target]);
    for (k, &got) in windowed.iter().enumerate() {
        let a = sut.bearing(k);
        let expected = ray_circle([0.0, 0.0], a, [-1.5, 0.05], 0.4)
            .filter(|&s| s <= 2.0)
            .unwrap_or(2.0);
        assert!(
            (got - expected).abs() < 1e-4,
            "ray {k} at {a}: {got} vs {expected}"
        );
    }
    assert!(
        windowed.iter().filter(|&&d| d < 2.0).count() >= 5,
        "several rays hit"
    );
    assert!(
        (sut.bearing(30) + PI).abs() < 1e-6,
        "ray M/2 looks straight back"
    );
}

#[test]
fn an_agent_inside_a_target_sees_it_at_zero_on_every_ray() {
    let sut = Lidar::new(8, 2.0);
    let target = Target::Circle(Circle {
        centre: [0.1, 0.0],
        radius: 0.5,
    });
    assert!(
        scan(&sut, [0.0, 0.0], 0.0, &[target])
            .iter()
            .all(|&d| d == 0.0)
    );
}

#[test]
fn the_contact_ray_points_at_the_centre_of_the_target_the_sensor_is_inside() {
    let sut = Lidar::new(8, 2.0);
    let circle = Target::Circle(Circle {
        centre: [0.1, 0.3],
        radius: 0.5,
    });
    // The centre lies at bearing atan2(0.3, 0.1) = 71.6° from +x: ray 2 (90°) is the nearest of
    // eight 45° rays; with the heading at 90° it is 18.4° to the right, ray 0.
    assert_eq!(sut.contact_ray([0.0, 0.0], 0.0, &circle), Some(2));
    assert_eq!(sut.contact_ray([0.0, 0.0], FRAC_PI_2, &circle), Some(0));
    assert_eq!(sut.contact_ray([0.0, -0.3], 0.0, &circle), None);
    // A box turned by 90°: its long side runs along y, so (0, 0.8) is inside it and (0.3, 0) not.
    let body = Target::Body {
        centre: [0.0, 0.0],
        heading: FRAC_PI_2,
        half_extents: [1.0, 0.2],
    };
    assert_eq!(sut.contact_ray([0.0, 0.8], 0.0, &body), Some(6));
    assert_eq!(sut.contact_ray([0.3, 0.0], 0.0, &body), None);
    assert_eq!(
        Lidar::new(0, 2.0).contact_ray([0.0, 0.0], 0.0, &circle),
        None
    );
}

#[test]
fn the_nearest_return_past_teammates_skips_the_rays_that_end_on_them() {
    let mut config = sim::SimConfig::default();
    config.vehicle.body = [0.3, 0.4];
    config.lidar.rays = 4;
    config.lidar.range = 5.0;
    config.lidar.mask_teammates = Some(0.1);
    let masked = Lidar::of(&config);
    // Rays ahead, left, behind, right. A teammate centred 1 m ahead (mask radius 0.25 + 0.1):
    // the return at 0.9 m ahead lies on it, those at 0.5 m to the left and 0.2 m behind do
    // not; 5.0 to the right is no return.
    let scan = [0.9, 0.5, 0.2, 5.0];
    let teammate = [[1.0, 0.0]];
    let hit = masked.nearest_in(&scan, &teammate).unwrap();
    assert_eq!(
        (hit.distance, hit.bearing),
        (0.2, masked.bearing(2)),
        "{hit:?}"
    );
    // A teammate 0.3 m behind covers the 0.2 m return too (0.1 m from its centre).
    let hit = masked
        .nearest_in(&scan, &[[1.0, 0.0], [-0.3, 0.0]])
        .unwrap();
    assert_eq!(
        (hit.distance, hit.bearing),
        (0.5, masked.bearing(1)),
        "{hit:?}"
    );
    // Without the mask, or with no teammates, the shortest return is the shortest range.
    config.lidar.mask_teammates = None;
    let plain = Lidar::of(&config);
    assert!(!plain.masks_teammates() && masked.masks_teammates());
    assert_eq!(plain.nearest_in(&scan, &teammate).unwrap().distance, 0.2);
    let everything = masked.nearest_in(&[0.9, 0.5, 0.9, 0.5], &[]).unwrap();
    assert_eq!(
        (everything.distance, everything.bearing),
        (0.5, masked.bearing(1))
    );
    // Every return on a teammate: nothing.
    assert!(
        masked
            .nearest_in(&[0.9, 5.0, 5.0, 5.0], &teammate)
            .is_none()
    );
}

#[test]
fn the_grid_yields_every_obstacle_within_reach() {
    let mut circles = Vec::new();
    let mut x = 0.37f32;
    for _ in 0..200 {
        // A deterministic scatter over [0, 40] × [−8, 8].
        x = (x * 9301.0 + 49297.0) % 233280.0;
        let u = x / 233280.0;
        x = (x * 9301.0 + 49297.0) % 233280.0;
        let v = x / 233280.0;
        circles.push(Circle {
            centre: [40.0 * u, 16.0 * v - 8.0],
            radius: 0.1 + 0.4 * u * v,
        });
    }
    let mut sut = ObstacleGrid::default();
    sut.rebuild(&circles, 2.0);
    for probe in [
        [0.0, 0.0],
        [13.3, 2.2],
        [39.9, -7.9],
        [-5.0, 0.0],
        [20.0, 9.5],
    ] {
        for reach in [0.5, 2.0, 3.7] {
            let mut near = Vec::new();
            sut.for_each_near(probe, reach, |c| near.push(*c));
            for c in &circles {
                let d = (c.centre[0] - probe[0]).hypot(c.centre[1] - probe[1]) - c.radius;
                if d <= reach {
                    assert!(
                        near.contains(c),
                        "{c:?} at {d} within {reach} of {probe:?} was skipped"
                    );
                }
            }
        }
    }
}
