//! The fleet's routers (issue 14): a fleet router and two store routers started by the test
//! (`piggyback router`, configs as in `deploy/router/`) with certificates from
//! `deploy/certs/make-certs.sh`, on loopback. The access-control matrix is checked with real
//! zenoh sessions.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

mod common;

use std::path::Path;
use std::process::{Child, Command};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use piggyback_proto::names;
use piggyback_proto::pb;
use zenoh::Wait;

struct Routers(Vec<Child>);

impl Drop for Routers {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn certs(dir: &Path, names: &[&str]) {
    let o = Command::new("bash")
        .arg(root().join("deploy/certs/make-certs.sh"))
        .arg(dir)
        .args(names)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn router(dir: &Path, certs: &Path, name: &str, body: &str) -> Child {
    let cn = match name {
        "fleet" => "fleet.router.piggyback".to_string(),
        s => format!("{s}.router.piggyback"),
    };
    let text = format!(
        "{body}\nca = \"{c}/ca.pem\"\ncert = \"{c}/{cn}.pem\"\nkey = \"{c}/{cn}-key.pem\"\n",
        c = certs.display()
    );
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    Command::new(BIN).args(["router", "--config"]).arg(&p).spawn().unwrap()
}

/// A client session to `port` trusting the CA in `ca` and presenting `name`'s certificate from
/// `certs` (`None`: no certificate at all).
fn client_of(
    port: u16,
    ca: &Path,
    certs: &Path,
    name: Option<&str>,
) -> zenoh::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set(&mut c, "mode", "\"client\"".into());
    set(&mut c, "connect/endpoints", format!("[\"tls/localhost:{port}\"]"));
    set(&mut c, "scouting/multicast/enabled", "false".into());
    set(&mut c, "transport/link/tls/root_ca_certificate", format!("\"{}/ca.pem\"", ca.display()));
    if let Some(n) = name {
        set(&mut c, "transport/link/tls/enable_mtls", "true".into());
        set(
            &mut c,
            "transport/link/tls/connect_certificate",
            format!("\"{}/{n}.pem\"", certs.display()),
        );
        set(
            &mut c,
            "transport/link/tls/connect_private_key",
            format!("\"{}/{n}-key.pem\"", certs.display()),
        );
    }
    zenoh::open(c).wait()
}

fn client(port: u16, certs: &Path, name: Option<&str>) -> zenoh::Result<zenoh::Session> {
    client_of(port, certs, certs, name)
}

fn wait_client(port: u16, certs: &Path, name: &str) -> zenoh::Session {
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        match client(port, certs, Some(name)) {
            Ok(s) => return s,
            Err(e) if Instant::now() < until => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => panic!("{name} cannot connect to {port}: {e}"),
        }
    }
}

type Seen = Arc<Mutex<Vec<(String, String)>>>;
/// (key, payload bytes) as received.
type SeenBytes = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

fn subscribe(s: &zenoh::Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, Seen) {
    let seen: Seen = Default::default();
    let w = seen.clone();
    let sub = s
        .declare_subscriber(key)
        .callback(move |m| {
            let p = String::from_utf8_lossy(&m.payload().to_bytes()).to_string();
            w.lock().unwrap().push((m.key_expr().to_string(), p));
        })
        .wait()
        .unwrap();
    (sub, seen)
}

fn put(s: &zenoh::Session, key: &str, payload: &str) {
    s.put(key, payload.to_string()).wait().unwrap();
}

/// A fleet router and the routers of stores A (robots 1, 2) and B (robot 1) on loopback, with
/// certificates for them, their robots, robot 1 of A's phone and the monitor `ops`; the fleet
/// router keeps a store in `fleet_storage` when given. Returns the routers, the certificates'
/// folder and the ports (fleet, A, B).
fn two_store_fleet(
    dir: &Path,
    fleet_storage: Option<&Path>,
) -> (Routers, std::path::PathBuf, [u16; 3]) {
    let c = dir.join("certs");
    certs(
        &c,
        &[
            "fleet.router.piggyback",
            "store-a.router.piggyback",
            "store-b.router.piggyback",
            "robot-1.store-a.robot.piggyback",
            "robot-2.store-a.robot.piggyback",
            "robot-1.store-b.robot.piggyback",
            "robot-1.store-a.phone.piggyback",
            "ops.monitor.piggyback",
        ],
    );
    let (pf, pa, pb) = (free_port(), free_port(), free_port());
    let storage =
        fleet_storage.map_or(String::new(), |p| format!("\nstorage = \"{}\"", p.display()));
    let mut routers = Routers(Vec::new());
    routers.0.push(router(
        dir,
        &c,
        "fleet",
        &format!(
            "role = \"fleet\"\nstores = [\"store-a\", \"store-b\"]\nmonitors = [\"ops\"]\nlisten = [\"tls/127.0.0.1:{pf}\"]{storage}"
        ),
    ));
    for (store, port, robots) in
        [("store-a", pa, "\"robot-1\", \"robot-2\""), ("store-b", pb, "\"robot-1\"")]
    {
        routers.0.push(router(
            dir,
            &c,
            store,
            &format!(
                "role = \"store\"\nstore = \"{store}\"\nrobots = [{robots}]\nmonitors = [\"ops\"]\nlisten = [\"tls/127.0.0.1:{port}\"]\nconnect = [\"tls/localhost:{pf}\"]"
            ),
        ));
    }
    (routers, c, [pf, pa, pb])
}

