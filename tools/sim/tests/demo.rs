//! The bundled demo recording is exactly what its documented command makes (so a model change
//! that forgets to regenerate it fails here). Regenerate with:
//!
//! `piggyback simulate --store small-shop --seed 1 --minutes 3 --image-size 160 --jpeg-quality 50 --depth-every 1 --depth-downsample 8 -o data/demo.mcap`
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::path::Path;

use piggyback_sim::cli::{SimulateArgs, run};

#[test]
fn demo_recording_is_reproducible() {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo.mcap");
    let Ok(expected) = std::fs::read(&demo) else {
        panic!(
            "{} is missing; regenerate it with the command in this test's header",
            demo.display()
        );
    };
    let dir = tempfile::tempdir().unwrap();
    let mut a = SimulateArgs::defaults();
    a.store = Some("small-shop".into());
    a.seed = 1;
    a.minutes = Some(3.0);
    a.image_size = 160;
    a.jpeg_quality = 50;
    a.depth_every = 1;
    a.depth_downsample = 8;
    a.output = Some(dir.path().join("demo.mcap"));
    run(&a).unwrap();
    let got = std::fs::read(dir.path().join("demo.mcap")).unwrap();
    assert!(
        got == expected,
        "data/demo.mcap differs from a fresh run ({} vs {} bytes): regenerate it",
        expected.len(),
        got.len()
    );
}
