//! The world as a whole: observations, rewards, disconnections, determinism, buffer layout and
//! configuration errors.

use std::f32::consts::{FRAC_PI_2, PI};
use std::sync::Arc;

use sim::config::{
    FormationCredit, FormationPenalty, NavigationCredit, NavigationTarget, ObservationConfig,
    RewardConfig, ScheduledDisconnection, SimConfig,
};
use sim::controller::ObservationBuffers;
use sim::kinematics::VehicleState;
use sim::lidar::Circle;
use sim::{Done, ObsLayout, StepBuffers, VecEnv, World, WorldParams};

/// The paper's setting: these tests check the paper's equations, which relform's default reward
/// reshapes, on the paper's observation (docs/SIM.md).
fn paper_config() -> SimConfig {
    SimConfig {
        reward: RewardConfig::paper(),
        observation: ObservationConfig {
            team_destination: false,
            neighbour_order: sim::config::NeighbourOrder::ByIndex,
        },
        ..SimConfig::default()
    }
}

/// A vehicle standing at (x, y) with heading theta.
fn facing(x: f32, y: f32, theta: f32) -> VehicleState {
    VehicleState {
        x,
        y,
        theta,
        v: 0.0,
        steer: 0.0,
    }
}

fn params(config: SimConfig) -> Arc<WorldParams> {
    Arc::new(WorldParams::new(config).expect("valid configuration"))
}

/// A vehicle standing at (x, y), heading along +x.
fn at_rest(x: f32, y: f32) -> VehicleState {
    facing(x, y, 0.0)
}

fn observe(world: &mut World) -> ObservationBuffers {
    let mut b = ObservationBuffers::for_world(world);
    b.observe(world);
    b
}

/// A scene with agents close enough to see each other and an obstacle in lidar range.
fn scene() -> (Vec<VehicleState>, Vec<Circle>, [f32; 2]) {
    let v = facing;
    (
        vec![
            v(0.0, 0.0, 0.3),
            v(1.2, 0.4, -1.0),
            v(0.5, -1.1, 2.5),
            v(-0.9, 0.8, -2.9),
        ],
        vec![
            Circle {
                centre: [0.8, 1.3],
                radius: 0.3,
            },
            Circle {
                centre: [-1.0, -1.0],
                radius: 0.45,
            },
        ],
        [30.0, 4.0],
    )
}

fn transform(p: [f32; 2], phi: f32, t: [f32; 2]) -> [f32; 2] {
    let (s, c) = phi.sin_cos();
    [c * p[0] - s * p[1] + t[0], s * p[0] + c * p[1] + t[1]]
}

#[test]
fn relative_observations_are_unchanged_when_the_world_is_rotated_and_translated() {
    let config = SimConfig {
        lidar: sim::config::LidarConfig {
            rays: 360,
            range: 2.0,
            ..Default::default()
        },
        ..paper_config()
    };
    let p = params(config);
    let (vehicles, obstacles, destination) = scene();
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    world.place(&vehicles, &obstacles, destination).unwrap();
    let before = observe(&mut world);

    let (phi, t) = (1.234f32, [-17.0f32, 42.0f32]);
    let moved: Vec<VehicleState> = vehicles
        .iter()
        .map(|s| {
            let [x, y] = transform([s.x, s.y], phi, t);
            VehicleState {
                x,
                y,
                theta: sim::kinematics::wrap_angle(s.theta + phi),
                ..*s
            }
        })
        .collect();
    let moved_obstacles: Vec<Circle> = obstacles
        .iter()
        .map(|c| Circle {
            centre: transform(c.centre, phi, t),
            radius: c.radius,
        })
        .collect();
    let mut rotated = World::new(p, 0, 1).unwrap();
    rotated
        .place(&moved, &moved_obstacles, transform(destination, phi, t))
        .unwrap();
    let after = observe(&mut rotated);

    let layout = world.params().layout;
    for (k, (a, b)) in before.obs.iter().zip(&after.obs).enumerate() {
        assert!(
            (a - b).abs() < 2e-4,
            "obs[{k}] (agent {}, offset {}): {a} vs {b}",
            k / layout.width(),
            k % layout.width()
        );
    }
    assert!((world.formation_error() - rotated.formation_error()).abs() < 1e-4);
    // The scene was built so that every agent sees something on its lidar.
    for i in 0..4 {
        assert!(
            world.lidar_nearest(i).is_some(),
            "agent {i} should see a neighbour or an obstacle"
        );
    }
}

#[test]
fn observation_holds_range_and_bearing_in_the_agents_frame() {
    let p = params(paper_config());
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    let v = facing;
    // Agent 0 at the origin facing +y; agent 1 three metres to its right (at +x).
    world
        .place(
            &[
                v(0.0, 0.0, PI / 2.0),
                v(3.0, 0.0, 0.0),
                v(0.0, 5.0, 0.0),
                v(-4.0, 0.0, 0.0),
            ],
            &[],
            [0.0, -10.0],
        )
        .unwrap();
    let b = observe(&mut world);
    let layout = p.layout;
    let row = &b.obs[..layout.width()];
    let n1 = &row[layout.neighbour(ObsLayout::slot_of(0, 1))];
    assert!(
        (n1[0] - 3.0).abs() < 1e-6
            && (n1[1] - 0.0).abs() < 1e-6
            && (n1[2] + 1.0).abs() < 1e-6
            && n1[3] == 1.0
    );
    let n2 = &row[layout.neighbour(ObsLayout::slot_of(0, 2))];
    assert!(
        (n2[0] - 5.0).abs() < 1e-6 && (n2[1] - 1.0).abs() < 1e-6,
        "straight ahead: {n2:?}"
    );
    let dest = &row[layout.destination()];
    assert!(
        (dest[0] - 10.0).abs() < 1e-6 && (dest[1] + 1.0).abs() < 1e-6,
        "straight behind: {dest:?}"
    );
    let lidar = &row[layout.lidar()];
    assert_eq!(lidar, &[2.0, 0.0, 0.0], "nothing within 2 m");
}

