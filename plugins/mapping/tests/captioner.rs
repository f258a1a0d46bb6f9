//! The captioner against a chat-completions server on 127.0.0.1 that each test starts and
//! scripts: a 429 with `Retry-After`, 500s, a timeout, malformed JSON, an empty answer, a server
//! down at first, a restart with a non-empty queue. No capture is lost: each is answered (names,
//! or its error, stored in `done/` or `failed/`), and an answered capture is not asked again.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use piggyback_mapping::captioner::{
    Captioner, CaptionerConfig, StoredAnswer, base64, parse_answer,
};
use piggyback_mapping::perception::{Answer, CaptureInput, NamedItem, Namer};
use piggyback_proto::pb;

/// One scripted reply.
#[derive(Clone)]
enum Reply {
    Status {
        code: u16,
        headers: Vec<(String, String)>,
        body: String,
    },
    /// Answer after this long (past the client's timeout).
    Late(Duration, Box<Reply>),
}

fn ok_with(content: &str) -> Reply {
    let body =
        serde_json::json!({"choices": [{"message": {"role": "assistant", "content": content}}]});
    Reply::Status { code: 200, headers: vec![], body: body.to_string() }
}

fn items_json() -> String {
    r#"{"items": [{"name": "Oat Milk", "box": [10, 20, 60, 90]}, {"name": "rice"}]}"#.to_string()
}

struct Server {
    addr: SocketAddr,
    /// The requests seen: (headers, body).
    seen: Arc<Mutex<Vec<(String, String)>>>,
}

/// A server on 127.0.0.1 answering `script` in turn, then `ok_with(items_json())`.
fn serve(script: Vec<Reply>, listener: Option<TcpListener>) -> Server {
    let l = listener.unwrap_or_else(|| TcpListener::bind("127.0.0.1:0").unwrap());
    let addr = l.local_addr().unwrap();
    let seen = Arc::new(Mutex::new(Vec::new()));
    let s2 = seen.clone();
    let script = Arc::new(Mutex::new(script));
    std::thread::spawn(move || {
        for conn in l.incoming() {
            let Ok(conn) = conn else { continue };
            let (s2, script) = (s2.clone(), script.clone());
            std::thread::spawn(move || handle(conn, &s2, &script));
        }
    });
    Server { addr, seen }
}

fn handle(conn: TcpStream, seen: &Mutex<Vec<(String, String)>>, script: &Mutex<Vec<Reply>>) {
    let mut r = BufReader::new(conn.try_clone().unwrap());
    loop {
        let mut head = String::new();
        let mut len = 0usize;
        loop {
            let mut line = String::new();
            if r.read_line(&mut line).unwrap_or(0) == 0 {
                return;
            }
            if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                len = v.trim().parse().unwrap_or(0);
            }
            if line == "\r\n" {
                break;
            }
            head.push_str(&line);
        }
        let mut body = vec![0u8; len];
        r.read_exact(&mut body).unwrap();
        seen.lock().unwrap().push((head, String::from_utf8_lossy(&body).into_owned()));
        let reply = {
            let mut s = script.lock().unwrap();
            if s.is_empty() { ok_with(&items_json()) } else { s.remove(0) }
        };
        let mut reply = reply;
        if let Reply::Late(d, inner) = reply {
            std::thread::sleep(d);
            reply = *inner;
        }
        let Reply::Status { code, headers, body } = reply else { return };
        let mut w = conn.try_clone().unwrap();
        let mut text = format!(
            "HTTP/1.1 {code} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\n",
            body.len()
        );
        for (k, v) in headers {
            text.push_str(&format!("{k}: {v}\r\n"));
        }
        text.push_str("\r\n");
        text.push_str(&body);
        if w.write_all(text.as_bytes()).is_err() {
            return;
        }
    }
}

fn config(dir: &Path, addr: SocketAddr) -> CaptionerConfig {
    std::fs::create_dir_all(dir.join("images/run")).unwrap();
    std::fs::write(dir.join("images/run/a.jpg"), b"\xff\xd8 a jpeg").unwrap();
    CaptionerConfig {
        endpoint: format!("http://{addr}/v1/chat/completions"),
        model: "test-model".into(),
        api_key_env: Some("PIGGYBACK_TEST_CAPTIONER_KEY".into()),
        connect_timeout_s: 0.5,
        timeout_s: 0.5,
        backoff_initial_s: 0.05,
        backoff_max_s: 0.2,
        queue_dir: dir.join("queue"),
        images_dir: dir.join("images"),
        ..CaptionerConfig::default()
    }
}

fn capture(id: u64) -> pb::Capture {
    pb::Capture { id, run_id: "run".into(), image: "run/a.jpg".into(), ..Default::default() }
}

fn submit(c: &mut Captioner, ids: &[u64]) {
    let caps: Vec<pb::Capture> = ids.iter().map(|&i| capture(i)).collect();
    let inputs: Vec<CaptureInput<'_>> =
        caps.iter().map(|c| CaptureInput { capture: c, image: None, frame: None }).collect();
    c.submit(&inputs);
}

