//! relform's own iceoryx2 domain, private to the user who runs it.
//!
//! iceoryx2's defaults put its files where every user of the machine meets them: node and
//! service records under `/tmp/iceoryx2/`, and shared-memory objects in `/dev/shm` named
//! `iox2_…`, among them one "global management" segment that iceoryx2 creates writable by
//! everyone (mode 0666), because all iceoryx2 programs of a machine share it. Sixteen bytes
//! written into that segment by any user make every later node fail with
//! `UnableToGenerateUniqueNodeId`. So every relform process — learner, actor, benchmark — builds
//! its nodes from [`config`]:
//!
//! - **root path**: a directory only the user can enter, `$XDG_RUNTIME_DIR/relform/` where the
//!   session has one, else `<temp dir>/relform-<uid>/`, made with mode 0700 and refused when
//!   another user owns it or others may enter it;
//! - **prefix** `relform_<uid>_` on every object in `/dev/shm` (which is one flat directory, so
//!   the root path cannot hide them): relform shares no file with other iceoryx2 programs, nor
//!   with another user's relform;
//! - [`create_node`] narrows every object of the prefix that iceoryx2 left readable or writable
//!   by others — the global management segment — to 0600, and refuses an object another user
//!   owns (one planted before the first relform process of this user made its own).
//!
//! iceoryx2 creates its other objects 0600 already.

use std::fs::{DirBuilder, Permissions};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path as StdPath, PathBuf};
use std::sync::OnceLock;

use iceoryx2::prelude::{Config, FileName, Node, NodeBuilder, Path, SemanticString, ipc};

use crate::error::{Error, Result};

/// Where POSIX shared-memory objects appear on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// The effective user id of this process.
fn uid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// The prefix of every relform object in [`SHM_DIR`] for this user.
pub fn prefix() -> String {
    format!("relform_{}_", uid())
}

/// The per-user directory iceoryx2's node and service records live in.
pub fn root_dir() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
        Some(runtime) if runtime.is_absolute() && runtime.is_dir() => runtime.join("relform"),
        _ => std::env::temp_dir().join(format!("relform-{}", uid())),
    }
}

fn domain_error(path: &StdPath, reason: impl Into<String>) -> Error {
    Error::Domain {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

/// Makes `dir` (mode 0700) or checks that it is this user's and closed to everyone else.
fn private_dir(dir: &StdPath) -> Result<()> {
    DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .map_err(|e| domain_error(dir, format!("cannot create it: {e}")))?;
    let meta = std::fs::symlink_metadata(dir)
        .map_err(|e| domain_error(dir, format!("cannot read it: {e}")))?;
    if !meta.is_dir() {
        return Err(domain_error(dir, "is not a directory (a symbolic link?)"));
    }
    if meta.uid() != uid() {
        return Err(domain_error(
            dir,
            format!(
                "is owned by uid {}, not by this user (uid {}); remove it or set XDG_RUNTIME_DIR",
                meta.uid(),
                uid()
            ),
        ));
    }
    if meta.mode() & 0o077 != 0 {
        return Err(domain_error(
            dir,
            format!(
                "has mode {:o}: other users may enter it; `chmod 700` it",
                meta.mode() & 0o777
            ),
        ));
    }
    Ok(())
}

fn build_config() -> Result<Config> {
    let dir = root_dir();
    private_dir(&dir)?;
    let mut root = dir.to_string_lossy().into_owned();
    if !root.ends_with('/') {
        root.push('/');
    }
    let mut config = Config::default();
    config.global.set_root_path(
        &Path::new(root.as_bytes())
            .map_err(|e| domain_error(&dir, format!("not an iceoryx2 path: {e:?}")))?,
    );
    let prefix = prefix();
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| domain_error(StdPath::new(SHM_DIR), format!("prefix {prefix}: {e:?}")))?;
    Ok(config)
}

/// The iceoryx2 configuration of every relform node of this user (made once per process).
pub fn config() -> Result<&'static Config> {
    static CONFIG: OnceLock<Result<Config>> = OnceLock::new();
    CONFIG
        .get_or_init(build_config)
        .as_ref()
        .map_err(Clone::clone)
}

/// This user's relform objects in [`SHM_DIR`] (the names carrying [`prefix`]).
pub fn shared_memory_objects() -> std::io::Result<Vec<PathBuf>> {
    let prefix = prefix();
    Ok(std::fs::read_dir(SHM_DIR)?
        .filter_map(std::result::Result::ok)
        .filter(|entry| entry.file_name().to_string_lossy().starts_with(&prefix))
        .map(|entry| entry.path())
        .collect())
}

/// Closes every object of this user's prefix in [`SHM_DIR`] to other users; refuses one that
/// another user owns.
pub fn secure_shared_memory() -> Result<()> {
    let objects =
        shared_memory_objects().map_err(|e| domain_error(StdPath::new(SHM_DIR), format!("{e}")))?;
    for path in objects {
        // An object removed since the listing is no concern.
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        if meta.uid() != uid() {
            return Err(domain_error(
                &path,
                format!(
                    "carries relform's prefix for uid {} but is owned by uid {}: another user \
                     planted it; remove it",
                    uid(),
                    meta.uid()
                ),
            ));
        }
        if meta.mode() & 0o077 != 0 {
            std::fs::set_permissions(&path, Permissions::from_mode(0o600))
                .map_err(|e| domain_error(&path, format!("cannot narrow it to mode 600: {e}")))?;
        }
    }
    Ok(())
}

/// A node in relform's domain, with the domain's shared memory closed to other users.
pub fn create_node() -> Result<Node<ipc::Service>> {
    let node = NodeBuilder::new()
        .config(config()?)
        .create::<ipc::Service>()
        .map_err(|e| Error::Node {
            reason: format!("{e:?}"),
        })?;
    secure_shared_memory()?;
    Ok(node)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_others_may_enter_is_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("relform-domain-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::set_permissions(&dir, Permissions::from_mode(0o755)).unwrap();
        let error = private_dir(&dir).unwrap_err().to_string();
        std::fs::remove_dir(&dir).unwrap();
        assert!(error.contains(&dir.display().to_string()), "{error}");
        assert!(error.contains("mode 755"), "{error}");
    }
}