#[test]
fn the_team_destination_is_the_destination_seen_from_the_centroid_of_the_agents_heard() {
    let world_with = |link_dropout: f32| {
        let mut config = SimConfig::default();
        config.observation.team_destination = true;
        config.sensing.link_dropout = link_dropout;
        let mut world = World::new(params(config), 0, 1).unwrap();
        let vehicles = [
            (0.3, -1.2, 0.4),
            (2.1, 0.5, -2.0),
            (-0.7, 1.9, 1.1),
            (1.4, -2.6, 3.0),
        ]
        .map(|(x, y, theta)| VehicleState {
            theta,
            ..at_rest(x, y)
        });
        world.place(&vehicles, &[], [41.0, 3.5]).unwrap();
        (world, vehicles)
    };

    // Everyone heard: the destination less the centroid of all four (MPE bodies are centred on
    // their state), turned into each agent's frame.
    let (mut world, vehicles) = world_with(0.0);
    let b = observe(&mut world);
    let layout = world.params().layout;
    assert_eq!(layout.width(), 4 * 3 + 9);
    let centroid = vehicles
        .iter()
        .fold([0.0, 0.0], |c, v| [c[0] + v.x / 4.0, c[1] + v.y / 4.0]);
    let (dx, dy) = (41.0 - centroid[0], 3.5 - centroid[1]);
    for (i, v) in vehicles.iter().enumerate() {
        let row = &b.obs[i * layout.width()..(i + 1) * layout.width()];
        let block = &row[layout.team_destination().unwrap()];
        let d = dx.hypot(dy);
        let bearing = dy.atan2(dx) - v.theta;
        let expected = [d, bearing.cos(), bearing.sin()];
        for (got, want) in block.iter().zip(expected) {
            assert!(
                (got - want).abs() < 1e-4,
                "agent {i}: {block:?} vs {expected:?}"
            );
        }
        // The lidar block moved behind it.
        let nearest = world.lidar_nearest(i).map_or(2.0, |hit| hit.distance);
        assert_eq!(row[layout.lidar()][0], nearest, "agent {i}");
    }

    // No one heard: the team is the agent alone, and the block is its own destination.
    let (mut world, _) = world_with(1.0);
    let b = observe(&mut world);
    for i in 0..4 {
        let row = &b.obs[i * layout.width()..(i + 1) * layout.width()];
        let (own, team) = (
            &row[layout.destination()],
            &row[layout.team_destination().unwrap()],
        );
        for (a, b) in own.iter().zip(team) {
            assert!((a - b).abs() < 1e-4, "agent {i}: {own:?} vs {team:?}");
        }
    }
}

#[test]
fn the_lidar_sees_other_agents_bodies() {
    let p = params(paper_config());
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    let v = facing;
    // Agent 1's 0.2 m box sits 1.5 m straight ahead of agent 0: its near face is 1.4 m away.
    world
        .place(
            &[
                v(0.0, 0.0, 0.0),
                v(1.5, 0.0, 0.0),
                v(-10.0, 10.0, 0.0),
                v(10.0, -10.0, 0.0),
            ],
            &[],
            [40.0, 0.0],
        )
        .unwrap();
    let b = observe(&mut world);
    let hit = world.lidar_nearest(0).expect("agent 1 is within range");
    assert!(
        (hit.distance - 1.4).abs() < 1e-5 && hit.bearing.abs() < 1e-6,
        "{hit:?}"
    );
    // Agent 1 sees agent 0 straight behind it.
    let back = world.lidar_nearest(1).unwrap();
    assert!(
        (back.distance - 1.4).abs() < 1e-5 && (back.bearing.abs() - PI).abs() < 1e-5,
        "{back:?}"
    );
    assert!(world.lidar_nearest(2).is_none());
    let lidar = &b.obs[p.layout.lidar()];
    assert!((lidar[0] - 1.4).abs() < 1e-5 && (lidar[1] - 1.0).abs() < 1e-6);
}

#[test]
fn a_lidar_that_masks_teammates_reads_the_obstacle_behind_them() {
    let mut config = paper_config();
    config.lidar.mask_teammates = Some(0.05);
    let p = params(config);
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    let v = facing;
    // Agent 1's 0.2 m box 0.6 m straight ahead of agent 0 (its face 0.5 m away, what the paper's
    // lidar reads), an obstacle of radius 0.2 whose centre is 1.2 m to agent 0's left (its
    // surface 1.0 m away); agents 2 and 3 alone far away, 0.5 m apart.
    let vehicles = [
        v(0.0, 0.0, 0.0),
        v(0.6, 0.0, 0.0),
        v(-10.0, 10.0, 0.0),
        v(-10.5, 10.0, 0.0),
    ];
    let obstacles = [Circle {
        centre: [0.0, 1.2],
        radius: 0.2,
    }];
    world.place(&vehicles, &obstacles, [40.0, 0.0]).unwrap();
    let b = observe(&mut world);
    let hit = world
        .lidar_nearest(0)
        .expect("the obstacle is within range");
    assert!(
        (hit.distance - 1.0).abs() < 1e-4 && (hit.bearing - PI / 2.0).abs() < 1e-5,
        "{hit:?}"
    );
    // Agent 1 reads the same obstacle, 1.14 m away behind its left, past agent 0 0.5 m behind it.
    let behind = world.lidar_nearest(1).unwrap();
    assert!(
        behind.distance > 1.14 && behind.distance < 1.16 && behind.bearing > FRAC_PI_2,
        "{behind:?}"
    );
    // Agents 2 and 3 see nothing but each other within their 2 m: masked, nothing is left.
    assert!(world.lidar_nearest(2).is_none() && world.lidar_nearest(3).is_none());
    // The scan itself still sees the teammate, as a real lidar does.
    assert!((world.scan(0)[0] - 0.5).abs() < 1e-5);
    let lidar = &b.obs[p.layout.lidar()];
    assert!(
        (lidar[0] - 1.0).abs() < 1e-4 && lidar[2] > 0.999,
        "{lidar:?}"
    );
    let row2 = &b.obs[2 * p.layout.width()..3 * p.layout.width()];
    assert_eq!(
        row2[p.layout.lidar()],
        [2.0, 0.0, 0.0],
        "agent 2: nothing in range"
    );

    // A teammate not heard (every link dropped) is not masked: agent 0 reads agent 1's face.
    let mut deaf = p.config().clone();
    deaf.sensing.link_dropout = 1.0;
    let mut world = World::new(params(deaf), 0, 1).unwrap();
    world.place(&vehicles, &obstacles, [40.0, 0.0]).unwrap();
    observe(&mut world);
    let hit = world.lidar_nearest(0).unwrap();
    assert!(
        (hit.distance - 0.5).abs() < 1e-5 && hit.bearing.abs() < 1e-6,
        "{hit:?}"
    );
}

#[test]
fn a_rehearsing_world_starts_a_share_of_its_episodes_at_the_lower_levels() {
    let p = params(SimConfig::default());
    let mut world = World::new(Arc::clone(&p), 3, 1).unwrap();
    world.set_rehearsal(0.4).unwrap();
    let episodes = 2000;
    let mut at = [0usize; 5];
    for seed in 0..episodes {
        world.reset(seed);
        let level = world.level();
        at[level] += 1;
        // The episode's obstacles are its own level's: as many as its density asks for.
        let expected = (p.config().density(level).unwrap()
            * p.config().scenario.obstacle_area(world.destination()[0]))
        .round() as usize;
        assert_eq!(
            world.obstacles().len(),
            expected,
            "seed {seed}, level {level}"
        );
        assert_eq!(world.episode_stats().level, level, "seed {seed}");
    }
    // 60 % at level 3, the other 40 % spread evenly over levels 0–2 (binomial bounds, ±4σ).
    let share = |n: usize| n as f64 / episodes as f64;
    assert!((share(at[3]) - 0.6).abs() < 0.045, "{at:?}");
    for level in 0..3 {
        assert!((share(at[level]) - 0.4 / 3.0).abs() < 0.031, "{at:?}");
    }
    assert_eq!(at[4], 0, "never above the curriculum's level");

    // Nothing lies below level 0, and a share outside [0, 1) is refused by name.
    let mut level_0 = World::new(Arc::clone(&p), 0, 1).unwrap();
    level_0.set_rehearsal(0.9).unwrap();
    for seed in 0..50 {
        level_0.reset(seed);
        assert_eq!(level_0.level(), 0);
    }
    let e = level_0.set_rehearsal(1.0).unwrap_err().to_string();
    assert!(e.contains("rehearsal") && e.contains("1.0"), "{e}");
}