#[test]
fn access_control_matrix_through_a_fleet_router_and_two_store_routers() {
    let dir = tempfile::tempdir().unwrap();
    let (routers, c, [pf, pa, pb]) = two_store_fleet(dir.path(), None);
    // a certificate of another CA, with a robot's name
    let other = dir.path().join("other-ca");
    certs(&other, &["robot-1.store-a.robot.piggyback"]);
    let monitor = wait_client(pf, &c, "ops.monitor.piggyback");
    // puts from another session: a session's own subscribers see its puts without a router
    let monitor_put = wait_client(pf, &c, "ops.monitor.piggyback");
    let a1 = wait_client(pa, &c, "robot-1.store-a.robot.piggyback");
    let a2 = wait_client(pa, &c, "robot-2.store-a.robot.piggyback");
    let b1 = wait_client(pb, &c, "robot-1.store-b.robot.piggyback");
    // a second monitor session on store A's router, to see what reaches the store
    let monitor_a = wait_client(pa, &c, "ops.monitor.piggyback");
    let (_ms, seen_fleet) = subscribe(&monitor, "piggyback/**");
    let (_ma, seen_store_a) = subscribe(&monitor_a, "piggyback/**");
    // store A's robot 1 tries to listen to store B (from a session of its own)
    let a1_spy = wait_client(pa, &c, "robot-1.store-a.robot.piggyback");
    let (_spy, seen_by_a1) = subscribe(&a1_spy, "piggyback/store-b/**");
    let (_cmd, cmds_a1) = subscribe(&a1, "piggyback/store-a/robot-1/cmd/**");
    let (_cmd2, cmds_a2) = subscribe(&a2, "piggyback/store-a/robot-2/cmd/**");
    // robot 1's phone streams into its robot's ingest keys
    let phone = wait_client(pa, &c, "robot-1.store-a.phone.piggyback");
    let (_ing, ingest_a1) = subscribe(&a1, "piggyback/store-a/robot-1/ingest/**");
    let _q = a1
        .declare_queryable("piggyback/store-a/robot-1/status")
        .callback(|q| {
            q.reply("piggyback/store-a/robot-1/status", "a1 ok".to_string()).wait().unwrap();
        })
        .wait()
        .unwrap();
    // routers and the links between them learn the declarations: on a loaded machine a fixed
    // 3 s was not always enough (the fleet monitor missed robot 1's first put), so each robot
    // puts a warm-up until both monitors see it (for up to 60 s), and the real puts follow
    let until = Instant::now() + Duration::from_secs(60);
    for (s, key) in [
        (&a1, "piggyback/store-a/robot-1/pose"),
        (&a2, "piggyback/store-a/robot-2/map"),
        (&b1, "piggyback/store-b/robot-1/pose"),
    ] {
        let seen = |w: &Seen| w.lock().unwrap().iter().any(|(k, p)| k == key && p == "warm-up");
        while !(seen(&seen_fleet) && (key.contains("store-b") || seen(&seen_store_a)))
            && Instant::now() < until
        {
            put(s, key, "warm-up");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    std::thread::sleep(Duration::from_secs(1));
    for w in [&seen_fleet, &seen_store_a] {
        w.lock().unwrap().retain(|(_, p)| p != "warm-up");
    }

    put(&a1, "piggyback/store-a/robot-1/pose", "a1 own");
    put(&a1, "piggyback/store-b/robot-1/pose", "a1 as b1");
    put(&a1, "piggyback/store-a/robot-2/pose", "a1 as a2");
    put(&b1, "piggyback/store-b/robot-1/pose", "b1 own");
    put(&a2, "piggyback/store-a/robot-2/map", "a2 own");
    // a monitor commands a robot, and may not forge its data
    put(&monitor_put, "piggyback/store-a/robot-1/cmd/end", "stop, please");
    put(&monitor_put, "piggyback/store-a/robot-2/pose", "monitor as a2");
    put(&phone, "piggyback/store-a/robot-1/ingest/imu", "phone imu");
    put(&phone, "piggyback/store-a/robot-1/pose", "phone as a1");
    put(&phone, "piggyback/store-a/robot-2/ingest/imu", "phone into a2");
    // the queryable's declaration crosses two routers; on a loaded machine (this file's other
    // tests run a daemon and three routers beside it) the 3 s above were not enough (no reply
    // at all), so ask again until it answers, for up to 60 s
    let ask = || -> Vec<String> {
        monitor
            .get("piggyback/*/*/status")
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap()
            .iter()
            .filter_map(|r| r.into_result().ok())
            .map(|s| String::from_utf8_lossy(&s.payload().to_bytes()).to_string())
            .collect()
    };
    let until = Instant::now() + Duration::from_secs(60);
    let mut replies = ask();
    while replies.is_empty() && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(500));
        replies = ask();
    }
    std::thread::sleep(Duration::from_secs(2));

    let payloads =
        |s: &Seen| -> Vec<String> { s.lock().unwrap().iter().map(|(_, p)| p.clone()).collect() };
    let fleet = payloads(&seen_fleet);
    for ok in ["a1 own", "b1 own", "a2 own"] {
        assert!(
            fleet.contains(&ok.to_string()),
            "the monitor on the fleet router misses {ok:?}: {fleet:?}"
        );
    }
    assert_eq!(payloads(&ingest_a1), vec!["phone imu".to_string()]);
    for forged in ["a1 as b1", "a1 as a2", "monitor as a2", "phone as a1", "phone into a2"] {
        assert!(!fleet.contains(&forged.to_string()), "{forged:?} got through: {fleet:?}");
        let store = payloads(&seen_store_a);
        assert!(!store.contains(&forged.to_string()), "{forged:?} reached store A: {store:?}");
    }
    assert!(payloads(&seen_store_a).contains(&"a1 own".to_string()));
    // a store-A robot sees nothing of store B
    assert!(seen_by_a1.lock().unwrap().is_empty(), "{:?}", seen_by_a1.lock().unwrap());
    // the command reached its robot only (its subscription crosses two routers: on a loaded
    // machine the 3 s above were once not enough, so the command is put again until it arrives,
    // for up to 20 s)
    let until = Instant::now() + Duration::from_secs(20);
    while payloads(&cmds_a1).is_empty() && Instant::now() < until {
        put(&monitor_put, "piggyback/store-a/robot-1/cmd/end", "stop, please");
        std::thread::sleep(Duration::from_millis(500));
    }
    let cmds = payloads(&cmds_a1);
    assert!(!cmds.is_empty() && cmds.iter().all(|c| c == "stop, please"), "{cmds:?}");
    assert!(cmds_a2.lock().unwrap().is_empty());
    // the monitor's query was answered through both routers
    assert_eq!(replies, vec!["a1 ok".to_string()]);

    // no certificate, or one of another CA: no connection at all
    assert!(client(pa, &c, None).is_err(), "a client without a certificate connected");
    assert!(
        client_of(pa, &c, &other, Some("robot-1.store-a.robot.piggyback")).is_err(),
        "a certificate of another CA connected"
    );
    drop(routers);
}

