//! The configuration documented in README.md parses as it stands and shows the defaults, so the
//! README cannot drift from the code unnoticed.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use piggyback_rae_odometry::hacf::PreprocessConfig;

#[test]
fn readme_config_example_is_the_default_config() {
    let readme = include_str!("../README.md");
    let start = readme.find("```toml\n").expect("a ```toml block in README.md") + "```toml\n".len();
    let len = readme[start..].find("```").expect("closing ``` of the toml block");
    let block = &readme[start..start + len];
    let parsed: PreprocessConfig = toml::from_str(block).expect("README config example parses");
    assert_eq!(parsed, PreprocessConfig::default());
}

#[test]
fn unknown_or_misspelt_keys_are_rejected_with_their_name() {
    let err = toml::from_str::<PreprocessConfig>("[orientation]\ntauAcc = 3.0\n")
        .expect_err("camelCase key accepted");
    assert!(err.to_string().contains("tauAcc"), "{err}");
    let err = toml::from_str::<PreprocessConfig>("[hacf]\nheading_axis = \"z\"\n")
        .expect_err("bad axis accepted");
    // the key and the rejected value are both named
    let text = err.to_string();
    assert!(text.contains("heading_axis") && text.contains("\"z\""), "{err}");
}
