//! relform's iceoryx2 domain is closed to other users: its directory is 0700, its shared memory
//! 0600 under a prefix of its own, so neither a write into iceoryx2's shared, world-writable
//! segment nor a file planted by another user reaches a run. The tests that act as another user
//! need root (as CI runs) and say so when skipped.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::Command;
use std::sync::Mutex;

use iceoryx2::prelude::{NodeBuilder, ipc};
use shm_schema::domain::{SHM_DIR, create_node, prefix, root_dir};

/// The tests here plant and clobber files the others would find: one at a time.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// `nobody` on Debian and most distributions.
const OTHER_USER: u32 = 65534;

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

fn objects_with_prefix(prefix: &str) -> Vec<PathBuf> {
    std::fs::read_dir(SHM_DIR)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect()
}

/// Runs a shell command as [`OTHER_USER`]; true when it succeeded.
fn as_other_user(script: &str) -> bool {
    Command::new("sh")
        .args(["-c", script])
        .uid(OTHER_USER)
        .gid(OTHER_USER)
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap()
        .success()
}

#[test]
fn the_domains_directory_and_shared_memory_are_the_users_alone() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _node = create_node().unwrap();
    let root = root_dir();
    assert_eq!(
        std::fs::metadata(&root).unwrap().mode() & 0o777,
        0o700,
        "{}",
        root.display()
    );
    let mine = objects_with_prefix(&prefix());
    assert!(
        mine.iter()
            .any(|p| p.to_string_lossy().ends_with(".global_mgmt")),
        "the node's global management segment carries relform's prefix: {mine:?}"
    );
    for path in &mine {
        let mode = std::fs::metadata(path).unwrap().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{} has mode {mode:o}", path.display());
    }
}

#[test]
fn another_user_can_neither_write_the_shared_memory_nor_enter_the_directory() {
    if !is_root() {
        eprintln!("skipped: acting as another user needs root");
        return;
    }
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _node = create_node().unwrap();
    for path in objects_with_prefix(&prefix()) {
        let written = as_other_user(&format!("printf 0123456789abcdef > '{}'", path.display()));
        assert!(!written, "uid {OTHER_USER} wrote into {}", path.display());
    }
    let root = root_dir();
    assert!(
        !as_other_user(&format!("ls '{}'", root.display())),
        "uid {OTHER_USER} listed {}",
        root.display()
    );
    create_node().expect("a second node of the domain after the attempts");
}

#[test]
fn a_clobbered_default_iceoryx2_segment_does_not_reach_relform() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let global = |p: &PathBuf| p.to_string_lossy().ends_with(".global_mgmt");
    if objects_with_prefix("iox2_").iter().any(global) {
        eprintln!("skipped: another iceoryx2 program's default segment exists; not clobbering it");
        return;
    }
    drop(NodeBuilder::new().create::<ipc::Service>().unwrap());
    let segment = objects_with_prefix("iox2_")
        .into_iter()
        .find(global)
        .expect("a default iceoryx2 node makes the shared segment");
    // What any user may do: the default segment is world-writable.
    assert_ne!(std::fs::metadata(&segment).unwrap().mode() & 0o002, 0);
    std::fs::write(&segment, [0xffu8; 16]).unwrap();
    let default_node = NodeBuilder::new().create::<ipc::Service>();
    let relform_node = create_node();
    std::fs::remove_file(&segment).unwrap();
    assert!(
        default_node.is_err(),
        "the clobbered segment no longer blocks iceoryx2's default domain: the test reproduces nothing"
    );
    relform_node.expect("relform's domain does not use the default segment");
}

#[test]
fn an_object_planted_under_relforms_prefix_by_another_user_is_refused_by_name() {
    if !is_root() {
        eprintln!("skipped: planting a file as another user needs root");
        return;
    }
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let planted = PathBuf::from(SHM_DIR).join(format!(
        "{}planted-by-test-{}",
        prefix(),
        std::process::id()
    ));
    std::fs::write(&planted, b"").unwrap();
    std::fs::set_permissions(&planted, std::fs::Permissions::from_mode(0o666)).unwrap();
    std::os::unix::fs::chown(&planted, Some(OTHER_USER), Some(OTHER_USER)).unwrap();
    let refused = create_node().map(drop);
    std::fs::remove_file(&planted).unwrap();
    let error = refused.unwrap_err().to_string();
    assert!(error.contains(&planted.display().to_string()), "{error}");
    assert!(
        error.contains(&format!("owned by uid {OTHER_USER}")),
        "{error}"
    );
}
