//! The decentralized runtime of ONE vehicle (paper §IV-D): a trained policy deciding alone from
//! that vehicle's relative observations, as on the paper's Ackermann cars (1 Hz decisions, the
//! 100 Hz control loop below it is the car's).
//!
//! It reads one JSON message per line (or per UDP datagram) and answers each with one command
//! line. The format is docs/DEPLOY.md's; in short, a message is
//!
//! ```json
//! {"time": 3.0, "neighbours": [{"range": 0.81, "bearing": 1.05}, null],
//!  "destination": {"range": 4.6, "bearing": -0.12}, "lidar": {"range": 0.52, "bearing": 0.4}}
//! ```
//!
//! with one `neighbours` entry per other slot of the policy (N_max − 1, in the other agents'
//! index order; `null` for a neighbour not heard, which is a masked slot, not an error — for a
//! policy trained with `observation.neighbour_order = "by_range"` (the default) or `"packed"`
//! the runtime moves the ones heard up, nearest first or in index order), the
//! destination, and the lidar's shortest return (`null` when nothing is within range) or the
//! whole `scan` (one range per ray, evenly over 2π from the heading, counter-clockwise). Ranges
//! are in m, bearings in rad in the vehicle's frame, positive to the left. `"reset": true`
//! starts an episode (zero recurrent state); the first message does too. The observation row is
//! built exactly as the simulator builds it (`sim::ObsLayout`, `sim::World::observe`).
//!
//! A decision is taken on the first message and then on the first message whose `time` is at
//! least one decision period after the last decision (every message, when messages carry no
//! time); in between, the last command is repeated with `"decided": false`. A message that
//! cannot be read (bad JSON, a missing or unknown field, the wrong number of neighbours, a
//! non-finite value) is answered with the stop command and the error, and the same error goes to
//! stderr naming the field; the runtime keeps reading.

use serde::{Deserialize, Serialize};
use std::io::{BufRead, Read, Write};
use std::net::UdpSocket;

use sim::config::NeighbourOrder;
use sim::kinematics::ActionTable;
use sim::lidar::Lidar;
use sim::{ObsLayout, SimConfig, World};

use crate::policy::ActorCritic;
use crate::policy_controller::{Acting, RecurrentPolicy};

/// A range and bearing, m and rad; in a message always an object `{"range": …, "bearing": …}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, from = "RangeBearingObject")]
pub struct RangeBearing {
    pub range: f32,
    pub bearing: f32,
}

/// How a message writes a [`RangeBearing`]. serde's derived struct reader also takes an array
/// `[range, bearing]`, which a message must not mean (an array is the `neighbours` list): this
/// reads maps only.
struct RangeBearingObject(RangeBearing);

impl<'de> Deserialize<'de> for RangeBearingObject {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Fields {
            range: f32,
            bearing: f32,
        }
        struct MapOnly;
        impl<'de> serde::de::Visitor<'de> for MapOnly {
            type Value = Fields;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str(r#"an object {"range": …, "bearing": …}"#)
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<Fields, A::Error> {
                Fields::deserialize(serde::de::value::MapAccessDeserializer::new(map))
            }
        }
        let Fields { range, bearing } = deserializer.deserialize_map(MapOnly)?;
        Ok(RangeBearingObject(RangeBearing { range, bearing }))
    }
}

impl From<RangeBearingObject> for RangeBearing {
    fn from(object: RangeBearingObject) -> Self {
        object.0
    }
}

/// One observation message (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Message {
    /// Seconds on the vehicle's clock; decisions are one period apart.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time: Option<f64>,
    /// This message starts an episode.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reset: bool,
    pub neighbours: Vec<Option<RangeBearing>>,
    pub destination: RangeBearing,
    /// The shortest lidar return; absent or `null`: nothing within range (or see `scan`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar: Option<RangeBearing>,
    /// The whole scan instead of `lidar`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<Vec<f32>>,
}

