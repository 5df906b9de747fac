//! What the network op reads from candle's CPU storage.

use candle_core::{CpuStorage, Layout};

/// The contiguous f32 elements a layout covers; `op` and `what` name them in the error.
pub fn elements<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(all) = storage else {
        candle_core::bail!("{op}: {what} must be f32");
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op}: {what} must be contiguous");
    };
    Ok(&all[start..end])
}