#[test]
fn an_agent_inside_an_obstacle_reads_it_at_zero_toward_its_centre() {
    let p = params(paper_config());
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    let v = facing;
    // An obstacle of radius 0.5 whose centre lies 0.3 m to the right of agent 0, which faces +x,
    // and 0.7 m to the right of agent 1: agent 0's centre is inside it, agent 1's outside.
    let obstacle = Circle {
        centre: [0.0, -0.3],
        radius: 0.5,
    };
    let far = |x| v(x, 10.0, 0.0);
    world
        .place(
            &[v(0.0, 0.0, 0.0), v(5.0, 0.4, 0.0), far(-10.0), far(10.0)],
            &[
                obstacle,
                Circle {
                    centre: [5.0, -0.3],
                    radius: 0.5,
                },
            ],
            [40.0, 0.0],
        )
        .unwrap();
    observe(&mut world);
    let ray = |bearing: f32| (bearing / (2.0 * PI / p.lidar.rays() as f32)).round();
    // Inside: every ray returns 0, and the reading is the ray toward the centre, not ray 0.
    let inside = world.lidar_nearest(0).expect("inside an obstacle");
    assert_eq!(inside.distance, 0.0);
    assert_eq!(ray(inside.bearing), ray(-PI / 2.0), "{inside:?}");
    assert!(world.scan(0).iter().all(|&d| d == 0.0));
    // Outside, the shortest return points the same way: the reading does not jump at the surface.
    let outside = world.lidar_nearest(1).unwrap();
    assert!((outside.distance - 0.2).abs() < 1e-4, "{outside:?}");
    assert_eq!(ray(outside.bearing), ray(-PI / 2.0), "{outside:?}");
}

#[test]
fn rewards_follow_equations_three_to_five() {
    let config = paper_config();
    let (alpha, beta) = (config.reward.alpha, config.reward.beta);
    let p = params(config);
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    let v = at_rest;
    // Agents 0 and 1 overlap; the others stand apart. All drive forward (action 1) for one step.
    world
        .place(
            &[v(0.0, 0.0), v(0.1, 0.0), v(0.0, 3.0), v(3.0, 3.0)],
            &[],
            [40.0, 0.0],
        )
        .unwrap();
    let before: Vec<f32> = (0..4)
        .map(|i| (40.0 - world.centre(i)[0]).hypot(world.centre(i)[1]))
        .collect();
    world.step(&[1, 1, 1, 1], 0).unwrap();
    let e_over_g = world.normalized_formation_error() as f32;
    for (i, distance_before) in before.into_iter().enumerate() {
        let r = world.reward(i);
        let c = world.centre(i);
        let d = (40.0 - c[0]).hypot(c[1]);
        assert!((r.form + e_over_g).abs() < 1e-6);
        assert!(
            (r.navi - (distance_before - d)).abs() < 1e-5,
            "agent {i}: {} vs {}",
            r.navi,
            distance_before - d
        );
        let expected_collisions = if i < 2 { 1.0 } else { 0.0 };
        assert_eq!(r.avoid, -expected_collisions, "agent {i}");
        assert!((r.total - (r.form + alpha * r.navi + beta * r.avoid)).abs() < 1e-5);
    }
}

#[test]
fn the_clearance_pays_for_passing_close_and_the_collisions_count_contact() {
    // 0.2 m boxes standing still beside obstacles of radius 0.2 at gaps of 0.05 m (inside the
    // default 0.1 m clearance), 0.15 m (outside it) and −0.05 m (overlapping); one alone.
    let gaps = [0.05, 0.15, -0.05];
    let place = |world: &mut World| {
        let v = at_rest;
        let obstacles: Vec<Circle> = gaps
            .iter()
            .enumerate()
            .map(|(i, gap)| Circle {
                centre: [0.1 + 0.2 + gap, 3.0 * i as f32],
                radius: 0.2,
            })
            .collect();
        world
            .place(
                &[v(0.0, 0.0), v(0.0, 3.0), v(0.0, 6.0), v(0.0, -3.0)],
                &obstacles,
                [40.0, 0.0],
            )
            .unwrap();
        world.step(&[0; 4], 0).unwrap();
    };
    let config = SimConfig::default();
    assert_eq!(config.reward.clearance.agent_obstacle, 0.1);
    let mut world = World::new(params(config), 0, 1).unwrap();
    place(&mut world);
    let avoid: Vec<f32> = (0..4).map(|i| world.reward(i).avoid).collect();
    let collisions: Vec<u32> = (0..4).map(|i| world.collisions(i)).collect();
    let within: Vec<u32> = (0..4).map(|i| world.within_clearance(i)).collect();
    assert_eq!(avoid, [-1.0, 0.0, -1.0, 0.0]);
    assert_eq!(collisions, [0, 0, 1, 0]);
    assert_eq!(within, [1, 0, 1, 0]);

    // Without the clearance r_avoid pays for the collision alone, the paper's eq. 5.
    let mut config = SimConfig::default();
    config.reward.clearance = sim::config::Clearances::none();
    let mut world = World::new(params(config), 0, 1).unwrap();
    place(&mut world);
    let avoid: Vec<f32> = (0..4).map(|i| world.reward(i).avoid).collect();
    assert_eq!(avoid, [0.0, 0.0, -1.0, 0.0]);
}

#[test]
fn agents_learn_from_the_team_mean_unless_rewards_are_individual() {
    let v = at_rest;
    for shared in [true, false] {
        let mut config = paper_config();
        config.reward.shared = shared;
        let mut world = World::new(params(config), 0, 1).unwrap();
        // Agents 0 and 1 collide; agent 2 stops while the others drive: totals differ.
        world
            .place(
                &[v(0.0, 0.0), v(0.1, 0.0), v(0.0, 3.0), v(3.0, 3.0)],
                &[],
                [40.0, 0.0],
            )
            .unwrap();
        world.step(&[1, 1, 0, 1], 0).unwrap();
        let totals: Vec<f32> = (0..4).map(|i| world.reward(i).total).collect();
        let mean = totals.iter().sum::<f32>() / 4.0;
        let mut learned = [0f32; 4];
        world.learning_rewards(&mut learned);
        for (i, total) in totals.iter().enumerate() {
            let expected = if shared { mean } else { *total };
            assert!((learned[i] - expected).abs() < 1e-6, "agent {i}");
        }
        assert!(totals[0] != totals[2], "the agents' own rewards differ");
    }
}

