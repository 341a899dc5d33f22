//! `deploy/fetch-mujoco.sh` on a machine without python3/pip: one clear line, nothing installed.
#![allow(missing_docs)]

use std::process::Command;

#[test]
fn missing_python_is_a_one_line_error_that_says_what_to_install() {
    let root = tempfile::tempdir().expect("tmp");
    std::fs::create_dir(root.path().join("deploy")).expect("deploy");
    let script = root.path().join("deploy/fetch-mujoco.sh");
    std::fs::copy(concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/fetch-mujoco.sh"), &script).expect("copy");
    // A PATH with the few tools the script needs before its python check, and no python.
    let bin = root.path().join("bin");
    std::fs::create_dir(&bin).expect("bin");
    let dirname = ["/usr/bin/dirname", "/bin/dirname"].into_iter().find(|p| std::path::Path::new(p).exists());
    std::os::unix::fs::symlink(dirname.expect("coreutils present"), bin.join("dirname")).expect("link");
    let output = Command::new("/bin/bash").arg(&script).env_clear().env("PATH", &bin).output().expect("bash runs");
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("python3 with pip is needed") && stderr.contains("apt-get install python3-pip"),
        "{stderr}"
    );
    assert!(!root.path().join(".mujoco").exists(), "nothing was installed");
}
