//! relform from Python: the `relform._relform` extension module under the `relform` package.
//!
//! - [`vec_env`]: `VecEnv`, E environments of the paper's world stepped in Rust on whole numpy
//!   batches (the one type the PettingZoo and Gymnasium wrappers of `relform/` build on);
//! - [`policy`]: `load_policy`, a trained or shipped safetensors policy deciding on those
//!   observations with its recurrent state;
//! - [`scenario`]: the `config` argument, read exactly as `relform sim` reads a scenario, and
//!   relform's errors as Python exceptions.

use pyo3::prelude::*;

mod policy;
mod scenario;
mod vec_env;

#[pymodule]
fn _relform(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<vec_env::VecEnv>()?;
    m.add_class::<policy::Policy>()?;
    m.add_function(wrap_pyfunction!(policy::load_policy, m)?)?;
    m.add("HIDDEN", actors::policy::HIDDEN)?;
    Ok(())
}