#[test]
fn centroid_navigation_pays_everyone_the_centroids_progress_and_nothing_for_a_disconnection() {
    let v = at_rest;
    let mut config = paper_config();
    config.reward.navigation = sim::config::NavigationTarget::Centroid;
    config.disconnection.schedule = vec![ScheduledDisconnection { step: 2, agent: 3 }];
    let mut world = World::new(params(config), 0, 1).unwrap();
    world
        .place(
            &[v(0.0, 0.0), v(0.0, 2.0), v(-2.0, 0.0), v(3.0, 3.0)],
            &[],
            [40.0, 0.0],
        )
        .unwrap();
    let centroid_distance = |world: &World, team: &[usize]| {
        let k = team.len() as f32;
        let x = team.iter().map(|&i| world.centre(i)[0]).sum::<f32>() / k;
        let y = team.iter().map(|&i| world.centre(i)[1]).sum::<f32>() / k;
        (40.0 - x).hypot(y)
    };
    // Agent 2 stops while the others drive: one progress for all, the centroid's.
    let before = centroid_distance(&world, &[0, 1, 2, 3]);
    world.step(&[1, 1, 0, 1], 0).unwrap();
    let progress = before - centroid_distance(&world, &[0, 1, 2, 3]);
    assert!(progress > 0.05);
    for i in 0..4 {
        assert!(
            (world.reward(i).navi - progress).abs() < 1e-5,
            "agent {i}: {} vs {progress}",
            world.reward(i).navi
        );
    }
    // Everyone brakes to a stop; then agent 3, far ahead, leaves at step 2 and the centroid
    // jumps back: standing still, the others gain and lose nothing.
    world.step(&[0, 0, 0, 0], 0).unwrap();
    world.step(&[0, 0, 0, 0], 0).unwrap();
    assert_eq!(world.active_count(), 3);
    for i in 0..3 {
        assert!(
            world.reward(i).navi.abs() < 1e-6,
            "agent {i}: {}",
            world.reward(i).navi
        );
    }
}

/// Four agents abreast at rest, 3 m apart along y (no collisions; a line, not the square), their
/// centroid at the origin and the destination straight ahead at (40, 0).
fn abreast(config: SimConfig) -> World {
    let mut world = World::new(params(config), 0, 1).unwrap();
    world
        .place(
            &[
                at_rest(0.0, -4.5),
                at_rest(0.0, -1.5),
                at_rest(0.0, 1.5),
                at_rest(0.0, 4.5),
            ],
            &[],
            [40.0, 0.0],
        )
        .unwrap();
    world
}

/// [`abreast`] after one step driving at v_max = 1 m/s along +x toward the destination: about
/// 0.1 m of progress each.
fn abreast_after_one_step(config: SimConfig) -> World {
    let mut world = abreast(config);
    world.step(&[1, 1, 1, 1], 0).unwrap();
    world
}

#[test]
fn cruise_speed_pays_most_at_cruise_and_reports_the_progress_driven() {
    let drive_one_step = |cruise_fraction: f32| {
        let mut config = paper_config();
        config.reward.cruise_fraction = cruise_fraction;
        let world = abreast_after_one_step(config);
        (0..4).map(|i| world.reward(i)).collect::<Vec<_>>()
    };
    let without_cruise = drive_one_step(f32::INFINITY);
    let defaults = paper_config().reward;
    let (alpha, beta) = (defaults.alpha, defaults.beta);
    // Cruise at 0.4 of v_max, 0.04 m a step: the 0.06 m beyond it are taken back, so the step
    // pays 0.04 − 0.06. Cruise at v_max itself: all of the progress is paid.
    for (cruise, beyond_cruise) in [(0.4, true), (1.0, false)] {
        let with_cruise = drive_one_step(cruise);
        for (i, (c, u)) in with_cruise.iter().zip(&without_cruise).enumerate() {
            assert!(u.navi > 0.09, "agent {i} drives: {}", u.navi);
            assert_eq!(
                (c.navi, c.form, c.avoid),
                (u.navi, u.form, u.avoid),
                "agent {i}"
            );
            let paid = if beyond_cruise {
                0.04 - (u.navi - 0.04)
            } else {
                u.navi
            };
            let expected = u.form + alpha * paid + beta * u.avoid;
            assert!(
                (c.total - expected).abs() < 1e-6,
                "agent {i}, cruise {cruise} of v_max: total {} vs {expected}",
                c.total
            );
        }
    }
}

#[test]
fn the_root_formation_penalty_pays_the_root_of_the_error_and_reports_r_form() {
    // A line and not the square: E/G is well away from 0 and 1, where the root and the error
    // itself would agree.
    let one_step = |penalty: FormationPenalty| {
        let mut config = paper_config();
        config.reward.formation_penalty = penalty;
        let world = abreast_after_one_step(config);
        let error = world.normalized_formation_error() as f32;
        ((0..4).map(|i| world.reward(i)).collect::<Vec<_>>(), error)
    };
    let (paper, error) = one_step(FormationPenalty::NormalizedError);
    let (root, _) = one_step(FormationPenalty::RootNormalizedError);
    assert!(error > 0.05 && error < 0.95, "E/G {error}");
    let defaults = paper_config().reward;
    for (i, (r, p)) in root.iter().zip(&paper).enumerate() {
        assert_eq!(
            (r.form, r.navi, r.avoid),
            (p.form, p.navi, p.avoid),
            "agent {i}"
        );
        assert!(
            (p.form + error).abs() < 1e-6,
            "agent {i}: r_form {}",
            p.form
        );
        let expected = -error.sqrt() + defaults.alpha * r.navi + defaults.beta * r.avoid;
        assert!(
            (r.total - expected).abs() < 1e-5,
            "agent {i}: total {} vs {expected}",
            r.total
        );
    }
}

#[test]
fn own_slot_credit_pays_each_agent_for_its_distance_to_its_fitted_slot() {
    for penalty in [
        FormationPenalty::NormalizedError,
        FormationPenalty::RootNormalizedError,
    ] {
        let mut config = paper_config();
        config.reward.formation_penalty = penalty;
        config.reward.formation_credit = FormationCredit::OwnSlot;
        config.reward.shared = false;
        let world = abreast_after_one_step(config);
        let ideal = world.ideal().unwrap();
        let centres: Vec<[f64; 2]> = (0..4).map(|i| world.centre(i).map(f64::from)).collect();
        let fit = ideal.fit(&centres, world.params().error_options);
        let error = world.normalized_formation_error();
        let defaults = paper_config().reward;
        let mut own_errors = Vec::new();
        for (i, ([x, y], [sx, sy])) in centres.iter().zip(&fit.slots).enumerate() {
            let r = world.reward(i);
            let own = 4.0 * ((x - sx).powi(2) + (y - sy).powi(2)) / ideal.scale();
            let paid = match penalty {
                FormationPenalty::NormalizedError => -own,
                FormationPenalty::RootNormalizedError => -own.sqrt(),
            } as f32;
            let expected = paid + defaults.alpha * r.navi + defaults.beta * r.avoid;
            assert!(
                (r.total - expected).abs() < 1e-5,
                "{penalty:?}, agent {i}: total {} vs {expected}",
                r.total
            );
            assert!((r.form + error as f32).abs() < 1e-6, "r_form is the team's");
            own_errors.push(own);
        }
        // The parts average to the team's E/G, and in a line they differ from agent to agent.
        let mean = own_errors.iter().sum::<f64>() / 4.0;
        assert!((mean - error).abs() < 1e-9, "mean {mean} vs E/G {error}");
        let (least, most) = own_errors
            .iter()
            .fold((f64::INFINITY, 0f64), |(lo, hi), &e| (lo.min(e), hi.max(e)));
        assert!(most > least + 0.01, "{own_errors:?}");
    }
}