/// `deploy/piggyback.toml`, with the install's paths pointing into a temporary tree as
/// `deploy/install.sh` fills them, passes `config check` (what the unit's ExecCondition runs).
#[test]
fn the_deploy_config_passes_config_check_once_installed() {
    let dir = tempfile::tempdir().unwrap();
    let etc = dir.path().join("etc");
    let var = dir.path().join("var");
    std::fs::create_dir_all(&etc).unwrap();
    std::fs::create_dir_all(&var).unwrap();
    std::fs::write(etc.join("robot.token"), "0123456789abcdef0123456789abcdef\n").unwrap();
    std::fs::write(etc.join("captioner.key"), "sk-test\n").unwrap();
    std::fs::write(etc.join("robot.json5"), "{}\n").unwrap();
    let models = root().join("models");
    let text = std::fs::read_to_string(root().join("deploy/piggyback.toml"))
        .unwrap()
        .replace(
            "/usr/local/share/piggyback/models/depth_anything_v2_metric_indoor_vits.onnx",
            &models.join("test/depth-tiny.onnx").display().to_string(),
        )
        .replace("/usr/local/share/piggyback/models", &models.display().to_string())
        .replace("/etc/piggyback", &etc.display().to_string())
        .replace("/var/lib/piggyback", &var.display().to_string());
    let cfg = dir.path().join("piggyback.toml");
    std::fs::write(&cfg, text).unwrap();
    let o = Command::new(BIN).args(["config", "check"]).arg(&cfg).output().unwrap();
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    // and the router configs make a zenoh config zenoh accepts
    let c = dir.path().join("certs");
    certs(&c, &["store-12.router.piggyback", "fleet.router.piggyback"]);
    for name in ["store", "fleet"] {
        let text = std::fs::read_to_string(root().join(format!("deploy/router/{name}.toml")))
            .unwrap()
            .replace("/etc/piggyback/certs", &c.display().to_string());
        let p = dir.path().join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        let o = Command::new(BIN).args(["router", "--print", "--config"]).arg(&p).output().unwrap();
        assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
        let z: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(z["access_control"]["default_permission"], "deny");
        assert_eq!(z["transport"]["link"]["tls"]["enable_mtls"], true);
    }
}

/// The reconnection test's daemon config: the default pipeline on the demo at 3× real time,
/// a TLS client of the store router on `port`.
fn reconnect_config(dir: &Path, c: &Path, port: u16) -> (std::path::PathBuf, std::path::PathBuf) {
    robot_config(dir, c, port, "r1", "reconnect")
}

/// A native zenoh config of TLS with `name`'s certificate from `c`.
fn tls_json5(path: &Path, c: &Path, name: &str) {
    std::fs::write(
        path,
        format!(
            "{{ transport: {{ link: {{ tls: {{ root_ca_certificate: \"{c}/ca.pem\", connect_certificate: \"{c}/{name}.pem\", connect_private_key: \"{c}/{name}-key.pem\", enable_mtls: true }} }} }} }}",
            c = c.display()
        ),
    )
    .unwrap();
}

/// Robot `robot` of store A: the default pipeline on the demo at 3× real time, a TLS client
/// of the store router on `port`.
fn robot_config(
    dir: &Path,
    c: &Path,
    port: u16,
    robot: &str,
    tag: &str,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let z5 = dir.join("robot.json5");
    tls_json5(&z5, c, &format!("{robot}.store-a.robot.piggyback"));
    let default = std::fs::read_to_string(root().join("config/default.toml")).unwrap();
    let stages = &default[default.find("[[stages]]").unwrap()..];
    let stages = stages
        .replace("\"models/", &format!("\"{}/models/", root().display()))
        .replace("\"out/", &format!("\"{}/out/", dir.display()));
    let cfg =
        write_config_with(dir, tag, &root().join("data/demo.mcap"), "3", None, 20000, &stages);
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "[fleet]\nenabled = false",
        &format!(
            "[fleet]\nenabled = true\nmode = \"client\"\nlisten = []\nconnect = [\"tls/localhost:{port}\"]\nzenoh_config = \"{}\"",
            z5.display()
        ),
    );
    let text = text.replace(
        "[daemon]\nstore = \"test-store\"\nrobot = \"r1\"",
        &format!("[daemon]\nstore = \"store-a\"\nrobot = \"{robot}\""),
    );
    std::fs::write(&cfg, text).unwrap();
    (cfg, z5)
}

/// Store A's router for robot r1 and the monitor `ops`, on a port it may be restarted on:
/// the certificates' folder, the port and the router's config body.
fn store_a_with_r1(dir: &Path) -> (std::path::PathBuf, u16, String) {
    let c = dir.join("certs");
    certs(&c, &["store-a.router.piggyback", "r1.store-a.robot.piggyback", "ops.monitor.piggyback"]);
    let port = reusable_port();
    let body = format!(
        "role = \"store\"\nstore = \"store-a\"\nrobots = [\"r1\"]\nmonitors = [\"ops\"]\nlisten = [\"tls/127.0.0.1:{port}\"]\nstorage = \"{}\"",
        dir.join("router.redb").display()
    );
    (c, port, body)
}