impl Message {
    /// The message a car would send for agent `i` of `world`: its observation row `obs` (as
    /// `World::observe` wrote it) read back into ranges and bearings, with the lidar's shortest
    /// return as the world found it. The hardware-in-the-loop stand-in sends these.
    pub fn observed(world: &World, obs: &[f32], i: usize) -> Message {
        let layout = world.params().layout;
        let row = &obs[i * layout.width()..(i + 1) * layout.width()];
        let read = |block: &[f32]| RangeBearing {
            range: block[0],
            bearing: block[2].atan2(block[1]),
        };
        Message {
            time: Some(world.t() as f64 * world.params().kinematics.dt as f64),
            reset: world.t() == 0,
            neighbours: (0..layout.slots() - 1)
                .map(|k| {
                    let block = &row[layout.neighbour(k)];
                    (block[3] == 1.0).then(|| read(block))
                })
                .collect(),
            destination: read(&row[layout.destination()]),
            lidar: world.lidar_nearest(i).map(|hit| RangeBearing {
                range: hit.distance,
                bearing: hit.bearing,
            }),
            scan: None,
        }
    }
}

/// One command: the action index and the (speed, steering) it means, m/s and rad (rad/s for a
/// unicycle).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Command {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time: Option<f64>,
    pub action: u32,
    pub v: f32,
    pub steer: f32,
    /// Whether this message brought a new decision (false: the last command, held).
    pub decided: bool,
    /// Why the vehicle was told to stop.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// A vehicle runtime that cannot start.
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    #[error("--agent {agent}: the policy has slots 0..{slots}")]
    Agent { agent: usize, slots: usize },
    #[error(
        "the action table (vehicle.actions) has no stop row [0, 0], which the runtime sends on bad input"
    )]
    NoStop,
    #[error("the decision period must be a finite number of seconds > 0, got {0}")]
    Period(f64),
    #[error(transparent)]
    Network(#[from] candle_core::Error),
}

/// One vehicle's policy, recurrent state and last command.
pub struct VehicleRuntime {
    policy: RecurrentPolicy,
    agent: usize,
    layout: ObsLayout,
    lidar: Lidar,
    actions: ActionTable,
    stop: u32,
    period_s: f64,
    last_decision: Option<f64>,
    held: Option<Command>,
    obs: Vec<f32>,
    neighbour_order: NeighbourOrder,
}