#[test]
fn own_move_credit_pays_each_agent_for_its_own_move_along_the_centroids_way() {
    let mut config = paper_config();
    config.reward.navigation = NavigationTarget::Centroid;
    config.reward.navigation_credit = NavigationCredit::OwnMove;
    config.reward.shared = false;
    // Abreast, the destination straight ahead of the centroid: the way is +x.
    let mut world = abreast(config);
    let before: Vec<[f32; 2]> = (0..4).map(|i| world.centre(i)).collect();
    // Agent 2 stays while the others drive.
    world.step(&[1, 1, 0, 1], 0).unwrap();
    let defaults = paper_config().reward;
    let mut moves = Vec::new();
    for (i, b) in before.iter().enumerate() {
        let r = world.reward(i);
        let moved = world.centre(i)[0] - b[0];
        let expected = r.form + defaults.alpha * moved + defaults.beta * r.avoid;
        assert!(
            (r.total - expected).abs() < 1e-5,
            "agent {i}: total {} vs {expected}",
            r.total
        );
        moves.push(moved);
    }
    assert!(moves[0] > 0.05 && moves[2].abs() < 1e-6, "{moves:?}");
    // The moves average to the centroid's progress, which r_navi still reports for everyone.
    let mean = moves.iter().sum::<f32>() / 4.0;
    for i in 0..4 {
        assert!(
            (world.reward(i).navi - mean).abs() < 1e-5,
            "agent {i}: r_navi {} vs the mean move {mean}",
            world.reward(i).navi
        );
    }
}

#[test]
fn packed_neighbours_fill_the_first_slots_whichever_agents_left() {
    // Five agents; agents 1 and 4 leave. By index, agent 0 sees agents 2 and 3 in slots 1 and 2
    // (slot 0, agent 1's, and slot 3, agent 4's, zero); packed, in slots 0 and 1, as a team
    // that started with three agents.
    let with_order = |order| SimConfig {
        agents: 5,
        disconnection: sim::config::DisconnectionConfig {
            schedule: vec![
                ScheduledDisconnection { step: 0, agent: 4 },
                ScheduledDisconnection { step: 0, agent: 1 },
            ],
            ..Default::default()
        },
        observation: ObservationConfig {
            neighbour_order: order,
            ..paper_config().observation
        },
        ..paper_config()
    };
    let rows = |order| {
        let p = params(with_order(order));
        let mut world = World::new(Arc::clone(&p), 0, 3).unwrap();
        world.step(&[0; 5], 0).unwrap();
        let b = observe(&mut world);
        let w = p.layout.width();
        let block = |k: usize| b.obs[p.layout.neighbour(k)].to_vec();
        (b.obs[..w].to_vec(), (0..4).map(block).collect::<Vec<_>>())
    };
    let (by_index, by_index_blocks) = rows(sim::config::NeighbourOrder::ByIndex);
    let (packed, packed_blocks) = rows(sim::config::NeighbourOrder::Packed);
    let zero = vec![0.0; 4];
    assert_eq!(by_index_blocks[0], zero);
    assert_eq!(by_index_blocks[3], zero);
    assert_eq!(
        packed_blocks[0], by_index_blocks[1],
        "agent 2 moves up to slot 0"
    );
    assert_eq!(packed_blocks[1], by_index_blocks[2], "agent 3 to slot 1");
    assert_eq!(packed_blocks[2], zero);
    assert_eq!(packed_blocks[3], zero);
    assert_eq!(packed_blocks[0][3], 1.0);
    let rest = ObsLayout::new(5, false).destination().start;
    assert_eq!(
        packed[rest..],
        by_index[rest..],
        "destination and lidar unchanged"
    );
}

#[test]
fn neighbours_by_range_come_nearest_first_whichever_agent_is_which() {
    // Agent 0 at the origin heading +x; the others at 3 m ahead, 1 m to the left, 2 m behind and
    // 1 m to the right: nearest first, the two at 1 m in index order.
    let config = SimConfig {
        agents: 5,
        observation: ObservationConfig {
            neighbour_order: sim::config::NeighbourOrder::ByRange,
            ..paper_config().observation
        },
        ..paper_config()
    };
    let p = params(config);
    let mut world = World::new(Arc::clone(&p), 0, 3).unwrap();
    let vehicles = [
        at_rest(0.0, 0.0),
        at_rest(3.0, 0.0),
        at_rest(0.0, 1.0),
        at_rest(-2.0, 0.0),
        at_rest(0.0, -1.0),
    ];
    world.place(&vehicles, &[], [30.0, 0.0]).unwrap();
    let b = observe(&mut world);
    let expected = [
        [1.0, 0.0, 1.0, 1.0],
        [1.0, 0.0, -1.0, 1.0],
        [2.0, -1.0, 0.0, 1.0],
        [3.0, 1.0, 0.0, 1.0],
    ];
    for (k, want) in expected.iter().enumerate() {
        let got = &b.obs[p.layout.neighbour(k)];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "slot {k}: {got:?}, expected {want:?}");
        }
    }
}

#[test]
fn scheduled_disconnection_masks_the_agent_and_switches_the_ideal_formation() {
    let config = SimConfig {
        agents: 5,
        disconnection: sim::config::DisconnectionConfig {
            schedule: vec![
                ScheduledDisconnection { step: 3, agent: 2 },
                ScheduledDisconnection { step: 6, agent: 0 },
            ],
            ..Default::default()
        },
        ..paper_config()
    };
    let p = params(config);
    let mut world = World::new(Arc::clone(&p), 0, 7).unwrap();
    let layout = p.layout;
    let mut b = observe(&mut world);
    for t in 0..8u32 {
        world.step(&[1; 5], 0).unwrap();
        b.observe(&mut world);
        // An agent scheduled at step s leaves after acting at step s − 1: observation s (the
        // one after s steps) no longer shows it.
        let expected_team = match t + 1 {
            0..=2 => 5,
            3..=5 => 4,
            _ => 3,
        };
        assert_eq!(world.active_count(), expected_team, "after step {}", t + 1);
        assert_eq!(world.ideal().unwrap().len(), expected_team);
        assert_eq!(world.ideal_changed(), t + 1 == 3 || t + 1 == 6);
    }
    assert_eq!(b.active, vec![0, 1, 0, 1, 1]);
    assert!(
        b.obs[2 * layout.width()..3 * layout.width()]
            .iter()
            .all(|&x| x == 0.0),
        "the slot is zeroed"
    );
    let seen_by_1 = &b.obs[layout.width()..2 * layout.width()];
    assert!(
        seen_by_1[layout.neighbour(ObsLayout::slot_of(1, 2))]
            .iter()
            .all(|&x| x == 0.0)
    );
    assert_eq!(
        seen_by_1[layout.neighbour(ObsLayout::slot_of(1, 3))][3],
        1.0
    );
    assert_eq!(world.reward(2).total, 0.0);
}

