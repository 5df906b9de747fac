//! The `config` argument of `VecEnv`: `None` (the default scenario), a path to a scenario TOML
//! file, or a dict standing for one; and relform's errors as Python exceptions.
//!
//! A dict is turned into the TOML document it stands for and read by the same parser and
//! validation as a file, so a bad key or value raises the same message `relform sim` prints,
//! naming the key.

use std::path::PathBuf;

use pyo3::exceptions::{PyOSError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use sim::SimConfig;

/// Where a dict config is said to come from in error messages.
const DICT_ORIGIN: &str = "the config dict";

/// The scenario `config` names, at curriculum `level` if given (else its `scenario.level`).
pub fn resolve(config: Option<&Bound<'_, PyAny>>, level: Option<usize>) -> PyResult<SimConfig> {
    let resolved = match config {
        None => SimConfig::default(),
        Some(c) if c.is_none() => SimConfig::default(),
        Some(c) if c.cast::<PyDict>().is_ok() => {
            let table: toml::Table = pythonize::depythonize(c).map_err(|e| {
                PyValueError::new_err(format!(
                    "{DICT_ORIGIN} is not a TOML table (keys are strings; values are numbers, strings, booleans, lists or dicts): {e}"
                ))
            })?;
            let text = toml::to_string(&table).map_err(|e| {
                PyValueError::new_err(format!("{DICT_ORIGIN} has no TOML form: {e}"))
            })?;
            SimConfig::from_toml_str(&text, DICT_ORIGIN).map_err(sim_error)?
        }
        Some(c) => {
            let path: PathBuf = c.extract().map_err(|_| {
                PyTypeError::new_err(format!(
                    "config must be None, a path to a scenario TOML file or a dict, not {}",
                    c.get_type()
                        .name()
                        .map_or_else(|_| "?".into(), |n| n.to_string())
                ))
            })?;
            SimConfig::from_file(&path).map_err(sim_error)?
        }
    };
    match level {
        Some(level) => resolved.at_level(level).map_err(sim_error),
        None => Ok(resolved),
    }
}

/// `config` as the dict `resolve` takes back: its TOML document's tables (an unset optional key
/// is absent, as in TOML).
pub fn to_dict<'py>(py: Python<'py>, config: &SimConfig) -> PyResult<Bound<'py, PyAny>> {
    let table = toml::Table::try_from(config)
        .map_err(|e| PyValueError::new_err(format!("the scenario has no TOML form: {e}")))?;
    pythonize::pythonize(py, &table).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// A `sim` error as the Python exception that fits it: a bad value (configuration, action,
/// buffer) is a `ValueError`, a file that cannot be read an `OSError`.
pub fn sim_error(e: sim::Error) -> PyErr {
    match e {
        sim::Error::Io { .. } => PyOSError::new_err(e.to_string()),
        sim::Error::Controller { .. } | sim::Error::Render { .. } => {
            PyRuntimeError::new_err(e.to_string())
        }
        _ => PyValueError::new_err(e.to_string()),
    }
}
