//! The odometry stage config documented in README.md (the ```toml block after the
//! `<!-- odometry-config -->` marker) parses and equals the defaults.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use piggyback_rae_odometry::config::OdometryConfig;

#[test]
fn readme_odometry_config_is_the_default() {
    let readme = include_str!("../README.md");
    let marker = readme.find("<!-- odometry-config -->").expect("marker in README.md");
    let rest = &readme[marker..];
    let start = rest.find("```toml\n").expect("toml block after the marker") + "```toml\n".len();
    let len = rest[start..].find("```").expect("closing ```");
    let table: toml::Table = toml::from_str(&rest[start..start + len]).expect("parses");
    let parsed = OdometryConfig::from_toml(&table).expect("valid config");
    assert_eq!(parsed, OdometryConfig::default());
    let bad: toml::Table = toml::from_str("[ensemble]\nK = 3\n").unwrap();
    let e = OdometryConfig::from_toml(&bad).unwrap_err().to_string();
    assert!(e.contains('K'), "{e}");
}