/// Everything a run of [`run_vec_env`] wrote.
#[derive(Debug, PartialEq)]
struct Run {
    obs: Vec<f32>,
    shared: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<u8>,
    stats: Vec<sim::EpisodeStats>,
}

/// 13 envs at level 2 under seeded pseudo-random actions; buffers start as NaN (7 for the u8
/// ones) so a slot that is never written shows.
fn run_vec_env(threads: usize, config: &SimConfig, steps: usize) -> Run {
    let p = params(config.clone());
    let mut env = VecEnv::new(p, 13, 2, 99, threads).unwrap();
    let (o, s, r, d) = env.buffer_lengths();
    let (mut obs, mut shared, mut rewards) =
        (vec![f32::NAN; o], vec![f32::NAN; s], vec![f32::NAN; r]);
    let (mut active, mut dones) = (vec![7u8; r], vec![7u8; d]);
    let first = StepBuffers {
        obs: &mut obs,
        shared_obs: &mut shared,
        rewards: &mut rewards,
        active: &mut active,
        dones: &mut dones,
    };
    env.observe(first).unwrap();
    let mut run = Run {
        obs: Vec::new(),
        shared: Vec::new(),
        rewards: Vec::new(),
        dones: Vec::new(),
        stats: Vec::new(),
    };
    let mut x = 12345u64;
    for _ in 0..steps {
        let actions: Vec<u32> = (0..r)
            .map(|_| {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((x >> 33) % 7) as u32
            })
            .collect();
        let out = StepBuffers {
            obs: &mut obs,
            shared_obs: &mut shared,
            rewards: &mut rewards,
            active: &mut active,
            dones: &mut dones,
        };
        env.step(&actions, out).unwrap();
        run.rewards.extend_from_slice(&rewards);
        run.dones.extend_from_slice(&dones);
        run.stats.extend(env.drain_finished());
    }
    run.obs = obs;
    run.shared = shared;
    run
}

#[test]
fn same_seed_gives_the_same_trajectory_whatever_the_thread_count() {
    let config = SimConfig {
        scenario: sim::config::ScenarioConfig {
            episode_length: 40,
            ..Default::default()
        },
        sensing: sim::config::SensingConfig {
            range_noise_std: 0.05,
            bearing_noise_std: 0.03,
            link_dropout: 0.1,
        },
        ..paper_config()
    };
    let one = run_vec_env(1, &config, 120);
    let two = run_vec_env(2, &config, 120);
    assert_eq!(one.obs, two.obs, "observations");
    assert_eq!(one.shared, two.shared, "shared observations");
    assert_eq!(one.rewards, two.rewards, "rewards");
    assert_eq!(one.dones, two.dones, "dones");
    assert_eq!(one.stats, two.stats, "episode statistics");
    assert_eq!(
        one.stats.len(),
        13 * 3,
        "every env finished three 40-step episodes"
    );
    assert!(one.dones.contains(&(Done::Truncated as u8)));
}

#[test]
fn every_slot_of_the_output_buffers_is_written() {
    // Two absent slots (N = 3 of N_max = 5) must be written too: zeros, not leftovers.
    let config = SimConfig {
        agents: 3,
        max_agents: Some(5),
        ..paper_config()
    };
    let Run {
        obs,
        shared,
        rewards,
        dones,
        ..
    } = run_vec_env(2, &config, 1);
    assert!(obs.iter().all(|x| x.is_finite()), "observations");
    assert!(shared.iter().all(|x| x.is_finite()), "shared observations");
    assert!(rewards.iter().all(|x| x.is_finite()), "rewards");
    assert!(dones.iter().all(|&d| d <= 2), "dones");
    let layout = ObsLayout::of(&config);
    for env in 0..13 {
        for slot in 3..5 {
            let row = (env * 5 + slot) * layout.width();
            assert!(obs[row..row + layout.width()].iter().all(|&x| x == 0.0));
        }
    }
}

#[test]
fn a_bad_action_is_an_error_naming_env_agent_and_value_and_nothing_moves() {
    let p = params(paper_config());
    let mut env = VecEnv::new(p, 3, 0, 5, 1).unwrap();
    let (o, s, r, d) = env.buffer_lengths();
    let (mut obs, mut shared, mut rewards, mut active, mut dones) = (
        vec![0.0; o],
        vec![0.0; s],
        vec![0.0; r],
        vec![0; r],
        vec![0; d],
    );
    let before: Vec<[f32; 2]> = env.worlds().iter().map(|w| w.centre(0)).collect();
    let mut actions = vec![1u32; r];
    actions[2 * 4 + 3] = 99;
    let out = StepBuffers {
        obs: &mut obs,
        shared_obs: &mut shared,
        rewards: &mut rewards,
        active: &mut active,
        dones: &mut dones,
    };
    let err = env.step(&actions, out).unwrap_err().to_string();
    assert!(
        err.contains("action 99") && err.contains("env 2") && err.contains("agent 3"),
        "{err}"
    );
    let after: Vec<[f32; 2]> = env.worlds().iter().map(|w| w.centre(0)).collect();
    assert_eq!(before, after);
}

#[test]
fn a_buffer_of_the_wrong_length_is_an_error_naming_it() {
    let p = params(paper_config());
    let mut env = VecEnv::new(p, 2, 0, 5, 1).unwrap();
    let (o, s, r, d) = env.buffer_lengths();
    let (mut obs, mut shared, mut rewards, mut active, mut dones) = (
        vec![0.0; o - 1],
        vec![0.0; s],
        vec![0.0; r],
        vec![0; r],
        vec![0; d],
    );
    let out = StepBuffers {
        obs: &mut obs,
        shared_obs: &mut shared,
        rewards: &mut rewards,
        active: &mut active,
        dones: &mut dones,
    };
    let err = env.step(&vec![0; r], out).unwrap_err().to_string();
    assert!(
        err.contains("`obs`") && err.contains(&format!("{o}")),
        "{err}"
    );
}

#[test]
fn obstacles_follow_the_curriculum_density_over_the_area_clear_of_spawn_and_goal() {
    let config = paper_config();
    let s = config.scenario.clone();
    let p = params(config.clone());
    for level in 0..5 {
        let world = World::new(Arc::clone(&p), level, 3).unwrap();
        let region = world.obstacle_region();
        // The allowed area by brute force: the band's points on a 5 cm grid that are neither
        // near the spawn square nor near the destination.
        let dest = world.destination();
        let step = 0.05f32;
        let (nx, ny) = (
            ((region[2] - region[0]) / step) as usize,
            ((region[3] - region[1]) / step) as usize,
        );
        let allowed = (0..nx)
            .flat_map(|i| (0..ny).map(move |j| (i, j)))
            .filter(|&(i, j)| {
                let (x, y) = (
                    region[0] + (i as f32 + 0.5) * step,
                    region[1] + (j as f32 + 0.5) * step,
                );
                x.abs().max(y.abs()) >= s.spawn_half_extent + s.obstacle_clearance
                    && (x - dest[0]).hypot(y - dest[1]) >= s.obstacle_clearance
            })
            .count() as f32
            * step
            * step;
        let area = s.obstacle_area(dest[0]);
        assert!(
            (area - allowed).abs() < 0.005 * allowed,
            "{area} vs {allowed} m²"
        );
        let expected = (config.curriculum.densities[level] * area).round() as usize;
        assert_eq!(world.obstacles().len(), expected, "level {level}");
        for c in world.obstacles() {
            assert!(
                c.centre[0].abs().max(c.centre[1].abs())
                    >= s.spawn_half_extent + s.obstacle_clearance
            );
            let dest = world.destination();
            assert!((c.centre[0] - dest[0]).hypot(c.centre[1] - dest[1]) >= s.obstacle_clearance);
            assert!((s.obstacle_radius[0]..=s.obstacle_radius[1]).contains(&c.radius));
        }
    }
}