impl VehicleRuntime {
    /// The runtime of slot `agent` for `net`, trained in scenario `config`; `period_s` defaults
    /// to the scenario's decision period; `acting` as `relform eval --act` (sampling with the
    /// seed `relform eval --seed` gives draws the same as that slot's there).
    pub fn new(
        net: ActorCritic,
        config: &SimConfig,
        agent: usize,
        period_s: Option<f64>,
        acting: Acting,
    ) -> Result<Self, DriveError> {
        let layout = ObsLayout::of(config);
        if agent >= layout.slots() {
            return Err(DriveError::Agent {
                agent,
                slots: layout.slots(),
            });
        }
        let stop = config
            .vehicle
            .actions
            .iter()
            .position(|row| *row == [0.0, 0.0])
            .ok_or(DriveError::NoStop)? as u32;
        let period_s = period_s.unwrap_or(config.vehicle.dt as f64);
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(DriveError::Period(period_s));
        }
        Ok(VehicleRuntime {
            policy: RecurrentPolicy::new(net, acting, &config.vehicle.actions)?,
            agent,
            lidar: Lidar::of(config),
            actions: ActionTable::new(&config.vehicle),
            obs: vec![0.0; layout.slots() * layout.width()],
            layout,
            stop,
            period_s,
            last_decision: None,
            held: None,
            neighbour_order: config.observation.neighbour_order,
        })
    }

    /// The answer to one message line; `Err` carries the stop command and the error.
    pub fn handle_line(&mut self, line: &str) -> Result<Command, Command> {
        let mut json = serde_json::Deserializer::from_str(line);
        let parsed = serde_path_to_error::deserialize(&mut json)
            .map_err(|e| {
                let path = e.path().to_string();
                if path == "." {
                    e.into_inner().to_string()
                } else {
                    format!("field `{path}`: {}", e.into_inner())
                }
            })
            // One message is one object: anything after it is an error, not ignored.
            .and_then(|m: Message| json.end().map(|()| m).map_err(|e| e.to_string()));
        let result = parsed.and_then(|m: Message| self.handle(&m));
        result.map_err(|error| self.stop_command(error))
    }

    /// The answer to one message, or what is wrong with it.
    pub fn handle(&mut self, message: &Message) -> Result<Command, String> {
        // Every message is checked, also those answered with the held command.
        self.observe(message)?;
        if message.reset {
            self.policy.begin_episode();
            self.last_decision = None;
            self.held = None;
        }
        if let (Some(last), Some(now)) = (self.last_decision, message.time)
            && now < last - 1e-9
        {
            // The vehicle's clock went back: a held command would be held for as long as it
            // takes the clock to catch up. Stop; the next message decides afresh.
            self.last_decision = None;
            self.held = None;
            return Err(format!(
                "field `time`: {now} s is before the last decision's {last} s (the clock went back); the vehicle stops and the next message decides afresh"
            ));
        }
        if let (Some(held), Some(last), Some(now)) = (&self.held, self.last_decision, message.time)
            && now < last + self.period_s - 1e-9
        {
            return Ok(Command {
                time: message.time,
                decided: false,
                ..held.clone()
            });
        }
        let action = self
            .policy
            .decide(&self.obs)
            .map_err(|e| format!("the policy failed: {e}"))?[self.agent];
        let [v, steer] = self
            .actions
            .command(action, 0, self.agent)
            .map_err(|e| e.to_string())?;
        let command = Command {
            time: message.time,
            action,
            v,
            steer,
            decided: true,
            error: None,
        };
        self.last_decision = message.time;
        self.held = Some(command.clone());
        Ok(command)
    }

    /// The stop command, reporting `error`; the next message decides afresh.
    fn stop_command(&mut self, error: String) -> Command {
        self.held = None;
        Command {
            time: None,
            action: self.stop,
            v: 0.0,
            steer: 0.0,
            decided: false,
            error: Some(error),
        }
    }

    /// Writes the message into this vehicle's observation row, as `sim::World::observe` does.
    fn observe(&mut self, m: &Message) -> Result<(), String> {
        let (layout, w) = (self.layout, self.layout.width());
        let expected = layout.slots() - 1;
        if m.neighbours.len() != expected {
            return Err(format!(
                "field `neighbours`: {} entries, the policy has {expected} neighbour slots (N_max − 1)",
                m.neighbours.len()
            ));
        }
        let checked = |field: String, rb: &RangeBearing| -> Result<[f32; 3], String> {
            if !(rb.range.is_finite() && rb.range >= 0.0) {
                return Err(format!(
                    "field `{field}.range`: {} is not a range ≥ 0",
                    rb.range
                ));
            }
            if !rb.bearing.is_finite() {
                return Err(format!(
                    "field `{field}.bearing`: {} is not finite",
                    rb.bearing
                ));
            }
            let (s, c) = rb.bearing.sin_cos();
            Ok([rb.range, c, s])
        };
        let neighbours = m
            .neighbours
            .iter()
            .enumerate()
            .map(|(k, n)| {
                n.map(|rb| checked(format!("neighbours[{k}]"), &rb))
                    .transpose()
            })
            .collect::<Result<Vec<_>, _>>()?;
        let lidar_block = match (&m.lidar, &m.scan) {
            (Some(_), Some(_)) => {
                return Err("fields `lidar` and `scan`: give one of them".into());
            }
            (Some(rb), None) => checked("lidar".into(), rb)?,
            (None, Some(scan)) => self.nearest_of(scan, &neighbours)?,
            (None, None) => [self.lidar.range(), 0.0, 0.0],
        };
        let destination = checked("destination".into(), &m.destination)?;
        let row = &mut self.obs[self.agent * w..(self.agent + 1) * w];
        for (k, neighbour) in neighbours.iter().enumerate() {
            let block = &mut row[layout.neighbour(k)];
            match neighbour {
                Some([range, c, s]) => block.copy_from_slice(&[*range, *c, *s, 1.0]),
                None => block.fill(0.0),
            }
        }
        // The policy's order of the neighbours, as the simulator lays them out.
        layout.arrange_neighbours(row, self.neighbour_order);
        row[layout.destination()].copy_from_slice(&destination);
        layout.write_team_destination(row);
        row[layout.lidar()].copy_from_slice(&lidar_block);
        Ok(())
    }

    /// The lidar block of a whole scan: its shortest return within range (the lowest ray on
    /// ties), passing over the returns on the `neighbours` (range, cos, sin) when the policy's
    /// lidar masks teammates — as the simulator takes it ([`Lidar::nearest_in`]) — or nothing.
    fn nearest_of(
        &self,
        scan: &[f32],
        neighbours: &[Option<[f32; 3]>],
    ) -> Result<[f32; 3], String> {
        if scan.len() != self.lidar.rays() {
            return Err(format!(
                "field `scan`: {} ranges, the policy's lidar has {} rays",
                scan.len(),
                self.lidar.rays()
            ));
        }
        if let Some((ray, d)) = scan
            .iter()
            .enumerate()
            .find(|(_, d)| !(d.is_finite() && **d >= 0.0))
        {
            return Err(format!("field `scan[{ray}]`: {d} is not a range ≥ 0"));
        }
        let teammates: Vec<[f32; 2]> = neighbours
            .iter()
            .flatten()
            .map(|[range, c, s]| [range * c, range * s])
            .collect();
        Ok(match self.lidar.nearest_in(scan, &teammates) {
            Some(hit) => {
                let (s, c) = hit.bearing.sin_cos();
                [hit.distance, c, s]
            }
            None => [self.lidar.range(), 0.0, 0.0],
        })
    }
}

