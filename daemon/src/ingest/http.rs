//! The HTTP push endpoint of the live source, for Sensor Logger's "HTTP Push" (an
//! off-the-shelf phone logger; format in [`super::sensorlogger`]).
//!
//! * `POST <any path>` with a push body: decoded, answered `200`. The app sends no
//!   custom headers, so the robot's token comes as `?token=…` in the push URL the operator types
//!   into the app, or as `Authorization: Bearer …` from any other client. Wrong or missing
//!   token: `401`. Malformed JSON or readings: `400` (counted as rejected; the daemon goes
//!   on). A body over `max_body_bytes`: `413`, refused from its `Content-Length` without reading
//!   it (a chunked body is read only up to the limit). When the source is behind, the request
//!   waits for it (the app holds its next batch meanwhile) rather than lose the batch.
//! * `POST <path ending in /end>`: the phone's stream ends (the input ends as at the end of a
//!   file).
//!
//! Built on `std::net` and `httparse` (hyper's request parser): one request per connection,
//! answered then closed, so a refused body is never read nor drained. At most 8 connections
//! are served at once, each dropped after 10 s of silence; chunked bodies are refused (411:
//! the app sends `Content-Length`).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sha2::{Digest, Sha256};

use super::sensorlogger::{Decoder, parse_push};
use super::{Arrival, Transport, TransportCounters};
use crate::config::HttpSection;

/// The largest request head (request line and headers) read.
const MAX_HEAD: usize = 16 * 1024;
/// Connections served at once; more wait in the listen backlog.
const MAX_CONNECTIONS: usize = 8;
/// A client silent this long mid-request is dropped.
const READ_TIMEOUT: Duration = Duration::from_secs(10);