/// The default world, in which a crashed vehicle freezes.
fn freezing_world() -> World {
    let mut config = paper_config();
    config.vehicle.on_collision = sim::config::CollisionResponse::Freeze;
    World::new(params(config), 0, 1).unwrap()
}

#[test]
fn freezing_stops_a_crashed_vehicle_for_the_rest_of_the_episode() {
    let mut world = freezing_world();
    let v = at_rest;
    world
        .place(
            &[v(0.0, 0.0), v(0.5, 0.0), v(0.0, 3.0), v(3.0, 3.0)],
            &[Circle {
                centre: [0.45, 0.0],
                radius: 0.2,
            }],
            [40.0, 0.0],
        )
        .unwrap();
    world.step(&[1; 4], 0).unwrap();
    assert!(world.is_frozen(1) && world.collisions(1) > 0);
    let stuck = world.centre(1);
    world.step(&[1; 4], 0).unwrap();
    assert_eq!(world.centre(1), stuck);
    assert!(!world.is_frozen(2));
    // Still touching the obstacle, the frozen car does not pay for its crash again.
    assert_eq!(world.collisions(1), 0);
    assert_eq!(world.reward(1).avoid, 0.0);
}

#[test]
fn a_vehicle_that_hits_a_frozen_one_pays_and_freezes() {
    let mut world = freezing_world();
    let v = at_rest;
    // Agent 0 stands (action 0) on an obstacle; agent 1 drives forward (action 1) into it.
    world
        .place(
            &[v(0.5, 0.0), v(0.0, 0.0), v(0.0, 3.0), v(3.0, 3.0)],
            &[Circle {
                centre: [0.75, 0.0],
                radius: 0.2,
            }],
            [40.0, 0.0],
        )
        .unwrap();
    world.step(&[0, 1, 0, 0], 0).unwrap();
    assert!(world.is_frozen(0) && world.collisions(0) == 1);
    assert!(!world.is_frozen(1));
    let mut steps = 1;
    while !world.is_frozen(1) && steps < 20 {
        world.step(&[0, 1, 0, 0], 0).unwrap();
        steps += 1;
        assert_eq!(
            world.collisions(0),
            0,
            "step {steps}: the frozen car paid again"
        );
    }
    assert!(world.is_frozen(1), "agent 1 never reached agent 0");
    assert_eq!(world.collisions(1), 1);
}

mod config_errors {
    use sim::SimConfig;

    fn error_of(toml: &str) -> String {
        SimConfig::from_toml_str(toml, "test.toml")
            .unwrap_err()
            .to_string()
    }

    /// `[reward]` with the paper's reward (`RewardConfig::paper`) where the TOML lines `changes`
    /// do not override it, then `rest`: relform's defaults reshape the terms, and a
    /// leader-follower configuration must name the paper's forms.
    fn reward_table(changes: &str, rest: &str) -> String {
        let mut reward = toml::Table::try_from(sim::config::RewardConfig::paper()).unwrap();
        reward.extend(toml::from_str::<toml::Table>(changes).unwrap());
        let table = toml::Table::from_iter([("reward".to_string(), reward.into())]);
        format!("{}{rest}", toml::to_string(&table).unwrap())
    }

    const FOLLOWER: &str = "[scenario]\ntask = \"leader_follower\"\n";

    #[test]
    fn values_that_would_exhaust_memory_or_time_are_refused_by_name() {
        for (toml, field) in [
            (
                "[curriculum]\ndensities = [0.0, 1000000.0]\n",
                "curriculum.densities[1]",
            ),
            ("[lidar]\nrays = 100000000\n", "lidar.rays"),
            (
                "[scenario]\nepisode_length = 4294967295\n",
                "scenario.episode_length",
            ),
            ("agents = 4\nmax_agents = 1000\n", "max_agents"),
            ("[vehicle]\nsubsteps = 1000000\n", "vehicle.substeps"),
        ] {
            let e = error_of(toml);
            assert!(e.contains(field) && e.contains("at most"), "{toml}: {e}");
        }
    }

    #[test]
    fn a_clearance_that_leaves_no_room_for_obstacles_is_refused() {
        let e = error_of("[scenario]\nobstacle_band_width = 4.0\nobstacle_clearance = 45.0\n");
        assert!(
            e.contains("scenario.obstacle_clearance") && e.contains("45") && e.contains("no area"),
            "{e}"
        );
    }

    #[test]
    fn an_unknown_key_is_named() {
        let e = error_of("[lidar]\nrays = 60\nbeams = 12\n");
        assert!(e.contains("beams"), "{e}");
    }

    #[test]
    fn a_negative_clearance_is_named_with_its_value() {
        let e = error_of("[reward.clearance]\nagent_obstacle = -0.1\n");
        assert!(
            e.contains("reward.clearance.agent_obstacle") && e.contains("-0.1"),
            "{e}"
        );
    }

    #[test]
    fn a_negative_teammate_mask_is_named_with_its_value() {
        let e = error_of("[lidar]\nmask_teammates = -0.05\n");
        assert!(
            e.contains("lidar.mask_teammates") && e.contains("-0.05"),
            "{e}"
        );
    }

    #[test]
    fn a_negative_radius_is_named_with_its_value() {
        let e = error_of("[scenario]\nobstacle_radius = [-0.1, 0.5]\n");
        assert!(
            e.contains("scenario.obstacle_radius") && e.contains("-0.1"),
            "{e}"
        );
    }

    #[test]
    fn a_formation_with_fewer_points_than_agents_is_refused() {
        let e = error_of(
            "agents = 4\n[formation]\nshape = \"points\"\npoints = [[0, 0], [1, 0], [0, 1]]\n",
        );
        assert!(
            e.contains("formation.points") && e.contains("3 points") && e.contains("agents = 4"),
            "{e}"
        );
    }

    #[test]
    fn an_action_row_outside_the_limits_is_refused() {
        let e = error_of("[vehicle]\nactions = [[0, 0], [1.5, 0]]\n");
        assert!(
            e.contains("vehicle.actions[1][0]") && e.contains("1.5"),
            "{e}"
        );
    }

    #[test]
    fn the_disconnection_floor_binds_only_random_disconnections() {
        // Two agents keep the default floor of 3 until agents leave at random.
        assert!(SimConfig::from_toml_str("agents = 2\n", "two").is_ok());
        let e = error_of("agents = 2\n[disconnection]\nrandom_rate = 0.01\n");
        assert!(
            e.contains("disconnection.min_agents") && e.contains("1..=2"),
            "{e}"
        );
    }

