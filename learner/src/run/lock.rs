//! One learner per run directory: an advisory lock on `RUN_DIR/.lock`, held for the life of
//! the process and released by the kernel when it ends, however it ends. The file holds the
//! holder's pid, so a second learner is refused naming it.

use anyhow::{Context, bail};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::Path;

/// The lock file's name in a run directory.
pub const FILE_NAME: &str = ".lock";

/// A run directory held by this process (until dropped).
#[derive(Debug)]
pub struct RunDirLock {
    _file: File,
}

impl RunDirLock {
    /// Takes `run_dir` (creating it), or refuses when another process holds it.
    pub fn acquire(run_dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(run_dir)
            .with_context(|| format!("creating {}", run_dir.display()))?;
        let path = run_dir.join(FILE_NAME);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                bail!(
                    "{} is in use by another relform learner (pid {}): wait for it to end or stop it, or pick another run directory",
                    run_dir.display(),
                    holder.trim()
                );
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", path.display()));
            }
        }
        file.set_len(0)?;
        file.rewind()?;
        write!(file, "{}", std::process::id())?;
        file.flush()?;
        Ok(RunDirLock { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_directory_is_refused_naming_the_holder_and_freed_when_dropped() {
        let dir = std::env::temp_dir().join(format!("relform-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let held = RunDirLock::acquire(&dir).unwrap();
        let err = RunDirLock::acquire(&dir).unwrap_err().to_string();
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(held);
        RunDirLock::acquire(&dir).unwrap();
    }
}