/// Stops the server thread when dropped.
struct Guard {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Guard {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The token of `cfg.token_file` (its first line, trimmed); `None` when no file is set.
pub fn read_token(cfg: &HttpSection) -> anyhow::Result<Option<String>> {
    if cfg.token_file.as_os_str().is_empty() {
        return Ok(None);
    }
    let t = std::fs::read_to_string(&cfg.token_file)
        .map_err(|e| anyhow::anyhow!("source.http.token_file {}: {e}", cfg.token_file.display()))?;
    let t = t.lines().next().unwrap_or("").trim().to_string();
    if t.len() < 16 || !t.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        anyhow::bail!(
            "source.http.token_file {}: the token must be at least 16 letters, digits, '-' or '_' (it goes into a URL); make one with `openssl rand -hex 24`",
            cfg.token_file.display()
        );
    }
    Ok(Some(t))
}

/// Whether `given` is the token: compared as SHA-256 digests, so the time taken says nothing
/// about the token (not even its length).
fn same(given: &str, token: &str) -> bool {
    let (a, b) = (Sha256::digest(given.as_bytes()), Sha256::digest(token.as_bytes()));
    a.iter().zip(b.iter()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A parsed request head.
struct Head {
    method: String,
    path: String,
    query: String,
    authorization: Option<String>,
    content_length: Option<u64>,
    chunked: bool,
    /// Body bytes read along with the head.
    rest: Vec<u8>,
}

fn authorised(h: &Head, token: &Option<String>) -> bool {
    let Some(token) = token else { return true };
    if let Some(t) = h.authorization.as_deref().and_then(|a| a.strip_prefix("Bearer ")) {
        return same(t.trim(), token);
    }
    h.query.split('&').filter_map(|kv| kv.strip_prefix("token=")).any(|t| same(t, token))
}

fn respond(stream: &mut TcpStream, code: u16, text: &str) {
    let reason = match code {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        405 => "Method Not Allowed",
        411 => "Length Required",
        413 => "Content Too Large",
        431 => "Request Header Fields Too Large",
        _ => "Error",
    };
    let msg = format!(
        "HTTP/1.1 {code} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{text}",
        text.len()
    );
    if let Err(e) = stream.write_all(msg.as_bytes()) {
        tracing::debug!(error = %e, "ingest http: the client went away before the answer");
    }
}

/// Reads the request head (up to [`MAX_HEAD`] bytes). `Err(code)` for a head to refuse;
/// `Err(0)` for a connection closed before it sent anything.
fn read_head(stream: &mut TcpStream) -> Result<Head, u16> {
    let mut buf = Vec::with_capacity(4096);
    let mut chunk = [0u8; 4096];
    loop {
        let n = stream.read(&mut chunk).map_err(|_| 400u16)?;
        if n == 0 {
            // closed: with nothing sent, a connection probe (not answered, not counted)
            return Err(if buf.is_empty() { 0 } else { 400 });
        }
        buf.extend_from_slice(&chunk[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf) {
            Ok(httparse::Status::Complete(len)) => {
                let (path, query) = req.path.unwrap_or("/").split_once('?').map_or_else(
                    || (req.path.unwrap_or("/").to_string(), String::new()),
                    |(p, q)| (p.to_string(), q.to_string()),
                );
                let header = |name: &str| {
                    req.headers
                        .iter()
                        .find(|h| h.name.eq_ignore_ascii_case(name))
                        .map(|h| String::from_utf8_lossy(h.value).trim().to_string())
                };
                let content_length = match header("content-length") {
                    Some(v) => Some(v.parse::<u64>().map_err(|_| 400u16)?),
                    None => None,
                };
                let chunked = header("transfer-encoding")
                    .is_some_and(|v| v.to_ascii_lowercase().contains("chunked"));
                return Ok(Head {
                    method: req.method.unwrap_or("").to_string(),
                    path,
                    query,
                    authorization: header("authorization"),
                    content_length,
                    chunked,
                    rest: buf[len..].to_vec(),
                });
            }
            Ok(httparse::Status::Partial) if buf.len() < MAX_HEAD => continue,
            Ok(httparse::Status::Partial) => return Err(431),
            Err(_) => return Err(400),
        }
    }
}

/// Starts the endpoint on `cfg.listen`; returns its transport and the address it listens on.
pub fn start(
    cfg: &HttpSection,
    imu_rate_hz: f64,
    tx: SyncSender<Arrival>,
) -> anyhow::Result<(Transport, SocketAddr)> {
    let token = Arc::new(read_token(cfg)?);
    let listener = TcpListener::bind(&cfg.listen)
        .map_err(|e| anyhow::anyhow!("source.http.listen {}: cannot listen: {e}", cfg.listen))?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let counters = Arc::new(TransportCounters::default());
    let stop = Arc::new(AtomicBool::new(false));
    let (c, s) = (counters.clone(), stop.clone());
    let max = cfg.max_body_bytes;
    let has_token = token.is_some();
    // One decoder for the phone's stream; connections take turns at it.
    let decoder = Arc::new(Mutex::new(Decoder::new(cfg.platform, imu_rate_hz)));
    let open = Arc::new(AtomicUsize::new(0));
    let thread = std::thread::Builder::new().name("ingest-http".into()).spawn(move || {
        while !s.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((mut stream, _)) => {
                    if open.load(Ordering::Relaxed) >= MAX_CONNECTIONS {
                        c.reject("too many connections at once");
                        respond(&mut stream, 400, "too many connections\n");
                        continue;
                    }
                    open.fetch_add(1, Ordering::Relaxed);
                    let (token, decoder, tx, c, open) =
                        (token.clone(), decoder.clone(), tx.clone(), c.clone(), open.clone());
                    let spawned = std::thread::Builder::new()
                        .name("ingest-http-conn".into())
                        .spawn(move || {
                            let _ = stream.set_nonblocking(false);
                            let _ = stream.set_read_timeout(Some(READ_TIMEOUT));
                            let _ = stream.set_write_timeout(Some(READ_TIMEOUT));
                            handle(&mut stream, &token, max, &decoder, &tx, &c);
                            let _ = stream.shutdown(std::net::Shutdown::Both);
                            open.fetch_sub(1, Ordering::Relaxed);
                        });
                    if spawned.is_err() {
                        tracing::warn!("ingest http: cannot start a connection thread");
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => {
                    tracing::warn!(error = %e, "ingest http: accept failed");
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        }
    })?;
    tracing::info!(%addr, token = has_token, "Sensor Logger HTTP push endpoint listening");
    Ok((Transport { counters, _guard: Box::new(Guard { stop, thread: Some(thread) }) }, addr))
}

/// One request on `stream`, answered; the connection is closed after it (no body is ever read
/// past what the limit allows, nor drained).
fn handle(
    stream: &mut TcpStream,
    token: &Option<String>,
    max: u64,
    decoder: &Mutex<Decoder>,
    tx: &SyncSender<Arrival>,
    c: &TransportCounters,
) {
    let recv_ns = crate::status::wall_ns();
    let head = match read_head(stream) {
        Ok(h) => h,
        Err(0) => return,
        Err(code) => {
            c.reject("an unreadable request head");
            return respond(stream, code, "bad request\n");
        }
    };
    if head.method != "POST" {
        return respond(stream, 405, "POST a Sensor Logger push here\n");
    }
    if !authorised(&head, token) {
        c.reject("a request without this robot's token");
        return respond(
            stream,
            401,
            "missing or wrong token (?token=… or Authorization: Bearer …)\n",
        );
    }
    if head.chunked {
        c.reject("a chunked body (send Content-Length)");
        return respond(stream, 411, "send the body with Content-Length\n");
    }
    let len = head.content_length.unwrap_or(0);
    if len > max {
        c.reject(format!("a body of {len} bytes (source.http.max_body_bytes {max})"));
        return respond(stream, 413, "body too large\n");
    }
    let mut body = head.rest;
    body.truncate(len as usize);
    let left = len as usize - body.len();
    if left > 0 {
        let mut more = vec![0u8; left];
        if let Err(e) = stream.read_exact(&mut more) {
            c.reject(format!("reading a body: {e}"));
            return respond(stream, 400, "unreadable body\n");
        }
        body.extend_from_slice(&more);
    }
    let ends = head.path.trim_end_matches('/').ends_with("/end");
    let mut decoder = match decoder.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    if ends {
        let tail = decoder.finish();
        if !tail.is_empty() {
            let _ = tx.send(Arrival::Imu { batch: None, samples: tail, recv_ns, newest_ns: None });
        }
        let _ = tx.send(Arrival::End);
        return respond(stream, 200, "stream ended\n");
    }
    let (id, readings) = match parse_push(&body) {
        Ok(p) => p,
        Err(e) => {
            c.reject(format!("a malformed push: {e}"));
            return respond(stream, 400, &format!("{e}\n"));
        }
    };
    if !decoder.first_time(&id) {
        c.duplicates.fetch_add(1, Ordering::Relaxed);
        return respond(stream, 200, "duplicate\n");
    }
    let newest_ns = readings.iter().filter_map(super::sensorlogger::Reading::imu_time).max();
    let decoded = decoder.push(readings);
    let k = &decoder.counts;
    c.late.store(k.late, Ordering::Relaxed);
    c.refused.store(k.outliers + k.bad_frames + k.no_gravity + k.unusable, Ordering::Relaxed);
    c.sender_rate_mhz.store((k.sender_rate_hz * 1e3) as u64, Ordering::Relaxed);
    drop(decoder);
    // A full queue makes this request wait (the app holds its next batch meanwhile): nothing
    // the phone sent is dropped for being early.
    if !decoded.imu.is_empty() {
        let _ = tx.send(Arrival::Imu { batch: None, samples: decoded.imu, recv_ns, newest_ns });
    }
    for (header, data) in decoded.frames {
        if c.room_for_frame(data.len()) {
            let _ = tx.send(Arrival::Frame { header, data, recv_ns });
        }
    }
    respond(stream, 200, "ok\n")
}
