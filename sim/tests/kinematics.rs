//! The vehicle model: Ackermann arcs, rate limits, the unicycle limit.

use sim::config::VehicleConfig;
use sim::kinematics::{ActionTable, Kinematics, VehicleState};

fn mve() -> VehicleConfig {
    VehicleConfig {
        wheelbase: 0.20,
        v_max: 0.361,
        steer_max: 0.298,
        accel_max: 2.17,
        steer_rate_max: 2.10,
        dt: 1.0,
        substeps: 100,
        ..VehicleConfig::default()
    }
}

#[test]
fn constant_steering_traces_a_circle_of_radius_wheelbase_over_tan_phi() {
    let sut = Kinematics::new(&mve());
    let phi = 0.25f32;
    let v = 0.3f32;
    let mut s = VehicleState {
        x: 1.0,
        y: -2.0,
        theta: 0.4,
        v,
        steer: phi,
    };
    let radius = 0.20 / phi.tan();
    // Turning left: the centre is to the left of the heading.
    let centre = [s.x - radius * s.theta.sin(), s.y + radius * s.theta.cos()];
    for _ in 0..30 {
        sut.advance(&mut s, [v, phi]);
        let r = (s.x - centre[0]).hypot(s.y - centre[1]);
        assert!(
            (r - radius).abs() < 1e-4 * radius,
            "r = {r}, expected {radius}"
        );
    }
    // ω = v tan φ / L: after 30 s the heading turned by 30·ω.
    let omega = v * phi.tan() / 0.20;
    let turned = sim::kinematics::wrap_angle(0.4 + 30.0 * omega);
    assert!((sim::kinematics::wrap_angle(s.theta - turned)).abs() < 1e-3);
}

#[test]
fn speed_and_steering_move_toward_commands_at_bounded_rates() {
    let cfg = mve();
    let sut = Kinematics::new(&VehicleConfig {
        dt: 0.05,
        substeps: 5,
        ..cfg.clone()
    });
    let mut s = VehicleState::default();
    let mut last = s;
    for _ in 0..20 {
        sut.advance(&mut s, [cfg.v_max, -cfg.steer_max]);
        assert!((s.v - last.v).abs() <= cfg.accel_max * 0.05 + 1e-6);
        assert!((s.steer - last.steer).abs() <= cfg.steer_rate_max * 0.05 + 1e-6);
        assert!(s.v <= cfg.v_max + 1e-6 && s.steer >= -cfg.steer_max - 1e-6);
        last = s;
    }
    assert!(
        (s.v - cfg.v_max).abs() < 1e-6,
        "the speed reaches its command"
    );
    assert!(
        (s.steer + cfg.steer_max).abs() < 1e-6,
        "the steering reaches its command"
    );
}

#[test]
fn zero_wheelbase_is_the_unicycle() {
    let cfg = VehicleConfig {
        accel_max: 1e9,
        steer_rate_max: 1e9,
        dt: 0.1,
        substeps: 1,
        ..VehicleConfig::default()
    };
    let sut = Kinematics::new(&cfg);
    let (v, omega) = (0.8f32, 1.5f32);
    let mut s = VehicleState {
        x: 0.0,
        y: 0.0,
        theta: 0.3,
        v: 0.0,
        steer: 0.0,
    };
    let (x0, y0, t0) = (s.x, s.y, s.theta);
    sut.advance(&mut s, [v, omega]);
    // Exact unicycle arc over one step with constant (v, ω).
    let t1 = t0 + omega * 0.1;
    let ex = x0 + v / omega * (t1.sin() - t0.sin());
    let ey = y0 - v / omega * (t1.cos() - t0.cos());
    assert!((s.x - ex).abs() < 1e-6 && (s.y - ey).abs() < 1e-6 && (s.theta - t1).abs() < 1e-6);
    // With L = 0 the centre is the reference point itself.
    assert_eq!(sut.centre(&s), [s.x, s.y]);
}

#[test]
fn straight_driving_moves_along_the_heading() {
    let sut = Kinematics::new(&mve());
    let mut s = VehicleState {
        theta: 1.0,
        v: 0.3,
        ..VehicleState::default()
    };
    sut.advance(&mut s, [0.3, 0.0]);
    assert!((s.x - 0.3 * 1f32.cos()).abs() < 1e-5 && (s.y - 0.3 * 1f32.sin()).abs() < 1e-5);
}

#[test]
fn action_table_scales_fractions_by_limits_and_rejects_unknown_actions() {
    let cfg = mve();
    let sut = ActionTable::new(&VehicleConfig {
        actions: vec![
            [0.0, 0.0],
            [1.0, 0.0],
            [1.0, 1.0],
            [1.0, -1.0],
            [-1.0, 0.0],
            [-1.0, 1.0],
            [-1.0, -1.0],
        ],
        ..cfg.clone()
    });
    assert_eq!(sut.len(), 7);
    assert_eq!(sut.command(3, 0, 0).unwrap(), [cfg.v_max, -cfg.steer_max]);
    let err = sut.command(7, 2, 1).unwrap_err().to_string();
    assert!(
        err.contains("action 7") && err.contains("env 2") && err.contains("0..7"),
        "{err}"
    );
}