/// The daemon as a TLS client of its store router, the router stopped for 10 s while the run
/// goes (from just before it starts), then started again: the daemon runs and records through,
/// and the monitor on the router gets every run event and the final, loop-closed map. Then the
/// robot is offline: `piggyback query` gets its map from the router's store, also after the
/// router restarted.
#[test]
fn the_daemon_rides_out_its_router_restarting_and_its_map_outlives_it() {
    use prost::Message;
    let dir = tempfile::tempdir().unwrap();
    let (c, port, body) = store_a_with_r1(dir.path());
    // the robot's box boots before its store's router: the daemon starts without it
    let mut r = Routers(Vec::new());
    let (cfg, _z5) = reconnect_config(dir.path(), &c, port);
    let mut daemon = spawn_daemon(&cfg, dir.path());
    std::thread::sleep(Duration::from_millis(1500));
    r.0.push(router(dir.path(), &c, "store-a", &body));
    let monitor = wait_client(port, &c, "ops.monitor.piggyback");
    let (_sub, seen) = {
        let seen: SeenBytes = Default::default();
        let w = seen.clone();
        let sub = monitor
            .declare_subscriber("piggyback/store-a/r1/**")
            .callback(move |m| {
                w.lock().unwrap().push((m.key_expr().to_string(), m.payload().to_bytes().to_vec()))
            })
            .wait()
            .unwrap();
        (sub, seen)
    };
    // the daemon is connected when its status reaches the monitor
    let until = Instant::now() + Duration::from_secs(60);
    while !seen.lock().unwrap().iter().any(|(k, _)| k.ends_with("/status")) {
        assert!(Instant::now() < until, "no status from the daemon");
        std::thread::sleep(Duration::from_millis(50));
    }
    // the router goes away before the run starts (the demo rests 14 s on its dock: 4.7 s here)
    for ch in &mut r.0 {
        let _ = ch.kill();
        let _ = ch.wait();
    }
    r.0.clear();
    let before = seen.lock().unwrap().len();
    std::thread::sleep(Duration::from_secs(10));
    r.0.push(router(dir.path(), &c, "store-a", &body));
    let st = wait_exit(&mut daemon, Duration::from_secs(240));
    assert!(st.success(), "{st}");
    std::thread::sleep(Duration::from_secs(2));
    let seen = seen.lock().unwrap();
    assert!(seen.len() > before, "nothing arrived after the router came back");
    let events: Vec<pb::RunEvent> = seen
        .iter()
        .filter(|(k, _)| k.ends_with("/event"))
        .filter_map(|(_, b)| pb::RunEvent::decode(b.as_slice()).ok())
        .collect();
    let kinds: Vec<_> = events.iter().map(|e| e.kind()).collect();
    assert!(kinds.contains(&pb::run_event::Kind::Started), "{kinds:?}");
    assert!(kinds.iter().any(|k| *k != pb::run_event::Kind::Started), "no end event: {kinds:?}");
    let maps: Vec<pb::ObjectMap> = seen
        .iter()
        .filter(|(k, _)| k.ends_with("/map"))
        .filter_map(|(_, b)| pb::ObjectMap::decode(b.as_slice()).ok())
        .collect();
    assert!(
        maps.iter().any(|m| m.refined && !m.items.is_empty()),
        "{} maps, none refined",
        maps.len()
    );
    // nothing recorded was lost: every IMU sample of the demo is in the recording
    let rec = dir.path().join("rec.mcap");
    assert_eq!(
        recorded(&rec, names::IMU.mcap),
        recorded(&root().join("data/demo.mcap"), names::IMU.mcap)
    );
    assert!(recorded(&rec, names::TRAJECTORY_REFINED.mcap) >= 1);
    let item = maps.iter().rev().find(|m| m.refined).unwrap().items[0].name.clone();
    // the run's loop-closure report reached the monitor
    let reports: Vec<pb::ClosureReport> = seen
        .iter()
        .filter(|(k, _)| k.ends_with("/closure"))
        .filter_map(|(_, b)| pb::ClosureReport::decode(b.as_slice()).ok())
        .collect();
    assert_eq!(reports.iter().map(|r| r.decision.as_str()).collect::<Vec<_>>(), ["closed"]);
    drop(seen);

    // the robot is offline now: its map comes from the router's store, before and after the
    // router restarts
    let mz5 = dir.path().join("monitor.json5");
    tls_json5(&mz5, &c, "ops.monitor.piggyback");
    let ask = || -> Vec<serde_json::Value> {
        let o = Command::new(BIN)
            .args(["query", &item, "--json", "--connect", &format!("tls/localhost:{port}")])
            .arg("--zenoh-config")
            .arg(&mz5)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let m = ask();
    assert!(!m.is_empty(), "no stored match for {item:?}");
    assert_eq!(m[0]["robot"], "r1");
    assert_eq!(m[0]["stored"], true, "{:?}", m[0]);
    assert_eq!(m[0]["refined"], true);
    // the store map's answer too (the demo config's store-map stage), and first
    assert_eq!(m[0]["store_map"]["runs"], 1, "{:?}", m[0]);
    assert!(m.iter().any(|x| x["store_map"].is_null()), "{m:?}");
    // and `piggyback monitor` shows its last loop closure, from the router's store
    let o = Command::new(BIN)
        .args(["monitor", "--once", "--json", "--connect", &format!("tls/localhost:{port}")])
        .arg("--zenoh-config")
        .arg(&mz5)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let robots: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).unwrap();
    let r1 = robots.iter().find(|v| v["robot"] == "r1").unwrap();
    let closure = r1["closure"].as_str().unwrap();
    assert!(closure.contains(" closed: position test: "), "{r1:#}");
    for ch in &mut r.0 {
        let _ = ch.kill();
        let _ = ch.wait();
    }
    r.0.clear();
    r.0.push(router(dir.path(), &c, "store-a", &body));
    std::thread::sleep(Duration::from_secs(2));
    let again = ask();
    assert_eq!(again.len(), m.len(), "the store lost matches over a router restart");
    assert_eq!(again[0]["stored"], true);
    assert_eq!(again[0]["store_map"], m[0]["store_map"], "the store map over a router restart");
}

