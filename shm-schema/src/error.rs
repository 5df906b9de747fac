//! The one error type of `shm-schema`.

/// A message that does not match what the receiver expects, or a domain that is not the user's alone.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// The sender was built with another schema.
    #[error(
        "{what} has schema version {found}, this build speaks version {expected}: rebuild both sides from one checkout"
    )]
    SchemaVersion {
        what: &'static str,
        found: u32,
        expected: u32,
    },
    /// A header field differs from what the receiver was configured with.
    #[error("{what}: field `{field}` is {found}, expected {expected}")]
    Mismatch {
        what: &'static str,
        field: &'static str,
        found: u64,
        expected: u64,
    },
    /// The payload's length does not match the layout its header implies.
    #[error("{what}: payload is {found} bytes, its header implies {expected}")]
    PayloadLength {
        what: &'static str,
        found: usize,
        expected: usize,
    },
    /// The dimensions in a header describe a message too large to address.
    #[error("{what}: dimensions overflow (field `{field}`)")]
    Overflow {
        what: &'static str,
        field: &'static str,
    },
    /// A payload does not start on the alignment its sections need.
    #[error("{what}: payload at address {address:#x} is not {alignment}-byte aligned")]
    Misaligned {
        what: &'static str,
        address: usize,
        alignment: usize,
    },
    /// A field holds a value outside its domain.
    #[error("{what}: field `{field}` = {value} is invalid")]
    Invalid {
        what: &'static str,
        field: &'static str,
        value: u64,
    },
    /// An element of a section outside its domain (a corrupted or hostile chunk).
    #[error("{what}: `{field}`[{index}] = {value}, expected {expected}")]
    Content {
        what: &'static str,
        field: &'static str,
        index: usize,
        value: String,
        expected: &'static str,
    },
    /// relform's iceoryx2 domain (its directory or its shared memory) is not the user's alone.
    #[error("{path}: {reason}")]
    Domain { path: String, reason: String },
    /// iceoryx2 could not create a node.
    #[error("creating an iceoryx2 node: {reason}")]
    Node { reason: String },
    /// A service name could not be formed.
    #[error("service name `{name}`: {reason}")]
    ServiceName { name: String, reason: String },
}

/// Result with the crate's error.
pub type Result<T, E = Error> = std::result::Result<T, E>;
