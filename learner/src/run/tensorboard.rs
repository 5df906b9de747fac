//! A run's metrics as TensorBoard scalars: `RUN_DIR/events.out.tfevents.relform`, one scalar
//! per number of each metrics line, at the line's env steps (`tensorboard --logdir runs`).
//!
//! The file is derived from the run's JSON-lines metrics, which stay the record: a resumed run
//! rewrites it from the lines it keeps. Tags are the metrics' names (docs/METRICS.md); a nested
//! value is named by its path (`actors/0/chunks`), `null` (no episode finished) and strings
//! are left out, booleans are 0 or 1.
//!
//! Written by hand because no maintained crate fits: the Rust TensorBoard writers on crates.io
//! are unmaintained and pull in old protobuf stacks. The format is small and documented by
//! TensorFlow: a TFRecord file (each record: its length as u64 LE, the masked CRC-32C of the
//! length, the data, the masked CRC-32C of the data) of `Event` protocol buffers, the first a
//! file version, then one `Summary` of `simple_value`s per metrics line. The messages are the
//! fields of TensorFlow's `event.proto` and `summary.proto` relform writes, encoded by prost.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::Context;
use serde::Serialize;

/// The event file's name in a run directory (TensorBoard reads files named `*tfevents*`).
pub const FILE_NAME: &str = "events.out.tfevents.relform";

/// `Event` of TensorFlow's `event.proto`: the fields relform writes.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5")]
    what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// `Summary` of `summary.proto`.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `Summary.Value`: a tag and its scalar. The scalar is a oneof member, as in the proto, so a
/// value of 0 is still written (a plain proto3 field would leave it out).
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(oneof = "Scalar", tags = "2")]
    scalar: Option<Scalar>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum Scalar {
    #[prost(float, tag = "2")]
    SimpleValue(f32),
}

/// Appends a run's metrics lines to its event file.
pub struct EventWriter {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl EventWriter {
    /// A new event file in `run_dir` (replacing one there) holding `records`' scalars: each
    /// record with its env steps and wall-clock seconds into the run.
    pub fn create<T: Serialize>(run_dir: &Path, records: &[(T, u64, f64)]) -> anyhow::Result<Self> {
        let path = run_dir.join(FILE_NAME);
        let file =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut writer = EventWriter {
            file: std::io::BufWriter::new(file),
            path,
        };
        writer.write_event(&Event {
            wall_time: now(),
            step: 0,
            what: Some(What::FileVersion("brain.Event:2".into())),
        })?;
        // Lines written before now get the wall time they had relative to the last one.
        let last_wall = records.last().map_or(0.0, |r| r.2);
        for (record, env_steps, wall_s) in records {
            writer.append_at(record, *env_steps, now() - (last_wall - wall_s))?;
        }
        writer.flush()?;
        Ok(writer)
    }

    /// Writes every number of `record` (a metrics line) as a scalar at step `env_steps`.
    pub fn append<T: Serialize>(&mut self, record: &T, env_steps: u64) -> anyhow::Result<()> {
        self.append_at(record, env_steps, now())?;
        self.flush()
    }

    fn append_at<T: Serialize>(
        &mut self,
        record: &T,
        env_steps: u64,
        wall_time: f64,
    ) -> anyhow::Result<()> {
        let mut value = Vec::new();
        scalars("", &serde_json::to_value(record)?, &mut value);
        self.write_event(&Event {
            wall_time,
            step: env_steps as i64,
            what: Some(What::Summary(Summary { value })),
        })
    }

    fn write_event(&mut self, event: &Event) -> anyhow::Result<()> {
        let data = prost::Message::encode_to_vec(event);
        let length = (data.len() as u64).to_le_bytes();
        let record = [
            &length[..],
            &masked_crc(&length).to_le_bytes(),
            &data,
            &masked_crc(&data).to_le_bytes(),
        ];
        record
            .iter()
            .try_for_each(|part| self.file.write_all(part))
            .with_context(|| format!("writing {}", self.path.display()))
    }

    fn flush(&mut self) -> anyhow::Result<()> {
        self.file
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// The scalars of a JSON value, tagged by their path under `prefix`.
fn scalars(prefix: &str, value: &serde_json::Value, out: &mut Vec<SummaryValue>) {
    use serde_json::Value as V;
    let mut push = |x: f64| {
        out.push(SummaryValue {
            tag: prefix.to_string(),
            scalar: Some(Scalar::SimpleValue(x as f32)),
        })
    };
    match value {
        V::Number(n) => push(n.as_f64().unwrap_or(f64::NAN)),
        V::Bool(b) => push(f64::from(u8::from(*b))),
        V::Null | V::String(_) => {}
        V::Array(items) => {
            for (k, item) in items.iter().enumerate() {
                scalars(&join(prefix, &k.to_string()), item, out);
            }
        }
        V::Object(fields) => {
            for (key, item) in fields {
                scalars(&join(prefix, key), item, out);
            }
        }
    }
}

fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}/{key}")
    }
}

/// TFRecord's masked CRC-32C (Castagnoli): the CRC rotated right by 15 bits plus a constant.
fn masked_crc(data: &[u8]) -> u32 {
    crc32c::crc32c(data)
        .rotate_right(15)
        .wrapping_add(0xa282_ead8)
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_masked_crc_is_tfrecords() {
        // CRC-32C("123456789") = 0xE3069283, the check value of the Castagnoli polynomial.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        let expected = 0xE306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8);
        assert_eq!(masked_crc(b"123456789"), expected);
    }

    #[test]
    fn every_number_is_a_scalar_named_by_its_path_and_zero_is_written() {
        let record = serde_json::json!({
            "loss": 0.0, "level": 2, "arrived": true, "missing": null, "name": "x",
            "actors": [{"chunks": 5}],
        });
        let mut out = Vec::new();
        scalars("", &record, &mut out);
        let got: Vec<(String, f32)> = out
            .into_iter()
            .map(|v| match v.scalar {
                Some(Scalar::SimpleValue(x)) => (v.tag, x),
                None => panic!("no value"),
            })
            .collect();
        let want = [
            ("actors/0/chunks", 5.0),
            ("arrived", 1.0),
            ("level", 2.0),
            ("loss", 0.0),
        ];
        assert_eq!(
            got,
            want.map(|(t, x)| (t.to_string(), x)).to_vec(),
            "in key order"
        );
        let zero = SummaryValue {
            tag: "loss".into(),
            scalar: Some(Scalar::SimpleValue(0.0)),
        };
        // tag (field 1, 4 bytes) and the float (field 2: key byte 0x15 and 4 bytes).
        assert_eq!(
            prost::Message::encode_to_vec(&zero),
            [0x0a, 4, b'l', b'o', b's', b's', 0x15, 0, 0, 0, 0]
        );
    }
}
