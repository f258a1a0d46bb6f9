//! The HTTP push endpoint of the live source, for Sensor Logger's "HTTP Push" (an
//! off-the-shelf phone logger; format in [`super::sensorlogger`]).
//!
//! * `POST <any path>` with a push body: decoded, answered `200` at once. The app sends no
//!   custom headers, so the robot's token comes as `?token=…` in the push URL the operator types
//!   into the app, or as `Authorization: Bearer …` from any other client. Wrong or missing
//!   token: `401`. Malformed JSON or readings: `400` (counted as rejected; the daemon goes
//!   on). A body over `max_body_bytes`: `413`, refused from its `Content-Length` without reading
//!   it (a chunked body is read only up to the limit). When the source is behind, the request
//!   waits for it (the app holds its next batch meanwhile) rather than lose the batch.
//! * `POST <path ending in /end>`: the phone's stream ends (the input ends as at the end of a
//!   file).
//!
//! One thread serves the requests in turn: one phone per robot, batches every few hundred ms.

use std::io::Read;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::SyncSender;
use std::time::Duration;

use super::sensorlogger::{Decoder, parse_push};
use super::{Arrival, Transport, TransportCounters, now_ns};
use crate::config::HttpSection;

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
    if t.len() < 16 {
        anyhow::bail!(
            "source.http.token_file {}: the token is {} characters; use at least 16 (e.g. `openssl rand -hex 24`)",
            cfg.token_file.display(),
            t.len()
        );
    }
    Ok(Some(t))
}

/// Byte-wise comparison whose time does not depend on where the first difference is.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn authorised(req: &tiny_http::Request, token: &Option<String>) -> bool {
    let Some(token) = token else { return true };
    let header = req.headers().iter().find(|h| h.field.equiv("Authorization"));
    if let Some(h) = header
        && let Some(t) = h.value.as_str().strip_prefix("Bearer ")
    {
        return same(t.trim(), token);
    }
    let query = req.url().split_once('?').map(|(_, q)| q).unwrap_or("");
    query.split('&').filter_map(|kv| kv.strip_prefix("token=")).any(|t| same(t, token))
}

fn respond(req: tiny_http::Request, code: u16, text: &str) {
    let r = tiny_http::Response::from_string(text).with_status_code(code);
    if let Err(e) = req.respond(r) {
        tracing::debug!(error = %e, "ingest http: the client went away before the answer");
    }
}

/// Starts the endpoint on `cfg.listen`; returns its transport and the address it listens on.
pub fn start(
    cfg: &HttpSection,
    imu_rate_hz: f64,
    tx: SyncSender<Arrival>,
) -> anyhow::Result<(Transport, SocketAddr)> {
    let token = read_token(cfg)?;
    let has_token = token.is_some();
    let server = tiny_http::Server::http(&cfg.listen)
        .map_err(|e| anyhow::anyhow!("source.http.listen {}: cannot listen: {e}", cfg.listen))?;
    let addr = server
        .server_addr()
        .to_ip()
        .ok_or_else(|| anyhow::anyhow!("source.http.listen {}: not an IP address", cfg.listen))?;
    let counters = Arc::new(TransportCounters::default());
    let stop = Arc::new(AtomicBool::new(false));
    let (c, s) = (counters.clone(), stop.clone());
    let max = cfg.max_body_bytes;
    let mut decoder = Decoder::new(cfg.platform, imu_rate_hz);
    let thread = std::thread::Builder::new().name("ingest-http".into()).spawn(move || {
        while !s.load(Ordering::Relaxed) {
            match server.recv_timeout(Duration::from_millis(100)) {
                Ok(Some(req)) => handle(req, &token, max, &mut decoder, &tx, &c),
                Ok(None) => {}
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

fn handle(
    mut req: tiny_http::Request,
    token: &Option<String>,
    max: u64,
    decoder: &mut Decoder,
    tx: &SyncSender<Arrival>,
    c: &TransportCounters,
) {
    let recv_ns = now_ns();
    if *req.method() != tiny_http::Method::Post {
        return respond(req, 405, "POST a Sensor Logger push here\n");
    }
    if !authorised(&req, token) {
        c.reject("a request without this robot's token");
        return respond(req, 401, "missing or wrong token (?token=… or Authorization: Bearer …)\n");
    }
    if req.body_length().is_some_and(|n| n as u64 > max) {
        c.reject(format!(
            "a body of {} bytes (source.http.max_body_bytes {max})",
            req.body_length().unwrap_or(0)
        ));
        return respond(req, 413, "body too large\n");
    }
    let ends = req.url().split('?').next().unwrap_or("").trim_end_matches('/').ends_with("/end");
    let mut body = Vec::new();
    if let Err(e) = req.as_reader().take(max + 1).read_to_end(&mut body) {
        c.reject(format!("reading a body: {e}"));
        return respond(req, 400, "unreadable body\n");
    }
    if body.len() as u64 > max {
        c.reject(format!("a chunked body over {max} bytes (source.http.max_body_bytes)"));
        return respond(req, 413, "body too large\n");
    }
    if ends {
        let tail = decoder.finish();
        if !tail.is_empty() {
            let _ = tx.send(Arrival::Imu { batch: None, samples: tail, recv_ns });
        }
        let _ = tx.send(Arrival::End);
        return respond(req, 200, "stream ended\n");
    }
    let (id, readings) = match parse_push(&body) {
        Ok(p) => p,
        Err(e) => {
            c.reject(format!("a malformed push: {e}"));
            return respond(req, 400, &format!("{e}\n"));
        }
    };
    if !decoder.first_time(id) {
        c.duplicates.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        return respond(req, 200, "duplicate\n");
    }
    let decoded = decoder.readings(readings);
    // A full queue makes this request wait (the app holds its next batch meanwhile): nothing
    // the phone sent is dropped for being early.
    if !decoded.imu.is_empty() {
        let _ = tx.send(Arrival::Imu { batch: None, samples: decoded.imu, recv_ns });
    }
    for (header, data) in decoded.frames {
        let _ = tx.send(Arrival::Frame { header, data, recv_ns });
    }
    respond(req, 200, "ok\n")
}
