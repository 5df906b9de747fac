//! Formation error E(p, q) (paper eq. 2) against brute-force minimization, and its invariances.

use proptest::prelude::*;
use sim::formation::{ErrorOptions, IdealFormation};
use std::f64::consts::TAU;

/// E by brute force: for a rotation θ the best translation matches the centroids, so
/// E(θ) = Σ|p̃_i − R(θ) q̃_i|²; scan θ on a fine grid, then refine by golden-section search.
fn brute_force_error(p: &[[f64; 2]], q: &[[f64; 2]], mirror: bool) -> f64 {
    brute_force_shares(p, q, mirror).iter().sum()
}

/// The terms |p̃_i − R(θ) q̃_i|² of E(θ) at the brute-force θ of [`brute_force_error`].
fn brute_force_shares(p: &[[f64; 2]], q: &[[f64; 2]], mirror: bool) -> Vec<f64> {
    let centre = |s: &[[f64; 2]]| {
        let n = s.len() as f64;
        [
            s.iter().map(|a| a[0]).sum::<f64>() / n,
            s.iter().map(|a| a[1]).sum::<f64>() / n,
        ]
    };
    let (cp, cq) = (centre(p), centre(q));
    let shares = |theta: f64| -> Vec<f64> {
        let (s, c) = theta.sin_cos();
        p.iter()
            .zip(q)
            .map(|(a, b)| {
                let (qx, qy) = (
                    b[0] - cq[0],
                    if mirror {
                        -(b[1] - cq[1])
                    } else {
                        b[1] - cq[1]
                    },
                );
                let (rx, ry) = (c * qx - s * qy, s * qx + c * qy);
                (a[0] - cp[0] - rx).powi(2) + (a[1] - cp[1] - ry).powi(2)
            })
            .collect()
    };
    let at = |theta: f64| -> f64 { shares(theta).iter().sum() };
    let grid = 7200;
    let step = TAU / grid as f64;
    let best = (0..grid)
        .map(|k| k as f64 * step)
        .min_by(|a, b| at(*a).total_cmp(&at(*b)))
        .unwrap();
    let (mut lo, mut hi) = (best - step, best + step);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..200 {
        let (m1, m2) = (hi - g * (hi - lo), lo + g * (hi - lo));
        if at(m1) < at(m2) { hi = m2 } else { lo = m1 }
    }
    shares(0.5 * (lo + hi))
}

fn rigid(q: &[[f64; 2]], theta: f64, t: [f64; 2]) -> Vec<[f64; 2]> {
    let (s, c) = theta.sin_cos();
    q.iter()
        .map(|a| [c * a[0] - s * a[1] + t[0], s * a[0] + c * a[1] + t[1]])
        .collect()
}

fn f32_points(p: &[[f64; 2]]) -> Vec<[f32; 2]> {
    p.iter().map(|a| [a[0] as f32, a[1] as f32]).collect()
}

fn trapezoid(s: f32) -> Vec<[f32; 2]> {
    let h = 3f32.sqrt() * s / 4.0;
    vec![[0.0, 0.0], [s, 0.0], [0.75 * s, h], [0.25 * s, h]]
}