/// Answers every line of `input` on `output` (one command line each), errors also on `errors`,
/// until `input` ends.
pub fn run_lines(
    runtime: &mut VehicleRuntime,
    mut input: impl BufRead,
    mut output: impl Write,
    mut errors: impl Write,
) -> std::io::Result<()> {
    let mut line = Vec::with_capacity(4096);
    loop {
        line.clear();
        // At most MAX_MESSAGE_BYTES + 1 bytes of a line are kept: a line without an end does
        // not grow the runtime's memory, and the rest of it is read past.
        let read = input
            .by_ref()
            .take(MAX_MESSAGE_BYTES as u64 + 1)
            .read_until(b'\n', &mut line)?;
        if read == 0 {
            return Ok(());
        }
        let too_long = line.len() > MAX_MESSAGE_BYTES && !line.ends_with(b"\n");
        if too_long {
            skip_line(&mut input)?;
        }
        let text = std::str::from_utf8(&line);
        if !too_long && text.is_ok_and(|t| t.trim().is_empty()) {
            continue;
        }
        let answer =
            match text {
                _ if too_long => Err(runtime
                    .stop_command(format!("the line is longer than {MAX_MESSAGE_BYTES} bytes"))),
                Ok(text) => runtime.handle_line(text.trim()),
                Err(e) => Err(runtime.stop_command(format!("the line is not UTF-8: {e}"))),
            };
        let command = answer.unwrap_or_else(|stop| {
            let why = stop.error.as_deref().unwrap_or_default();
            // A vehicle whose stderr is gone still gets its stop command.
            let _ = writeln!(errors, "error: {why}");
            stop
        });
        writeln!(output, "{}", serde_json::to_string(&command)?)?;
        output.flush()?;
    }
}

/// The longest message line or datagram the runtime reads, bytes: a message for 50 neighbours
/// and a 360-ray scan is a few kilobytes.
pub const MAX_MESSAGE_BYTES: usize = 65_536;

/// Reads past the rest of the current line.
fn skip_line(input: &mut impl BufRead) -> std::io::Result<()> {
    loop {
        let buffer = input.fill_buf()?;
        if buffer.is_empty() {
            return Ok(());
        }
        match buffer.iter().position(|&b| b == b'\n') {
            Some(end) => {
                input.consume(end + 1);
                return Ok(());
            }
            None => {
                let n = buffer.len();
                input.consume(n);
            }
        }
    }
}