/// Issue 28, faults on purpose: the store router flapping — up 10 s, killed, down 10 s,
/// started again, over and over — while the demo runs at 3×. The daemon runs and records
/// through (every IMU sample, no stage restarted, exit 0), and after every return of the router
/// the monitor gets the robot's live poses again within 8 s (both sessions reconnect each
/// time).
#[test]
fn the_daemon_rides_out_its_store_router_flapping_every_10_s() {
    let dir = tempfile::tempdir().unwrap();
    let (c, port, body) = store_a_with_r1(dir.path());
    let mut r = Routers(vec![router(dir.path(), &c, "store-a", &body)]);
    let (cfg, _z5) = robot_config(dir.path(), &c, port, "r1", "flap");
    let monitor = wait_client(port, &c, "ops.monitor.piggyback");
    let poses: Arc<Mutex<Vec<Instant>>> = Default::default();
    let w = poses.clone();
    let _sub = monitor
        .declare_subscriber("piggyback/store-a/r1/pose")
        .callback(move |_| w.lock().unwrap().push(Instant::now()))
        .wait()
        .unwrap();
    let mut daemon = spawn_daemon(&cfg, dir.path());
    let until = Instant::now() + Duration::from_secs(60);
    while poses.lock().unwrap().is_empty() {
        assert!(Instant::now() < until, "no pose from the daemon");
        std::thread::sleep(Duration::from_millis(50));
    }
    // (when the router came back, when it went again)
    let mut ups: Vec<(Instant, Instant)> = Vec::new();
    let mut up = Instant::now();
    let sleep_unless_exited = |d: &mut Child, s: u64| {
        let end = Instant::now() + Duration::from_secs(s);
        while Instant::now() < end {
            if d.try_wait().unwrap().is_some() {
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        true
    };
    loop {
        let alive = sleep_unless_exited(&mut daemon, 10);
        for ch in &mut r.0 {
            let _ = ch.kill();
            let _ = ch.wait();
        }
        r.0.clear();
        ups.push((up, Instant::now()));
        if !alive || !sleep_unless_exited(&mut daemon, 10) {
            break;
        }
        r.0.push(router(dir.path(), &c, "store-a", &body));
        up = Instant::now();
    }
    let st = wait_exit(&mut daemon, Duration::from_secs(240));
    assert!(st.success(), "{st}");
    assert!(ups.len() >= 3, "the router went {} times during the run", ups.len());
    let poses = poses.lock().unwrap();
    // every whole up period after the first: poses again within 8 s of the router's return
    for (k, (from, to)) in ups.iter().enumerate().skip(1) {
        if *to < *from + Duration::from_secs(9) {
            continue; // the daemon ended within it
        }
        let back = poses.iter().find(|t| *t > from).map(|t| t.duration_since(*from));
        assert!(
            back.is_some_and(|b| b < Duration::from_secs(8) && *from + b < *to),
            "up period {k}: poses again after {back:?}"
        );
    }
    // nothing recorded was lost, no stage restarted
    let rec = dir.path().join("rec.mcap");
    assert_eq!(
        recorded(&rec, names::IMU.mcap),
        recorded(&root().join("data/demo.mcap"), names::IMU.mcap)
    );
    let status: Vec<pb::DaemonStatus> = decoded(&rec, names::STATUS.mcap);
    let last = status.last().unwrap();
    assert!(last.stages.iter().all(|s| s.restarts == 0), "{:?}", last.stages);
}

/// Issue 30, day one in a store: robot 1 of store A runs the demo through its store router;
/// an operator on the fleet router sees it live with the project's own tools, through both
/// routers with certificates — `monitor --once --json` shows the open run with its distance
/// and pose from the robot itself, a `view` client gets its live poses, and once the run has
/// ended (the daemon serving on, `exit_at_end = false`) `query ketchup` finds the robot's
/// map by one word, answered by the robot, not a router's store.
#[test]
fn monitor_query_and_view_see_a_running_robot_live_through_two_routers() {
    let dir = tempfile::tempdir().unwrap();
    let (_routers, c, [pf, pa, _]) = two_store_fleet(dir.path(), None);
    let (cfg, _z5) = robot_config(dir.path(), &c, pa, "robot-1", "day-one");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("shutdown_timeout = 30000", "shutdown_timeout = 30000\nexit_at_end = false");
    std::fs::write(&cfg, text).unwrap();
    let mz5 = dir.path().join("monitor.json5");
    tls_json5(&mz5, &c, "ops.monitor.piggyback");
    let fleet = format!("tls/localhost:{pf}");
    let tool = |args: &[&str]| {
        Command::new(BIN)
            .args(args)
            .args(["--connect", &fleet, "--zenoh-config"])
            .arg(&mz5)
            .output()
            .unwrap()
    };
    let daemon = Routers(vec![spawn_daemon(&cfg, dir.path())]);
    let wport = free_port();
    let view = Routers(vec![
        Command::new(BIN)
            .args(["view", "--store", "store-a", "--robot", "robot-1", "--connect", &fleet])
            .arg("--zenoh-config")
            .arg(&mz5)
            .args(["--listen", &format!("127.0.0.1:{wport}")])
            .spawn()
            .unwrap(),
    ]);
    // the monitor: the robot out on its run, live
    let robot_1 = |o: &std::process::Output| -> Option<serde_json::Value> {
        let v: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).ok()?;
        v.into_iter().find(|r| r["store"] == "store-a" && r["robot"] == "robot-1")
    };
    let until = Instant::now() + Duration::from_secs(180);
    let live = loop {
        let o = tool(&["monitor", "--once", "--json"]);
        if let Some(r) = robot_1(&o)
            && r["run_open"] == true
            && r["distance_m"].as_f64().unwrap_or(0.0) > 2.0
        {
            break r;
        }
        assert!(Instant::now() < until, "the monitor never saw the run: {o:?}");
        std::thread::sleep(Duration::from_millis(500));
    };
    assert_eq!(live["stored"], false, "{live:#}");
    assert!(live["last_pose"].is_array(), "{live:#}");
    assert!(live["stages_running"].as_u64().unwrap() >= 4, "{live:#}");
    // the view: the robot's poses, live
    let (mut ws, head) = ws_connect(wport, "foxglove.sdk.v1");
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    let channels = ws_channels(&mut ws);
    ws_subscribe(&mut ws, &channels, "/foxglove/pose", 5);
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let (op, p) = ws_frame(&mut ws);
        if op == 2 && p.first() == Some(&1) {
            assert_eq!(u32::from_le_bytes(p[1..5].try_into().unwrap()), 5);
            break;
        }
        assert!(Instant::now() < until, "no live pose in the view");
    }
    drop(ws);
    // the run ends; the robot serves on and answers for its map itself
    let until = Instant::now() + Duration::from_secs(240);
    loop {
        let o = tool(&["monitor", "--once", "--json"]);
        if let Some(r) = robot_1(&o)
            && r["run_open"] == false
            && r["closure"].as_str().is_some_and(|c| !c.is_empty())
        {
            break;
        }
        assert!(Instant::now() < until, "the run never ended: {o:?}");
        std::thread::sleep(Duration::from_secs(1));
    }
    let o = tool(&["query", "ketchup", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).unwrap();
    assert!(!m.is_empty(), "ketchup not found");
    assert!(m.iter().all(|x| x["item"].as_str().unwrap().contains("ketchup")), "{m:?}");
    assert_eq!(m[0]["robot"], "robot-1");
    assert_eq!(m[0]["stored"], false, "{:?}", m[0]);
    // nothing matched: 1; an endpoint that is not there: 4
    assert_eq!(tool(&["query", "zzyzx-nothing"]).status.code(), Some(1));
    let o = Command::new(BIN)
        .args(["query", "ketchup", "--connect", &format!("tcp/127.0.0.1:{}", free_port())])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(4), "{}", String::from_utf8_lossy(&o.stderr));
    // a TLS endpoint without the certificate: 4, with the fix
    let o = Command::new(BIN).args(["monitor", "--once", "--connect", &fleet]).output().unwrap();
    assert_eq!(o.status.code(), Some(4), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--zenoh-config"));
    // (dropping the guards kills them: a `Child` dropped alone lives on, an orphan)
    drop(view);
    drop(daemon);
}

/// A foreign client (Python `eclipse-zenoh`) with a monitor's certificate on the fleet router
/// sees the live poses of two robots in two stores through the store routers, and reads the
/// map of a robot that has stopped from the fleet router's store.
#[test]
fn a_python_monitor_sees_two_stores_and_reads_a_stopped_robots_map() {
    use prost::Message;
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (routers, c, [pf, pa, pb]) =
        two_store_fleet(dir.path(), Some(&dir.path().join("fleet.redb")));
    // robot 2 of store A maps, then stops
    let a2 = wait_client(pa, &c, "robot-2.store-a.robot.piggyback");
    // the fleet router's store and the store router's link need a moment
    std::thread::sleep(Duration::from_secs(3));
    let map = pb::ObjectMap {
        run_id: "store-a-robot-2-1".into(),
        refined: true,
        frame_id: "map".into(),
        items: vec![pb::MapItem {
            name: "oat milk".into(),
            x: 3.0,
            y: 4.0,
            observations: 5,
            ..Default::default()
        }],
        ..Default::default()
    };
    a2.put("piggyback/store-a/robot-2/map", map.encode_to_vec()).wait().unwrap();
    // and its store's map after three runs
    let store_item = |name: &str, status: &str| pb::StoreMapItem {
        name: name.into(),
        x: 3.0,
        y: 4.0,
        runs_seen: 3,
        status: status.into(),
        ..Default::default()
    };
    let store_map = pb::StoreMap {
        store: "store-a".into(),
        frame_id: "map".into(),
        runs: 3,
        items: vec![store_item("oat milk", "confirmed"), store_item("rye bread", "moved")],
        ..Default::default()
    };
    a2.put("piggyback/store-a/robot-2/store-map", store_map.encode_to_vec()).wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    a2.close().wait().unwrap();
    // two robots in two stores drive
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut drivers = Vec::new();
    for (port, name, key) in [
        (pa, "robot-1.store-a.robot.piggyback", "piggyback/store-a/robot-1/pose"),
        (pb, "robot-1.store-b.robot.piggyback", "piggyback/store-b/robot-1/pose"),
    ] {
        let s = wait_client(port, &c, name);
        let stop = stop.clone();
        drivers.push(std::thread::spawn(move || {
            let mut k = 0u64;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let p = pb::Pose2D {
                    t_ns: k,
                    x: k as f64 * 0.05,
                    frame_id: "odom".into(),
                    ..Default::default()
                };
                s.put(key, p.encode_to_vec()).wait().unwrap();
                k += 1;
                std::thread::sleep(Duration::from_millis(100));
            }
        }));
    }
    // both stores' poses reach the fleet router before the Python monitor starts its 5 s: how
    // long a store router's link takes to come up is not what this test is about (under load
    // store B's had not within the fixed 3 s above, and the monitor saw none of its poses)
    {
        let m = wait_client(pf, &c, "ops.monitor.piggyback");
        let (_sub, seen) = subscribe(&m, "piggyback/*/robot-1/pose");
        let until = Instant::now() + Duration::from_secs(60);
        let both = |s: &Seen| {
            let s = s.lock().unwrap();
            ["store-a", "store-b"].iter().all(|st| s.iter().any(|(k, _)| k.contains(st)))
        };
        while !both(&seen) {
            assert!(Instant::now() < until, "the fleet router never saw both stores' poses");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let schema = dir.path().join("piggyback.fds");
    std::fs::write(&schema, piggyback_proto::FILE_DESCRIPTOR_SET).unwrap();
    let out = Command::new(&py)
        .arg(root().join("tests/python/fleet_monitor.py"))
        .args(["--connect", &format!("tls/localhost:{pf}"), "--name", "ops.monitor.piggyback"])
        .arg("--certs")
        .arg(&c)
        .arg("--schema")
        .arg(&schema)
        .args(["--seconds", "5"])
        .output()
        .unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for d in drivers {
        d.join().unwrap();
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    for robot in ["store-a/robot-1", "store-b/robot-1"] {
        assert!(r["poses"][robot].as_u64().unwrap_or(0) >= 20, "{robot}: {r}");
    }
    let maps = r["maps"].as_array().unwrap();
    assert!(
        maps.iter().any(|m| m["key"] == "piggyback/store-a/robot-2/map"
            && m["stored"] == true
            && m["items"] == 1),
        "{r}"
    );
    // the store map, from the fleet router's store, with only the item asked for
    let sm = r["store_maps"].as_array().unwrap();
    assert!(
        sm.iter().any(|m| m["key"] == "piggyback/store-a/robot-2/store-map"
            && m["stored"] == true
            && m["runs"] == 3
            && m["items"] == serde_json::json!([{"name": "oat milk", "status": "confirmed", "runs_seen": 3}])),
        "{r}"
    );
    drop(routers);
}

/// Reads one WebSocket frame (server frames are not masked): (opcode, payload).
fn ws_frame(s: &mut std::net::TcpStream) -> (u8, Vec<u8>) {
    use std::io::Read;
    let mut h = [0u8; 2];
    s.read_exact(&mut h).unwrap();
    let mut len = u64::from(h[1] & 0x7f);
    if len == 126 {
        let mut b = [0u8; 2];
        s.read_exact(&mut b).unwrap();
        len = u64::from(u16::from_be_bytes(b));
    } else if len == 127 {
        let mut b = [0u8; 8];
        s.read_exact(&mut b).unwrap();
        len = u64::from_be_bytes(b);
    }
    let mut p = vec![0u8; len as usize];
    s.read_exact(&mut p).unwrap();
    (h[0] & 0x0f, p)
}

/// A WebSocket client of the view offering `protocol`: the stream and the answer's head.
fn ws_connect(wport: u16, protocol: &str) -> (std::net::TcpStream, String) {
    use std::io::{Read, Write};
    let until = Instant::now() + Duration::from_secs(30);
    let mut ws = loop {
        match std::net::TcpStream::connect(("127.0.0.1", wport)) {
            Ok(s) => break s,
            Err(_) if Instant::now() < until => std::thread::sleep(Duration::from_millis(100)),
            Err(e) => panic!("the view does not listen: {e}"),
        }
    };
    ws.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    ws.write_all(
        format!(
            "GET / HTTP/1.1\r\nHost: 127.0.0.1:{wport}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {protocol}\r\n\r\n"
        )
        .as_bytes(),
    )
    .unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        ws.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    (ws, String::from_utf8_lossy(&head).to_string())
}

/// The channels the view advertises first (after its serverInfo).
fn ws_channels(ws: &mut std::net::TcpStream) -> Vec<serde_json::Value> {
    let mut channels: Vec<serde_json::Value> = Vec::new();
    for _ in 0..4 {
        let (op, p) = ws_frame(ws);
        if op != 1 {
            continue;
        }
        let j: serde_json::Value = serde_json::from_slice(&p).unwrap();
        if j["op"] == "advertise" {
            channels.extend(j["channels"].as_array().unwrap().iter().cloned());
        }
        if channels.len() >= 5 {
            break;
        }
    }
    channels
}

/// Subscribes `id` to `topic` (a client frame is masked); the channel's id.
fn ws_subscribe(
    ws: &mut std::net::TcpStream,
    channels: &[serde_json::Value],
    topic: &str,
    id: u32,
) {
    use std::io::Write;
    let ch = channels.iter().find(|c| c["topic"] == topic).unwrap()["id"].as_u64().unwrap();
    let msg =
        format!("{{\"op\":\"subscribe\",\"subscriptions\":[{{\"id\":{id},\"channelId\":{ch}}}]}}");
    let mask = [1u8, 2, 3, 4];
    let mut f = vec![0x81, 0x80 | msg.len() as u8];
    f.extend_from_slice(&mask);
    f.extend(msg.bytes().enumerate().map(|(i, c)| c ^ mask[i % 4]));
    ws.write_all(&f).unwrap();
}

/// The next message-data frame on `ws` within `within` (put `again` meanwhile, if any): its
/// subscription id and the SceneUpdate in it.
fn ws_scene(
    ws: &mut std::net::TcpStream,
    within: Duration,
    mut again: impl FnMut(),
) -> (u32, foxglove::messages::SceneUpdate) {
    use prost::Message;
    let until = Instant::now() + within;
    let data = loop {
        again();
        let (op, p) = ws_frame(ws);
        if op == 2 && p.first() == Some(&1) {
            break p;
        }
        assert!(Instant::now() < until, "no map message");
    };
    let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
    (sub, foxglove::messages::SceneUpdate::decode(&data[13..]).unwrap())
}

/// `piggyback view`: a Foxglove client (the WebSocket protocol, by hand) connects, sees the
/// robot's channels advertised, subscribes to the map and receives the robot's map live. A
/// client that joins later, offering only the protocol's former name as Lichtblick does, is
/// answered in that name and gets the latest map at once, with no new one put.
#[test]
fn a_robot_live_in_foxglove_through_the_view() {
    use prost::Message;
    let zport = free_port();
    let wport = free_port();
    // the "robot": a zenoh peer listening on loopback
    let mut zc = zenoh::Config::default();
    zc.insert_json5("mode", "\"peer\"").unwrap();
    zc.insert_json5("listen/endpoints", &format!("[\"tcp/127.0.0.1:{zport}\"]")).unwrap();
    zc.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let robot = zenoh::open(zc).wait().unwrap();
    let view = Routers(vec![
        Command::new(BIN)
            .args([
                "view",
                "--store",
                "s1",
                "--robot",
                "r1",
                "--connect",
                &format!("tcp/127.0.0.1:{zport}"),
            ])
            .args(["--listen", &format!("127.0.0.1:{wport}")])
            .spawn()
            .unwrap(),
    ]);
    let (mut ws, head) = ws_connect(wport, "foxglove.sdk.v1");
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    let channels = ws_channels(&mut ws);
    let topics: Vec<&str> = channels.iter().filter_map(|c| c["topic"].as_str()).collect();
    for t in ["/foxglove/pose", "/tf", "/foxglove/trajectory", "/foxglove/map"] {
        assert!(topics.contains(&t), "{t} not advertised: {topics:?}");
    }
    ws_subscribe(&mut ws, &channels, "/foxglove/map", 7);
    std::thread::sleep(Duration::from_millis(500));
    let map = pb::ObjectMap {
        run_id: "s1-r1-1".into(),
        t_ns: 1_700_000_000_000_000_000,
        frame_id: "map".into(),
        refined: true,
        items: vec![pb::MapItem {
            name: "oat milk".into(),
            x: 2.0,
            y: 1.0,
            observations: 4,
            ..Default::default()
        }],
        ..Default::default()
    };
    // the robot's map arrives live as a SceneUpdate on the subscription
    let (sub, scene) = ws_scene(&mut ws, Duration::from_secs(10), || {
        robot.put("piggyback/s1/r1/map", map.encode_to_vec()).wait().unwrap()
    });
    assert_eq!(sub, 7, "subscription id");
    let has_item = |s: &foxglove::messages::SceneUpdate| {
        s.entities.iter().any(|e| e.texts.iter().any(|t| t.text.contains("oat milk")))
    };
    assert!(has_item(&scene), "{scene:?}");
    // a late joiner speaking foxglove.websocket.v1: the map without a new put
    let (mut late, head) = ws_connect(wport, "foxglove.websocket.v1");
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    assert!(
        head.to_ascii_lowercase().contains("sec-websocket-protocol: foxglove.websocket.v1\r\n"),
        "{head}"
    );
    let channels = ws_channels(&mut late);
    ws_subscribe(&mut late, &channels, "/foxglove/map", 3);
    let (sub, scene) = ws_scene(&mut late, Duration::from_secs(10), || {});
    assert_eq!(sub, 3, "subscription id");
    assert!(has_item(&scene), "{scene:?}");
    drop(view); // the guard kills it (a `Child` dropped alone lives on)
}

/// Issue 26: two robots of one store share one store map at the store's router
/// (`store_map = "FILE"`): the second robot's dock is elsewhere (its map turned 90° and 8 m
/// away), its run is aligned by the products and merged; a monitor reads the shared map with an
/// item query, also after the router restarted (kept in its file).
#[test]
fn two_robots_of_a_store_share_its_map_at_the_router_which_keeps_it() {
    use prost::Message;
    let dir = tempfile::tempdir().unwrap();
    let c = dir.path().join("certs");
    certs(
        &c,
        &[
            "store-a.router.piggyback",
            "r1.store-a.robot.piggyback",
            "r2.store-a.robot.piggyback",
            "ops.monitor.piggyback",
        ],
    );
    let port = reusable_port();
    let body = format!(
        "role = \"store\"\nstore = \"store-a\"\nrobots = [\"r1\", \"r2\"]\nmonitors = [\"ops\"]\nlisten = [\"tls/127.0.0.1:{port}\"]\nstore_map = \"{}\"",
        dir.path().join("shared.redb").display()
    );
    let mut routers = Routers(vec![router(dir.path(), &c, "store-a", &body)]);
    // 30 products on three shelf lines, in each robot's own dock frame
    let map = |robot: &str, yaw: f64, tx: f64, ty: f64| {
        let (s, co) = yaw.sin_cos();
        let items = (0..30)
            .map(|k| {
                let (x, y) = (1.0 + 1.5 * (k % 10) as f64, 2.0 + 3.0 * (k / 10) as f64);
                // the robot's frame: the store's moved by the inverse of (yaw, tx, ty)
                let (dx, dy) = (x - tx, y - ty);
                pb::MapItem {
                    name: format!("product {k}"),
                    x: co * dx + s * dy,
                    y: -s * dx + co * dy,
                    spread_m: 0.1,
                    observations: 4,
                    ..Default::default()
                }
            })
            .collect();
        pb::ObjectMap {
            run_id: format!("store-a-{robot}-1"),
            t_ns: 1_000,
            refined: true,
            frame_id: "map".into(),
            items,
            ..Default::default()
        }
    };
    let monitor = wait_client(port, &c, "ops.monitor.piggyback");
    // the shared map ("": all of it, else the items matching)
    let shared = |item: &str| -> Option<pb::StoreMap> {
        let q = if item.is_empty() { String::new() } else { format!("?item={item}") };
        let replies = monitor
            .get(format!("piggyback/store-a/router/store-map{q}"))
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        let r = replies.recv().ok()?;
        pb::StoreMap::decode(r.result().ok()?.payload().to_bytes().as_ref()).ok()
    };
    for (robot, yaw, tx, ty) in
        [("r1", 0.0, 0.0, 0.0), ("r2", std::f64::consts::FRAC_PI_2, 8.0, 3.0)]
    {
        let s = wait_client(port, &c, &format!("{robot}.store-a.robot.piggyback"));
        std::thread::sleep(Duration::from_millis(500));
        let m = map(robot, yaw, tx, ty);
        s.put(format!("piggyback/store-a/{robot}/map"), m.encode_to_vec()).wait().unwrap();
        let until = Instant::now() + Duration::from_secs(30);
        let want = if robot == "r1" { 1 } else { 2 };
        while shared("").is_none_or(|m| m.runs < want) {
            assert!(Instant::now() < until, "the router never merged {robot}'s run");
            std::thread::sleep(Duration::from_millis(100));
        }
        s.close().wait().unwrap();
    }
    let all = shared("").unwrap();
    assert_eq!((all.runs, all.kept_apart, all.items.len()), (2, 0, 30), "{all:?}");
    // a store manager's export of it, from the fleet
    let mz5 = dir.path().join("monitor.json5");
    tls_json5(&mz5, &c, "ops.monitor.piggyback");
    let out = dir.path().join("exports");
    let o = Command::new(BIN)
        .args(["store-map", "export", "--store", "store-a", "--connect"])
        .arg(format!("tls/localhost:{port}"))
        .arg("--zenoh-config")
        .arg(&mz5)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let geo: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("store-a.router.geojson")).unwrap())
            .unwrap();
    assert_eq!(geo["features"].as_array().unwrap().len(), 30);
    assert!(out.join("store-a.router.csv").exists() && out.join("store-a.router.png").exists());
    assert!(all.items.iter().all(|i| i.status == "confirmed" && i.runs_seen == 2), "{all:?}");
    // in the first robot's dock frame
    let p7 = shared("product 7").unwrap();
    assert_eq!(p7.items.len(), 1, "{p7:?}");
    assert!((p7.items[0].x - 11.5).abs() < 0.05 && (p7.items[0].y - 2.0).abs() < 0.05, "{p7:?}");
    // the router restarts: the shared map is kept
    for ch in &mut routers.0 {
        let _ = ch.kill();
        let _ = ch.wait();
    }
    routers.0.clear();
    routers.0.push(router(dir.path(), &c, "store-a", &body));
    let until = Instant::now() + Duration::from_secs(30);
    let again = loop {
        if let Some(m) = shared("") {
            break m;
        }
        assert!(Instant::now() < until, "no shared map after the router restarted");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!((again.runs, again.items.len()), (2, 30));
}