fn points_strategy(n: usize) -> impl Strategy<Value = Vec<[f64; 2]>> {
    prop::collection::vec(prop::array::uniform2(-10.0f64..10.0), n)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn formation_error_equals_brute_force_minimization(
        (p, q) in (3usize..7).prop_flat_map(|n| (points_strategy(n), points_strategy(n)))
    ) {
        let sut = IdealFormation::from_points(&f32_points(&q)).unwrap();
        let q32: Vec<[f64; 2]> = f32_points(&q).iter().map(|a| [a[0] as f64, a[1] as f64]).collect();
        let closed = sut.error(&p, ErrorOptions::default());
        let brute = brute_force_error(&p, &q32, false);
        prop_assert!((closed - brute).abs() <= 1e-6 * brute.max(1e-9) + 1e-9, "closed {closed} brute {brute}");
    }

    #[test]
    fn error_shares_are_each_agents_part_of_the_brute_force_minimum(
        p in points_strategy(5), s in 0.5f32..5.0,
    ) {
        let sut = IdealFormation::regular_polygon(5, s).unwrap();
        let mut shares = Vec::new();
        let error = sut.error_shares(&p, ErrorOptions::default(), &mut shares);
        let brute = brute_force_shares(&p, sut.points(), false);
        let tolerance = 1e-6 * error.max(1.0);
        for (i, (share, expected)) in shares.iter().zip(&brute).enumerate() {
            prop_assert!((share - expected).abs() <= tolerance, "agent {i}: {share} vs {expected}");
        }
        prop_assert!((shares.iter().sum::<f64>() - error).abs() <= tolerance);
        // With the assignment minimized too, the parts still add up to E.
        let assigned = ErrorOptions { allow_reflection: true, optimal_assignment: true };
        let error = sut.error_shares(&p, assigned, &mut shares);
        prop_assert!((error - sut.error(&p, assigned)).abs() <= 1e-12);
        prop_assert!((shares.iter().sum::<f64>() - error).abs() <= tolerance);
    }

    #[test]
    fn formation_error_with_reflection_is_min_of_direct_and_mirrored(
        (p, q) in (3usize..7).prop_flat_map(|n| (points_strategy(n), points_strategy(n)))
    ) {
        let sut = IdealFormation::from_points(&f32_points(&q)).unwrap();
        let q32: Vec<[f64; 2]> = f32_points(&q).iter().map(|a| [a[0] as f64, a[1] as f64]).collect();
        let options = ErrorOptions { allow_reflection: true, optimal_assignment: false };
        let brute = brute_force_error(&p, &q32, false).min(brute_force_error(&p, &q32, true));
        let closed = sut.error(&p, options);
        prop_assert!((closed - brute).abs() <= 1e-6 * brute.max(1e-9) + 1e-9);
    }

    #[test]
    fn formation_error_is_invariant_to_moving_the_actual_formation(
        (p, q) in (3usize..6).prop_flat_map(|n| (points_strategy(n), points_strategy(n))),
        theta in 0.0..TAU, tx in -50.0f64..50.0, ty in -50.0f64..50.0,
    ) {
        let sut = IdealFormation::from_points(&f32_points(&q)).unwrap();
        let before = sut.error(&p, ErrorOptions::default());
        let after = sut.error(&rigid(&p, theta, [tx, ty]), ErrorOptions::default());
        prop_assert!((before - after).abs() <= 1e-9 * before.max(1.0));
    }

    #[test]
    fn formation_error_is_invariant_to_moving_the_ideal_formation(
        (p, q) in (3usize..6).prop_flat_map(|n| (points_strategy(n), points_strategy(n))),
        theta in 0.0..TAU, tx in -50.0f64..50.0, ty in -50.0f64..50.0,
    ) {
        let a = IdealFormation::from_points(&f32_points(&q)).unwrap();
        let b = IdealFormation::from_points(&f32_points(&rigid(&q, theta, [tx, ty]))).unwrap();
        let (ea, eb) = (a.error(&p, ErrorOptions::default()), b.error(&p, ErrorOptions::default()));
        prop_assert!((ea - eb).abs() <= 1e-4 * ea.max(1.0), "{ea} vs {eb}");
    }

    #[test]
    fn formation_error_is_zero_for_rotated_translated_regular_polygons(
        n in 3usize..7, side in 0.5f32..8.0, theta in 0.0..TAU, tx in -40.0f64..40.0, ty in -40.0f64..40.0,
    ) {
        let sut = IdealFormation::regular_polygon(n, side).unwrap();
        let p = rigid(sut.points(), theta, [tx, ty]);
        let e = sut.normalized_error(&p, ErrorOptions::default());
        prop_assert!(e < 1e-10, "E/G = {e}");
    }
}

