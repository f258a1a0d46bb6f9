//! The store-map stage under the SDK's harness: two runs' loop-closed maps of one store, the
//! second with a product moved; the store map kept across a restart, a map that comes again not
//! merged twice, a live map ignored.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::RunKind;
use piggyback_sdk::harness::Harness;
use piggyback_store_map::stage::{StoreMapConfig, StoreMapStage};

/// 30 products on three shelf lines; `shift` moves product 4 along its shelf.
fn map(run_id: &str, refined: bool, shift: f64) -> pb::ObjectMap {
    let items = (0..30)
        .map(|k| pb::MapItem {
            name: format!("product {k}"),
            x: 1.0 + 1.5 * (k % 10) as f64 + if k == 4 { shift } else { 0.0 },
            y: 2.0 + 3.0 * (k / 10) as f64 + 0.05 * ((k * 7 % 5) as f64 - 2.0),
            spread_m: 0.1,
            observations: 3,
            ..Default::default()
        })
        .collect();
    pb::ObjectMap {
        run_id: run_id.into(),
        t_ns: 1_000,
        items,
        refined,
        frame_id: if refined { "map" } else { "odom" }.into(),
        ..Default::default()
    }
}

fn capture(run_id: &str, k: u64) -> pb::Capture {
    let t = k * 1_000_000_000;
    pb::Capture {
        id: t,
        frame_t_ns: t,
        run_id: run_id.into(),
        pose: Some(pb::Pose2D {
            t_ns: t,
            x: (k % 16) as f64,
            y: 0.5 + 3.0 * (k / 16) as f64,
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn stage(path: &std::path::Path) -> Harness {
    let cfg =
        StoreMapConfig { store: "store-12".into(), path: path.to_path_buf(), ..Default::default() };
    Harness::new(Box::new(StoreMapStage::new(cfg).unwrap())).unwrap()
}

/// Feeds one run: its captures, then its map; returns what the stage published.
fn feed(h: &mut Harness, run_id: &str, m: &pb::ObjectMap) -> Vec<piggyback_sdk::stage::Published> {
    h.run_event(run_id, RunKind::Started, 0).unwrap();
    for k in 0..48 {
        h.output(&names::CAPTURE, k * 1_000_000_000, &capture(run_id, k)).unwrap();
    }
    let out = h.output(&names::MAP, 60_000_000_000, m).unwrap();
    h.run_event(run_id, RunKind::Docked, 61_000_000_000).unwrap();
    out
}

#[test]
fn runs_merge_into_the_store_map_which_survives_a_restart() {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("store.redb");
    let mut h = stage(&path);
    // a live map is not the run's: nothing
    h.run_event("r0", RunKind::Started, 0).unwrap();
    assert!(h.output(&names::MAP, 1, &map("r0", false, 0.0)).unwrap().is_empty());
    let out = feed(&mut h, "r1", &map("r1", true, 0.0));
    assert_eq!(out.len(), 2, "{out:?}");
    assert_eq!(out[0].stream.name, names::STORE_CHANGES.name);
    let c: pb::StoreChanges = out[0].decode().unwrap();
    assert!(
        c.aligned && c.changes.iter().all(|c| c.kind == "new") && c.changes.len() == 30,
        "{c:?}"
    );
    let m: pb::StoreMap = out[1].decode().unwrap();
    assert_eq!((m.store.as_str(), m.items.len(), m.runs), ("store-12", 30, 1));
    drop(h);
    // restarted: the map is back; run 2 has product 4 moved 2 m
    let mut h = stage(&path);
    let out = feed(&mut h, "r2", &map("r2", true, 2.0));
    let c: pb::StoreChanges = out[0].decode().unwrap();
    assert!(c.aligned, "{}", c.reason);
    let moved: Vec<_> = c.changes.iter().filter(|c| c.kind == "moved").collect();
    assert_eq!(moved.len(), 1, "{c:?}");
    assert_eq!(moved[0].name, "product 4");
    assert!(moved[0].has_from && (moved[0].distance_m - 2.0).abs() < 0.1, "{:?}", moved[0]);
    assert_eq!(c.changes.iter().filter(|c| c.kind == "confirmed").count(), 29);
    let m: pb::StoreMap = out[1].decode().unwrap();
    assert_eq!((m.items.len(), m.runs), (30, 2));
    // the same run's map again (republished): not merged twice
    assert!(h.output(&names::MAP, 62_000_000_000, &map("r2", true, 2.0)).unwrap().is_empty());
    assert_eq!(h.driver().counters().sample_errors, 0);
}

#[test]
fn a_run_that_does_not_align_is_kept_apart_and_says_why() {
    let d = tempfile::tempdir().unwrap();
    let mut h = stage(&d.path().join("s.redb"));
    feed(&mut h, "r1", &map("r1", true, 0.0));
    // another store: its products on other shelves
    let mut other = map("r2", true, 0.0);
    for (k, it) in other.items.iter_mut().enumerate() {
        it.name = format!("product {}", (k * 7 + 3) % 30);
    }
    let out = feed(&mut h, "r2", &other);
    let c: pb::StoreChanges = out[0].decode().unwrap();
    assert!(!c.aligned && c.changes.is_empty(), "{c:?}");
    assert!(c.reason.contains("kept apart"), "{}", c.reason);
    let m: pb::StoreMap = out[1].decode().unwrap();
    assert_eq!((m.runs, m.kept_apart), (1, 1));
}

#[test]
fn bad_settings_name_their_key() {
    let t: toml::Table = "[merge]\nmoved_m = -1.0\n".parse().unwrap();
    let e = StoreMapConfig::from_toml(&t).unwrap_err().to_string();
    assert!(e.contains("merge.moved_m"), "{e}");
    let t: toml::Table = "[merge]\nmoved = 1.0\n".parse().unwrap();
    let e = StoreMapConfig::from_toml(&t).unwrap_err().to_string();
    assert!(e.contains("merge.moved") && e.contains("unknown field"), "{e}");
    let c = StoreMapConfig::from_toml(&toml::Table::new()).unwrap();
    assert_eq!(c.store, "store");
}

#[test]
fn a_catalog_names_the_items_with_its_skus_and_one_product_is_one_item() {
    let d = tempfile::tempdir().unwrap();
    let catalog = d.path().join("catalog.csv");
    let mut text = String::from("sku,name,aliases\n");
    for k in 0..30 {
        text += &format!("SKU-{k:03},Copperleaf product {k},\n");
    }
    std::fs::write(&catalog, text).unwrap();
    let cfg =
        StoreMapConfig { store: "store-12".into(), catalog: catalog.clone(), ..Default::default() };
    let mut h = Harness::new(Box::new(StoreMapStage::new(cfg).unwrap())).unwrap();
    // the captioner's names: most without the brand, product 4 also as a second cluster with
    // it (one product, two names), and a box the catalog does not have
    let mut m = map("r1", true, 0.0);
    m.items[3].name = "Copperleaf Product 3".into();
    let mut twin = m.items[4].clone();
    twin.name = "copperleaf product 4".into();
    twin.x += 0.2;
    m.items.push(twin);
    m.items.push(pb::MapItem {
        name: "mystery box".into(),
        x: 30.0,
        y: 2.0,
        observations: 3,
        ..Default::default()
    });
    let out = feed(&mut h, "r1", &m);
    let sm: pb::StoreMap = out[1].decode().unwrap();
    assert!(sm.catalog);
    assert_eq!(sm.items.len(), 31, "one item per product, and the unmatched box");
    let p4: Vec<_> = sm.items.iter().filter(|i| i.sku == "SKU-004").collect();
    assert_eq!(p4.len(), 1);
    assert_eq!(p4[0].name, "copperleaf product 4");
    assert_eq!(p4[0].pictures, 6, "the two clusters' pictures");
    let unmatched: Vec<_> = sm.items.iter().filter(|i| i.sku.is_empty()).collect();
    assert_eq!(unmatched.len(), 1);
    assert_eq!(unmatched[0].name, "mystery box");
    // a query by SKU finds that product alone
    let q = piggyback_store_map::stage::matching(&sm, "sku-017");
    assert_eq!(q.items.len(), 1);
    assert_eq!(q.items[0].name, "copperleaf product 17");
    // a catalog that cannot be read stops the stage's start, naming the file
    let bad = StoreMapConfig { catalog: d.path().join("no-such.csv"), ..Default::default() };
    let e = StoreMapStage::new(bad).err().unwrap().to_string();
    assert!(e.contains("no-such.csv"), "{e}");
}

#[test]
fn with_the_stores_aisles_each_item_is_said_to_be_in_its_aisle_so_far_from_the_front() {
    let d = tempfile::tempdir().unwrap();
    let aisles = d.path().join("aisles.csv");
    // the three shelf lines, their fronts at x = 0; the third aisle only reaches 0.02 m
    std::fs::write(
        &aisles,
        "aisle,front_x,front_y,back_x,back_y,reach_m\n1,0,2,16,2,\n2,0,5,16,5,\n3,0,8,16,8,0.02\n",
    )
    .unwrap();
    let cfg = StoreMapConfig { store: "store-12".into(), aisles, ..Default::default() };
    let mut h = Harness::new(Box::new(StoreMapStage::new(cfg).unwrap())).unwrap();
    let out = feed(&mut h, "r1", &map("r1", true, 0.0));
    let sm: pb::StoreMap = out[1].decode().unwrap();
    assert_eq!(sm.items.len(), 30);
    for i in &sm.items {
        let k: usize = i.name.trim_start_matches("product ").parse().unwrap();
        let off_line = 0.05 * ((k * 7 % 5) as f64 - 2.0);
        if k / 10 == 2 && off_line.abs() > 0.02 {
            assert_eq!(i.aisle, "", "{}: beyond aisle 3's reach", i.name);
            continue;
        }
        assert_eq!(i.aisle, (k / 10 + 1).to_string(), "{}", i.name);
        assert!(
            (i.aisle_m - (1.0 + 1.5 * (k % 10) as f64)).abs() < 1e-9,
            "{}: {}",
            i.name,
            i.aisle_m
        );
    }
    // an aisles file that cannot be read stops the stage's start, naming the file
    let bad = StoreMapConfig { aisles: d.path().join("no-such.csv"), ..Default::default() };
    let e = StoreMapStage::new(bad).err().unwrap().to_string();
    assert!(e.contains("aisles") && e.contains("no-such.csv"), "{e}");
}
