//! `relform bench transport` (and its hidden producer): its flags.

use clap::Args;

use crate::run::bench::transport::{Producer, TransportBench};

/// Options of `relform bench transport`.
#[derive(Args, Debug, Clone)]
pub struct TransportBenchArgs {
    /// Comma-separated chunk sizes in bytes.
    #[arg(long, value_delimiter = ',', default_value = "65536,4194304")]
    pub chunk_bytes: Vec<usize>,
    /// Comma-separated numbers of producer processes.
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    pub actors: Vec<usize>,
    /// Seconds measured per figure (after a warm-up of a quarter of it).
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// Environments of the rollout measurement's actor (4 agents each, the default scenario).
    #[arg(long, default_value_t = 64)]
    pub rollout_envs: usize,
    /// Only the rollout measurement, in this process (how `bench transport` runs it: in a
    /// process started with an actor's environment, `actors::actor::PROCESS_ENV`).
    #[arg(long, hide = true)]
    pub rollout_only: bool,
    /// Comma-separated transports: iceoryx2 (zero-copy), uds (a Unix socket), zenoh (remote
    /// actor hosts' transport, over TCP).
    #[arg(long, value_delimiter = ',', default_value = "iceoryx2,uds")]
    pub transport: Vec<String>,
    /// Where the Zenoh consumer listens.
    #[arg(long, default_value = "tcp/127.0.0.1:7448")]
    pub zenoh_listen: String,
    /// Run the producers in this network namespace (`ip netns exec`, as root), to measure
    /// Zenoh across a link; --zenoh-listen must then be an address the namespace reaches.
    #[arg(long)]
    pub producer_netns: Option<String>,
}

impl TransportBenchArgs {
    /// The measurement these flags ask for.
    pub fn settings(&self) -> TransportBench {
        TransportBench {
            chunk_bytes: self.chunk_bytes.clone(),
            actors: self.actors.clone(),
            seconds: self.seconds,
            rollout_envs: self.rollout_envs,
            rollout_only: self.rollout_only,
            transports: self.transport.clone(),
            zenoh_listen: self.zenoh_listen.clone(),
            producer_netns: self.producer_netns.clone(),
        }
    }
}

/// Options of the hidden `relform bench transport-producer`.
#[derive(Args, Debug, Clone)]
pub struct ProducerArgs {
    #[arg(long)]
    pub transport: String,
    /// iceoryx2 service name, or Unix socket path.
    #[arg(long)]
    pub name: String,
    #[arg(long)]
    pub bytes: usize,
    /// Seconds to produce for.
    #[arg(long)]
    pub seconds: f64,
    /// Zenoh: the run's credentials file.
    #[arg(long)]
    pub credentials: Option<std::path::PathBuf>,
}

impl ProducerArgs {
    /// The measurement these flags ask for.
    pub fn settings(&self) -> Producer {
        Producer {
            transport: self.transport.clone(),
            name: self.name.clone(),
            bytes: self.bytes,
            seconds: self.seconds,
            credentials: self.credentials.clone(),
        }
    }
}
