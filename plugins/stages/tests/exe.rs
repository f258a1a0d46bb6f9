//! `piggyback-stage`, the real executable: what it answers the supervisor, and how it refuses
//! what it cannot run.

use std::process::Command;

fn exe() -> Command {
    Command::new(env!("CARGO_BIN_EXE_piggyback-stage"))
}

#[test]
fn it_prints_the_sources_it_was_built_from() {
    let o = exe().arg("--source-id").output().unwrap();
    assert!(o.status.success());
    assert_eq!(String::from_utf8(o.stdout).unwrap().trim(), piggyback_stages::SOURCE_ID);
}

#[test]
fn without_a_stage_or_a_config_it_says_what_to_give() {
    let o = exe()
        .env_remove("PIGGYBACK_STAGE_NAME")
        .env_remove("PIGGYBACK_STAGE_CONFIG")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("give the stage name"));
    let o = exe().args(["probe", "--bogus"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("unexpected argument"));
}

/// A config that names no such stage, or a kind this build does not have, parks the stage
/// (exit 5, the SDK's), with the reason.
#[test]
fn a_stage_it_cannot_build_is_parked_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(&cfg, "[[stages]]\nname = \"x\"\nkind = \"no-such-kind\"\n").unwrap();
    for name in ["x", "y"] {
        let o = exe().arg(name).arg("--config").arg(&cfg).output().unwrap();
        assert_eq!(o.status.code(), Some(piggyback_sdk::runner::EXIT_PARKED), "{name}");
        let err = String::from_utf8_lossy(&o.stderr);
        let why = if name == "x" {
            "unknown stage kind \"no-such-kind\""
        } else {
            "no [[stages]] named \"y\""
        };
        assert!(err.contains(why), "{name}: {err}");
    }
}
