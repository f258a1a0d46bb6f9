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

#[test]
fn recorded_velocities_need_their_method_and_their_file() {
    let parse = |text: &str| OdometryConfig::from_toml(&toml::from_str(text).unwrap()).unwrap();
    let e = parse("method = \"recorded\"\n").validate().unwrap_err().to_string();
    assert!(e.contains("method = \"recorded\" needs velocities = \"FILE\""), "{e}");
    let e = parse("velocities = \"v.csv\"\n").validate().unwrap_err().to_string();
    assert!(e.contains("is read only with method = \"recorded\" (method is \"rae\")"), "{e}");
    let c = parse("method = \"recorded\"\nvelocities = \"v.csv\"\n");
    c.validate().unwrap();
    assert_eq!(c.effective_method(), piggyback_rae_odometry::config::Method::Recorded);
    // the file is read when the stage is built: a missing one is named
    let e = piggyback_rae_odometry::core::OdometryCore::new(c).unwrap_err().to_string();
    assert!(e.contains("v.csv: cannot read the velocity file"), "{e}");
}