/// Polls until `n` answers came (or 30 s).
fn answers(c: &mut Captioner, n: usize) -> Vec<Answer<Vec<NamedItem>>> {
    let t0 = Instant::now();
    let mut out = Vec::new();
    while out.len() < n {
        out.extend(c.poll());
        assert!(t0.elapsed() < Duration::from_secs(30), "{} of {n} answers", out.len());
        std::thread::sleep(Duration::from_millis(5));
    }
    out
}

fn stored(dir: &Path, sub: &str, id: u64) -> StoredAnswer {
    let p = dir.join("queue").join(sub).join(format!("{id}.json"));
    serde_json::from_slice(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

#[test]
fn an_answer_gives_names_with_boxes_and_is_stored_with_its_capture() {
    let d = tempfile::tempdir().unwrap();
    let server = serve(vec![], None);
    // the key from a file (the environment variable is the other way; tests run in threads,
    // so they do not set it)
    std::fs::write(d.path().join("key"), "sk-test-123\n").unwrap();
    let cfg = CaptionerConfig {
        api_key_env: None,
        api_key_file: Some(d.path().join("key")),
        ..config(d.path(), server.addr)
    };
    let mut c = Captioner::new(&cfg).unwrap();
    submit(&mut c, &[1]);
    let a = answers(&mut c, 1);
    let items = a[0].result.as_ref().unwrap();
    assert_eq!(items[0].name, "Oat Milk");
    assert_eq!(items[0].bbox, Some([10, 20, 60, 90]));
    assert_eq!(items[1].bbox, None);
    assert_eq!(a[0].provenance.label(), "openai-chat:test-model");
    // the request: the model, the paper's prompt, the picture as a data URL, the key
    let seen = server.seen.lock().unwrap().clone();
    assert_eq!(seen.len(), 1);
    let (head, body) = &seen[0];
    assert!(head.to_ascii_lowercase().contains("authorization: bearer sk-test-123"), "{head}");
    let req: serde_json::Value = serde_json::from_str(body).unwrap();
    assert_eq!(req["model"], "test-model");
    assert!(req.get("response_format").is_none(), "text: none sent");
    let text = req["messages"][0]["content"][0]["text"].as_str().unwrap();
    assert!(text.starts_with(piggyback_mapping::captioner::PAPER_PROMPT), "{text}");
    let url = req["messages"][0]["content"][1]["image_url"]["url"].as_str().unwrap();
    assert_eq!(url, format!("data:image/jpeg;base64,{}", base64(b"\xff\xd8 a jpeg")));
    // stored with model, prompt and the raw response; asked again, answered from the store
    let s = stored(d.path(), "done", 1);
    assert_eq!((s.model.as_str(), s.status), ("test-model", 200));
    assert!(s.raw_response.contains("Oat Milk"));
    assert!(!d.path().join("queue/pending/1.json").exists());
    submit(&mut c, &[1]);
    assert_eq!(answers(&mut c, 1)[0].result.as_ref().unwrap().len(), 2);
    assert_eq!(server.seen.lock().unwrap().len(), 1, "not asked again");
    // json_object mode asks the server for JSON
    let d2 = tempfile::tempdir().unwrap();
    let cfg = CaptionerConfig {
        response_format: piggyback_mapping::captioner::ResponseFormat::JsonObject,
        ..config(d2.path(), server.addr)
    };
    let mut c = Captioner::new(&cfg).unwrap();
    submit(&mut c, &[1]);
    answers(&mut c, 1);
    let seen = server.seen.lock().unwrap().clone();
    let req: serde_json::Value = serde_json::from_str(&seen[1].1).unwrap();
    assert_eq!(req["response_format"]["type"], "json_object");
}

#[test]
fn a_429_with_retry_after_then_success() {
    let d = tempfile::tempdir().unwrap();
    let busy = Reply::Status {
        code: 429,
        headers: vec![("Retry-After".into(), "1".into())],
        body: "{}".into(),
    };
    let server = serve(vec![busy], None);
    let mut c = Captioner::new(&config(d.path(), server.addr)).unwrap();
    let t0 = Instant::now();
    submit(&mut c, &[2]);
    let a = answers(&mut c, 1);
    assert!(a[0].result.is_ok());
    assert!(t0.elapsed() >= Duration::from_millis(990), "Retry-After honoured: {:?}", t0.elapsed());
    assert_eq!(server.seen.lock().unwrap().len(), 2);
}

#[test]
fn a_500_twice_then_success_and_a_timeout_then_success() {
    let d = tempfile::tempdir().unwrap();
    let e500 = Reply::Status { code: 500, headers: vec![], body: "oops".into() };
    let late = Reply::Late(Duration::from_millis(1500), Box::new(ok_with(&items_json())));
    let server = serve(vec![e500.clone(), e500, ok_with(&items_json()), late], None);
    let mut c =
        Captioner::new(&CaptionerConfig { concurrency: 1, ..config(d.path(), server.addr) })
            .unwrap();
    submit(&mut c, &[3]);
    assert!(answers(&mut c, 1)[0].result.is_ok());
    assert_eq!(server.seen.lock().unwrap().len(), 3);
    // the next one times out once (0.5 s), then is answered
    submit(&mut c, &[4]);
    assert!(answers(&mut c, 1)[0].result.is_ok());
    assert_eq!(server.seen.lock().unwrap().len(), 5);
}

#[test]
fn malformed_json_fails_that_capture_and_an_empty_answer_names_nothing() {
    let d = tempfile::tempdir().unwrap();
    let bad = Reply::Status { code: 200, headers: vec![], body: "{not json".into() };
    let server = serve(vec![bad, ok_with("")], None);
    let mut c =
        Captioner::new(&CaptionerConfig { concurrency: 1, ..config(d.path(), server.addr) })
            .unwrap();
    submit(&mut c, &[5]);
    let a = answers(&mut c, 1);
    let e = a[0].result.as_ref().unwrap_err().to_string();
    assert!(e.contains("capture 5") && e.contains("not JSON"), "{e}");
    assert!(stored(d.path(), "failed", 5).raw_response.contains("{not json"));
    submit(&mut c, &[6]);
    let a = answers(&mut c, 1);
    assert!(a[0].result.as_ref().unwrap().is_empty());
    assert_eq!(stored(d.path(), "done", 6).items.len(), 0);
}

#[test]
fn a_server_down_at_first_then_up_drains_the_queue() {
    let d = tempfile::tempdir().unwrap();
    // a port nobody listens on yet
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    drop(l);
    let mut c = Captioner::new(&config(d.path(), addr)).unwrap();
    submit(&mut c, &[7, 8, 9]);
    std::thread::sleep(Duration::from_secs(2));
    assert!(c.poll().is_empty());
    assert_eq!(c.queued(), 3);
    for id in [7, 8, 9] {
        assert!(d.path().join(format!("queue/pending/{id}.json")).exists());
    }
    let _server = serve(vec![], Some(TcpListener::bind(addr).unwrap()));
    let a = answers(&mut c, 3);
    assert!(a.iter().all(|a| a.result.is_ok()));
    let mut ids: Vec<u64> = a.iter().map(|a| a.capture).collect();
    ids.sort_unstable();
    assert_eq!(ids, [7, 8, 9]);
    assert_eq!(c.queued(), 0);
}

#[test]
fn a_restart_with_a_non_empty_queue_asks_again_and_loses_nothing() {
    let d = tempfile::tempdir().unwrap();
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    drop(l);
    {
        let mut c = Captioner::new(&config(d.path(), addr)).unwrap();
        submit(&mut c, &[10, 11]);
        std::thread::sleep(Duration::from_millis(300));
    } // the daemon stops with both still queued
    assert!(d.path().join("queue/pending/10.json").exists());
    let server = serve(vec![], Some(TcpListener::bind(addr).unwrap()));
    let mut c = Captioner::new(&config(d.path(), addr)).unwrap();
    let a = answers(&mut c, 2);
    assert!(a.iter().all(|a| a.result.is_ok()));
    assert!(server.seen.lock().unwrap().len() >= 2);
    for id in [10, 11] {
        assert_eq!(stored(d.path(), "done", id).capture, id);
        assert!(!d.path().join(format!("queue/pending/{id}.json")).exists());
    }
}

#[test]
fn free_text_answers_are_split_into_names() {
    let names: Vec<String> = parse_answer(
        "The products are:\n- Oat Milk 1L\n- Basmati Rice, Dark Chocolate\n2. **Swiss Cheese**",
    )
    .into_iter()
    .map(|i| i.name)
    .collect();
    assert_eq!(names, ["Oat Milk 1L", "Basmati Rice", "Dark Chocolate", "Swiss Cheese"]);
    // JSON inside a code fence
    let fenced = format!("```json\n{}\n```", items_json());
    assert_eq!(parse_answer(&fenced).len(), 2);
}

#[test]
fn base64_of_the_rfc_4648_vectors() {
    for (i, o) in [
        ("", ""),
        ("f", "Zg=="),
        ("fo", "Zm8="),
        ("foo", "Zm9v"),
        ("foob", "Zm9vYg=="),
        ("fooba", "Zm9vYmE="),
        ("foobar", "Zm9vYmFy"),
    ] {
        assert_eq!(base64(i.as_bytes()), o);
    }
}

#[test]
fn bad_settings_are_named() {
    let d = tempfile::tempdir().unwrap();
    let addr: SocketAddr = "127.0.0.1:9".parse().unwrap();
    let e =
        Captioner::new(&CaptionerConfig { endpoint: "ftp://x".into(), ..config(d.path(), addr) })
            .err()
            .unwrap()
            .to_string();
    assert!(e.contains("captioner.endpoint"), "{e}");
    let e = Captioner::new(&CaptionerConfig { concurrency: 0, ..config(d.path(), addr) })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("captioner.concurrency"), "{e}");
    let e = Captioner::new(&CaptionerConfig {
        api_key_env: None,
        api_key_file: Some(d.path().join("nokey")),
        ..config(d.path(), addr)
    })
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("api_key_file") && e.contains("nokey"), "{e}");
}