    #[test]
    fn a_cruise_fraction_outside_zero_to_one_is_named_with_its_value() {
        for (value, shown) in [("-0.6", "-0.6"), ("nan", "NaN"), ("1.5", "1.5")] {
            let e = error_of(&format!("[reward]\ncruise_fraction = {value}\n"));
            assert!(
                e.contains("reward.cruise_fraction") && e.contains(shown),
                "{value}: {e}"
            );
        }
        assert!(
            error_of("[reward]\ncruise_fraction = 1.5\n").contains("or inf"),
            "says how to pay alike at any speed"
        );
    }

    #[test]
    fn a_cruise_fraction_in_the_leader_follower_task_is_refused() {
        let e = error_of(&reward_table("cruise_fraction = 0.6\n", FOLLOWER));
        assert!(
            e.contains("reward.cruise_fraction") && e.contains("leader_follower"),
            "{e}"
        );
        assert!(
            e.contains("cruise_fraction = inf"),
            "says how to pay alike at any speed: {e}"
        );
    }

    #[test]
    fn a_team_destination_in_the_leader_follower_task_is_refused() {
        let e = error_of(&reward_table(
            "",
            &format!("{FOLLOWER}[observation]\nteam_destination = true\n"),
        ));
        assert!(
            e.contains("observation.team_destination") && e.contains("leader_follower"),
            "{e}"
        );
    }

    #[test]
    fn a_teammate_mask_in_the_leader_follower_task_is_refused() {
        let e = error_of(&reward_table(
            "",
            &format!("{FOLLOWER}[lidar]\nmask_teammates = 0.05\n"),
        ));
        assert!(
            e.contains("lidar.mask_teammates") && e.contains("leader-follower"),
            "{e}"
        );
    }

    #[test]
    fn a_root_formation_penalty_in_the_leader_follower_task_is_refused() {
        let e = error_of(&reward_table(
            "formation_penalty = \"root_normalized_error\"\n",
            FOLLOWER,
        ));
        assert!(
            e.contains("reward.formation_penalty") && e.contains("leader_follower"),
            "{e}"
        );
    }

    #[test]
    fn own_slot_credit_with_shared_rewards_or_in_the_leader_follower_task_is_refused() {
        let shared = error_of(&reward_table("formation_credit = \"own_slot\"\n", ""));
        assert!(
            shared.contains("reward.formation_credit") && shared.contains("reward.shared = false"),
            "{shared}"
        );
        let follower = error_of(&reward_table(
            "formation_credit = \"own_slot\"\nshared = false\n",
            FOLLOWER,
        ));
        assert!(
            follower.contains("reward.formation_credit") && follower.contains("leader_follower"),
            "{follower}"
        );
    }

    #[test]
    fn own_move_credit_needs_centroid_navigation_and_individual_rewards() {
        let agent = error_of(&reward_table(
            "navigation_credit = \"own_move\"\nshared = false\n",
            "",
        ));
        assert!(
            agent.contains("reward.navigation_credit") && agent.contains("centroid"),
            "{agent}"
        );
        let shared = error_of(&reward_table(
            "navigation_credit = \"own_move\"\nnavigation = \"centroid\"\n",
            "",
        ));
        assert!(
            shared.contains("reward.navigation_credit") && shared.contains("reward.shared = false"),
            "{shared}"
        );
    }

    #[test]
    fn a_level_beyond_the_curriculum_is_refused() {
        let e = error_of("[scenario]\nlevel = 7\n");
        assert!(e.contains("scenario.level") && e.contains('7'), "{e}");
    }

    #[test]
    fn every_shipped_preset_is_valid() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|x| x == "toml") {
                SimConfig::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                seen += 1;
            }
        }
        assert!(seen >= 3, "configs/ holds the presets");
    }
}

/// The leader-follower task against a hand computation: a perfect square at rest, whose fitted
/// slots are the agents themselves, and a leader that leaves the centroid along +x.
#[test]
fn a_follower_tracks_its_fitted_slot_carried_by_the_leader() {
    let mut config = paper_config();
    config.scenario.task = sim::config::Task::LeaderFollower;
    config.scenario.episode_length = 10_000;
    let (alpha, speed, dt) = (
        config.reward.alpha,
        config.scenario.leader_speed,
        config.vehicle.dt,
    );
    let p = params(config);
    let mut world = World::new(Arc::clone(&p), 0, 1).unwrap();
    let v = facing;
    let square = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]];
    let headings = [0.0, PI / 2.0, PI, -PI / 2.0];
    let vehicles: Vec<_> = square
        .iter()
        .zip(headings)
        .map(|(c, h)| v(c[0], c[1], h))
        .collect();
    world.place(&vehicles, &[], [12.0, 2.0]).unwrap();
    assert_eq!(world.leader(), Some([2.0, 2.0]), "the spawn centroid");
    for (i, c) in square.iter().enumerate() {
        let t = world.follow_target(i).unwrap();
        assert!(
            (t[0] - c[0]).abs() < 1e-5 && (t[1] - c[1]).abs() < 1e-5,
            "slot {i}: {t:?}"
        );
    }

    // Everyone stands still; the leader moves s = speed·dt along +x and so do the targets.
    world.step(&[0; 4], 0).unwrap();
    let s = speed * dt;
    let scale = p.ideal(4).unwrap().scale() as f32;
    let b = observe(&mut world);
    let layout = p.layout;
    for (i, c) in square.iter().enumerate() {
        let r = world.reward(i);
        let expected = -s * s / scale + alpha * (0.0 - s);
        assert!(
            (r.total - expected).abs() < 1e-5,
            "agent {i}: {} vs {expected}",
            r.total
        );
        assert!(
            r.form.abs() < 1e-6,
            "E/G of the perfect square is still reported"
        );
        let row = &b.obs[i * layout.width()..(i + 1) * layout.width()];
        // The target, s ahead along +x, in the agent's own frame.
        let (sin_h, cos_h) = headings[i].sin_cos();
        let target = &row[layout.destination()];
        assert!((target[0] - s).abs() < 1e-5, "agent {i}: {target:?}");
        assert!((target[1] - cos_h).abs() < 1e-4 && (target[2] + sin_h).abs() < 1e-4);
        // The leader in slot 0, the other slots empty.
        let leader = [2.0 + s, 2.0];
        let (dx, dy) = (leader[0] - c[0], leader[1] - c[1]);
        let d = dx.hypot(dy);
        let n0 = &row[layout.neighbour(0)];
        assert!(
            (n0[0] - d).abs() < 1e-5 && n0[3] == 1.0,
            "agent {i}: {n0:?}"
        );
        assert!((n0[1] - (dx * cos_h + dy * sin_h) / d).abs() < 1e-5);
        for k in 1..3 {
            assert_eq!(&row[layout.neighbour(k)], &[0.0; 4], "agent {i}, slot {k}");
        }
    }

    // The leader stops at the destination.
    for _ in 0..200 {
        world.step(&[0; 4], 0).unwrap();
    }
    let l = world.leader().unwrap();
    assert!(
        (l[0] - 12.0).abs() < 1e-4 && (l[1] - 2.0).abs() < 1e-4,
        "{l:?}"
    );
}