/// Answers every datagram arriving on `socket` with one command datagram to its sender, errors
/// also on `errors`, forever.
pub fn run_udp(
    runtime: &mut VehicleRuntime,
    socket: &UdpSocket,
    mut errors: impl Write,
) -> std::io::Result<()> {
    let mut buffer = vec![0u8; MAX_MESSAGE_BYTES];
    loop {
        let (n, from) = socket.recv_from(&mut buffer)?;
        let command = match std::str::from_utf8(&buffer[..n]) {
            Ok(text) => runtime.handle_line(text.trim()),
            Err(e) => Err(runtime.stop_command(format!("the datagram is not UTF-8: {e}"))),
        }
        .unwrap_or_else(|stop| {
            let _ = writeln!(
                errors,
                "error: {}",
                stop.error.as_deref().unwrap_or_default()
            );
            stop
        });
        socket.send_to(serde_json::to_string(&command)?.as_bytes(), from)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::controller::ObservationBuffers;
    use std::sync::Arc;

    /// A message for the default 4-agent scenario at `time` seconds.
    fn message(time: f64, neighbours: &str) -> String {
        format!(
            r#"{{"time": {time}, "neighbours": {neighbours}, "destination": {{"range": 40.0, "bearing": 0.1}}}}"#
        )
    }

    /// What `run_lines` answers to `input`: (commands on stdout, lines on stderr).
    fn answers(input: &[u8]) -> (Vec<Command>, Vec<String>) {
        let config = SimConfig::default();
        let params = sim::WorldParams::new(config.clone()).unwrap();
        let net = ActorCritic::for_scenario(&params, false, 0).unwrap();
        let mut runtime = VehicleRuntime::new(net, &config, 1, None, Acting::Sample(1)).unwrap();
        let (mut out, mut err) = (Vec::new(), Vec::new());
        run_lines(&mut runtime, input, &mut out, &mut err).unwrap();
        let commands = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let errors = String::from_utf8(err)
            .unwrap()
            .lines()
            .map(String::from)
            .collect();
        (commands, errors)
    }

    #[test]
    fn bad_bytes_an_endless_line_and_trailing_junk_stop_the_car_and_reading_goes_on() {
        let good = message(0.0, "[null, null, null]");
        let mut input = Vec::new();
        input.extend_from_slice(b"\xff\xfe\xfd\n");
        input.extend(std::iter::repeat_n(b'x', 3 * MAX_MESSAGE_BYTES));
        input.push(b'\n');
        input.extend_from_slice(format!("{good} trailing\n").as_bytes());
        input.extend_from_slice(message(0.0, r#"[[4.0, 1.0], null, null]"#).as_bytes());
        input.push(b'\n');
        input.extend_from_slice(good.as_bytes());
        input.push(b'\n');
        let (commands, errors) = answers(&input);
        assert_eq!(commands.len(), 5, "one answer a line: {errors:?}");
        assert!(
            commands[..4]
                .iter()
                .all(|c| c.error.is_some() && c.v == 0.0)
        );
        assert!(commands[4].error.is_none() && commands[4].decided);
        assert!(errors[0].contains("not UTF-8"), "{errors:?}");
        assert!(errors[1].contains("longer than 65536 bytes"), "{errors:?}");
        assert!(errors[2].contains("trailing"), "{errors:?}");
        assert!(errors[3].contains("neighbours[0]"), "{errors:?}");
    }

    #[test]
    fn a_clock_that_goes_back_stops_the_car_instead_of_holding_an_old_command() {
        let lines = [
            message(100.0, "[null, null, null]"),
            message(5.0, "[null, null, null]"),
            message(5.5, "[null, null, null]"),
        ]
        .join("\n");
        let (commands, errors) = answers(lines.as_bytes());
        assert!(commands[0].decided);
        assert!(commands[1].error.is_some(), "{commands:?}");
        assert!(errors[0].contains("clock went back"), "{errors:?}");
        assert!(
            commands[2].decided,
            "the next message decides afresh: {commands:?}"
        );
    }

    /// The runtime rebuilds the simulator's observation row from a message, with the lidar as
    /// its shortest return or as the whole scan, for every agent over steps of an episode among
    /// obstacles, with and without the team's destination block.
    #[test]
    fn a_message_becomes_the_simulators_observation_row() {
        for team_destination in [false, true] {
            let mut config = SimConfig::default();
            config.observation.team_destination = team_destination;
            let passed_over = message_rows_match_the_simulators(&config);
            assert_eq!(
                passed_over, 0,
                "an unmasked lidar reads its shortest return"
            );
        }
    }

    /// With a lidar that masks teammates, the runtime masks a whole scan with the neighbours
    /// the message gives, as the simulator masks its own with the neighbours it heard: in a
    /// tight team, where the nearest return is often a teammate, with obstacles from 0.5 m past
    /// the spawn square, noisy ranges and lost links.
    #[test]
    fn a_scan_is_masked_with_the_messages_neighbours_as_the_simulator_masks_it() {
        let mut config = SimConfig::default();
        config.formation.side = 1.0;
        config.scenario.obstacle_clearance = 0.5;
        config.lidar.mask_teammates = Some(0.05);
        // Noisy neighbours, some not heard: the runtime masks with what the message gives.
        config.sensing.range_noise_std = 0.05;
        config.sensing.link_dropout = 0.3;
        let masked_returns = message_rows_match_the_simulators(&config);
        assert!(
            masked_returns > 0,
            "no teammate was ever the nearest return"
        );
    }

    /// Checks every agent's message rows against the simulator's over an episode; returns how
    /// many of the rows' lidar readings passed over a shorter return (one on a teammate).
    fn message_rows_match_the_simulators(config: &SimConfig) -> usize {
        let params = Arc::new(sim::WorldParams::new(config.clone()).unwrap());
        let mut runtimes: Vec<VehicleRuntime> = (0..4)
            .map(|i| {
                let net = ActorCritic::for_scenario(&params, false, 0).unwrap();
                VehicleRuntime::new(net, config, i, None, Acting::Sample(1)).unwrap()
            })
            .collect();
        let mut world = World::new(Arc::clone(&params), 4, 12).unwrap();
        let mut buffers = ObservationBuffers::for_world(&world);
        let w = params.layout.width();
        let mut random = crate::RandomController::new(3);
        let mut actions = [0u32; 4];
        let (mut seen_returns, mut masked_returns) = (0, 0);
        for _ in 0..60 {
            buffers.observe(&mut world);
            for (i, runtime) in runtimes.iter_mut().enumerate() {
                let expected = &buffers.obs[i * w..(i + 1) * w];
                let mut message = Message::observed(&world, &buffers.obs, i);
                seen_returns += message.lidar.is_some() as usize;
                let shortest = world.scan(i).into_iter().fold(f32::INFINITY, f32::min);
                let read = message.lidar.map_or(params.lidar.range(), |rb| rb.range);
                masked_returns += (shortest < read) as usize;
                for scan in [None, Some(world.scan(i))] {
                    if scan.is_some() {
                        message.lidar = None;
                        message.scan = scan;
                    }
                    runtime.observe(&message).unwrap();
                    let got = &runtime.obs[i * w..(i + 1) * w];
                    for (k, (g, e)) in got.iter().zip(expected).enumerate() {
                        assert!((g - e).abs() < 1e-5, "agent {i}, feature {k}: {g} vs {e}");
                    }
                }
            }
            sim::Controller::act(&mut random, &world, &buffers.obs, &mut actions).unwrap();
            world.step(&actions, 0).unwrap();
        }
        assert!(seen_returns > 0, "the episode never came near anything");
        masked_returns
    }

    /// The runtime of a policy that reorders its neighbours (packed, nearest first), sent
    /// messages in index order with gaps (links dropping at random), builds the row that
    /// policy's simulator builds: the same episode in either order draws the same links, so
    /// the two worlds hear the same neighbours.
    #[test]
    fn a_reordering_policys_runtime_lays_out_the_neighbours_as_the_simulator_does() {
        let mut by_index = SimConfig::default();
        by_index.sensing.link_dropout = 0.4;
        by_index.observation.neighbour_order = NeighbourOrder::ByIndex;
        for order in [NeighbourOrder::Packed, NeighbourOrder::ByRange] {
            let mut ordered = by_index.clone();
            ordered.observation.neighbour_order = order;
            let world_of = |c: &SimConfig| {
                let params = Arc::new(sim::WorldParams::new(c.clone()).unwrap());
                World::new(params, 0, 5).unwrap()
            };
            let (mut indexed_world, mut ordered_world) = (world_of(&by_index), world_of(&ordered));
            let params = Arc::clone(ordered_world.params());
            let net = ActorCritic::for_scenario(&params, false, 0).unwrap();
            let mut runtime =
                VehicleRuntime::new(net, &ordered, 0, None, Acting::Sample(1)).unwrap();
            let (mut indexed, mut ordered_obs) = (
                ObservationBuffers::for_world(&indexed_world),
                ObservationBuffers::for_world(&ordered_world),
            );
            let w = params.layout.width();
            let (mut gaps, mut moved) = (0, 0);
            for _ in 0..40 {
                indexed.observe(&mut indexed_world);
                ordered_obs.observe(&mut ordered_world);
                let message = Message::observed(&indexed_world, &indexed.obs, 0);
                let heard: Vec<bool> = message.neighbours.iter().map(Option::is_some).collect();
                gaps += heard.windows(2).any(|p| !p[0] && p[1]) as usize;
                runtime.observe(&message).unwrap();
                moved += (runtime.obs[..w] != indexed.obs[..w]) as usize;
                for (k, (g, e)) in runtime.obs[..w]
                    .iter()
                    .zip(&ordered_obs.obs[..w])
                    .enumerate()
                {
                    assert!((g - e).abs() < 1e-5, "{order:?}, feature {k}: {g} vs {e}");
                }
                indexed_world.step(&[1; 4], 0).unwrap();
                ordered_world.step(&[1; 4], 0).unwrap();
            }
            assert!(
                gaps > 0,
                "no message had a neighbour missing before one heard"
            );
            assert!(moved > 0, "{order:?} never moved a neighbour");
        }
    }
}