#[test]
fn formation_error_is_zero_for_every_rotation_of_square_and_pentagon() {
    // The public code's SVD alignment is not exact for about a third of these rotations.
    for n in [3, 4, 5, 6] {
        let sut = IdealFormation::regular_polygon(n, 4.0).unwrap();
        for k in 0..360 {
            let p = rigid(sut.points(), (k as f64).to_radians(), [3.0, -7.0]);
            assert!(
                sut.error(&p, ErrorOptions::default()) < 1e-9,
                "n {n} rotation {k}°"
            );
        }
    }
}

#[test]
fn formation_error_of_a_mirror_image_is_zero_only_when_reflection_is_allowed() {
    let sut = IdealFormation::from_points(&trapezoid(2.0)).unwrap();
    let mirrored: Vec<[f64; 2]> = sut.points().iter().map(|a| [a[0], -a[1]]).collect();
    let p = rigid(&mirrored, 0.7, [1.0, 2.0]);
    let strict = sut.error(&p, ErrorOptions::default());
    let lenient = sut.error(
        &p,
        ErrorOptions {
            allow_reflection: true,
            optimal_assignment: false,
        },
    );
    assert!(
        strict > 0.1,
        "a mirrored trapezoid is not the trapezoid: E = {strict}"
    );
    assert!(lenient < 1e-9, "with reflection allowed E = {lenient}");
}

#[test]
fn optimal_assignment_finds_the_permutation_that_brute_force_finds() {
    let sut = IdealFormation::from_points(&trapezoid(3.0)).unwrap();
    let p = rigid(sut.points(), 1.1, [5.0, 5.0]);
    let shuffled = vec![p[2], p[0], p[3], p[1]];
    let fixed = sut.error(&shuffled, ErrorOptions::default());
    let assigned = ErrorOptions {
        allow_reflection: false,
        optimal_assignment: true,
    };
    let fit = sut.fit(&shuffled, assigned);
    assert!(fixed > 0.1);
    assert!(fit.error < 1e-9, "E with assignment = {}", fit.error);
    assert_eq!(fit.assignment, vec![2, 0, 3, 1]);
    // Brute force over every permutation agrees with the enumeration inside `error`.
    let q = sut.points();
    let mut best = f64::INFINITY;
    let perms = [
        [0, 1, 2, 3],
        [1, 0, 3, 2],
        [2, 3, 0, 1],
        [2, 0, 3, 1],
        [3, 2, 1, 0],
        [0, 2, 1, 3],
    ];
    for perm in perms {
        let qp: Vec<[f64; 2]> = perm.iter().map(|&k| q[k]).collect();
        best = best.min(brute_force_error(&shuffled, &qp, false));
    }
    assert!((best - fit.error).abs() < 1e-6);
}

#[test]
fn fit_places_the_slots_on_a_perfect_formation() {
    let sut = IdealFormation::regular_polygon(5, 2.0).unwrap();
    let p = rigid(sut.points(), 2.0, [-3.0, 4.0]);
    let fit = sut.fit(&p, ErrorOptions::default());
    for (slot, agent) in fit.slots.iter().zip(&p) {
        assert!((slot[0] - agent[0]).abs() < 1e-9 && (slot[1] - agent[1]).abs() < 1e-9);
    }
}

#[test]
fn normalizer_g_is_the_largest_squared_distance() {
    // Square of side 4: the diagonal squared is 32.
    let square = IdealFormation::regular_polygon(4, 4.0).unwrap();
    assert!((square.scale() - 32.0).abs() < 1e-5);
    // Equilateral triangle of side 2: every pair is 2 apart.
    let triangle = IdealFormation::regular_polygon(3, 2.0).unwrap();
    assert!((triangle.scale() - 4.0).abs() < 1e-5);
}
