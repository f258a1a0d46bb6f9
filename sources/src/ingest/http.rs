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
//! Built on hyper (HTTP/1, on a tokio runtime of its own thread). Limits come first: a body
//! whose `Content-Length` is over the limit is refused without reading it, a chunked body is
//! read only up to the limit; a request's head must come within 10 s, its body within 10 s more;
//! at most 8 requests are served at once, more are answered `503` with `Retry-After: 1` (the app
//! retries the batch). A request that was refused is not drained: its connection is closed.

use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use http_body_util::{BodyExt, Full, Limited};
use hyper::body::{Bytes, Incoming};
use hyper::{Request, Response, StatusCode};
use sha2::{Digest, Sha256};

use super::sensorlogger::{Decoder, parse_push};
use super::{Arrival, Transport, TransportCounters};
use crate::HttpSection;

/// The largest request head (request line and headers) read.
const MAX_HEAD: usize = 16 * 1024;
/// Requests served at once; more are answered 503 with `Retry-After`.
const MAX_REQUESTS: usize = 8;
/// A client silent this long mid-request is dropped (for the head, and again for the body).
const READ_TIMEOUT: Duration = Duration::from_secs(10);

/// How long a stopping endpoint waits for the requests in flight to be answered.
const STOP_GRACE: Duration = Duration::from_secs(2);

/// Stops the server thread when dropped.
struct Guard {
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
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

/// What the handler needs of a request's head.
struct Head {
    path: String,
    query: String,
    authorization: Option<String>,
}

fn authorised(h: &Head, token: &Option<String>) -> bool {
    let Some(token) = token else { return true };
    if let Some(t) = h.authorization.as_deref().and_then(|a| a.strip_prefix("Bearer ")) {
        return same(t.trim(), token);
    }
    h.query.split('&').filter_map(|kv| kv.strip_prefix("token=")).any(|t| same(t, token))
}

type Answer = Response<Full<Bytes>>;

fn respond(code: u16, text: &str) -> Answer {
    let mut r = Response::new(Full::new(Bytes::from(text.to_string())));
    *r.status_mut() = StatusCode::from_u16(code).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    r.headers_mut().insert(
        hyper::header::CONTENT_TYPE,
        hyper::header::HeaderValue::from_static("text/plain; charset=utf-8"),
    );
    r
}

/// What one connection's requests share.
struct Shared {
    token: Option<String>,
    max: u64,
    decoder: Mutex<Decoder>,
    tx: SyncSender<Arrival>,
    counters: Arc<TransportCounters>,
    slots: Arc<tokio::sync::Semaphore>,
}

/// Starts the endpoint on `cfg.listen`; returns its transport and the address it listens on.
pub fn start(
    cfg: &HttpSection,
    imu_rate_hz: f64,
    tx: SyncSender<Arrival>,
) -> anyhow::Result<(Transport, SocketAddr)> {
    let token = read_token(cfg)?;
    let listener = std::net::TcpListener::bind(&cfg.listen)
        .map_err(|e| anyhow::anyhow!("source.http.listen {}: cannot listen: {e}", cfg.listen))?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let counters = Arc::new(TransportCounters::default());
    let has_token = token.is_some();
    let shared = Arc::new(Shared {
        token,
        max: cfg.max_body_bytes,
        // one decoder for the phone's stream; requests take turns at it
        decoder: Mutex::new(Decoder::new(cfg.platform, imu_rate_hz)),
        tx,
        counters: counters.clone(),
        slots: Arc::new(tokio::sync::Semaphore::new(MAX_REQUESTS)),
    });
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let (stop, mut stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new().name("ingest-http".into()).spawn(move || {
        rt.block_on(async move {
            let listener = match tokio::net::TcpListener::from_std(listener) {
                Ok(l) => l,
                Err(e) => return tracing::error!(error = %e, "ingest http: cannot listen"),
            };
            let mut open = tokio::task::JoinSet::new();
            loop {
                let stream = tokio::select! {
                    _ = &mut stopped => break,
                    r = listener.accept() => match r {
                        Ok((stream, _)) => stream,
                        Err(e) => {
                            tracing::warn!(error = %e, "ingest http: accept failed");
                            tokio::time::sleep(Duration::from_millis(100)).await;
                            continue;
                        }
                    },
                };
                while open.try_join_next().is_some() {}
                open.spawn(connection(stream, shared.clone(), false));
            }
            // the requests in flight are answered before the runtime goes: `/push/end` ends
            // the source, which stops the endpoint while its own answer is being written
            drop(listener);
            let drained = async { while open.join_next().await.is_some() {} };
            if tokio::time::timeout(STOP_GRACE, drained).await.is_err() {
                tracing::warn!("ingest http: requests still open at stop, not answered");
            }
        });
    })?;
    tracing::info!(%addr, token = has_token, "Sensor Logger HTTP push endpoint listening");
    Ok((
        Transport { counters, _guard: Box::new(Guard { stop: Some(stop), thread: Some(thread) }) },
        addr,
    ))
}

/// Serves one client's connection: HTTP/1, one request (the limits of the module docs).
/// `half_close`: a client's end of sending is not the end of the connection (only for
/// [`answer`], whose client sends everything and then closes its side; on a socket a client
/// that closes has gone, as hyper has it by default).
async fn connection<I>(io: I, shared: Arc<Shared>, half_close: bool)
where
    I: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let io = hyper_util::rt::TokioIo::new(io);
    let service = hyper::service::service_fn(move |req| {
        let shared = shared.clone();
        async move { Ok::<_, std::convert::Infallible>(serve(req, shared).await) }
    });
    let conn = hyper::server::conn::http1::Builder::new()
        .timer(hyper_util::rt::TokioTimer::new())
        .header_read_timeout(READ_TIMEOUT)
        .max_buf_size(MAX_HEAD) // hyper asks at least 8 KiB
        .keep_alive(false)
        .half_close(half_close)
        .serve_connection(io, service);
    if let Err(e) = conn.await {
        tracing::debug!(error = %e, "ingest http: connection ended");
    }
}

/// The whole request path on bytes: `raw` is what one client sends on its connection before
/// closing its side; it goes through hyper, the limits, the token check and the push decoder
/// as a request on the socket does. Returns what the endpoint wrote back and the arrivals it
/// handed the source. For the fuzz target (`fuzz/`) and the tests.
pub fn answer(
    raw: &[u8],
    token: Option<&str>,
    max_body_bytes: u64,
    platform: crate::PhonePlatform,
    imu_rate_hz: f64,
) -> std::io::Result<(Vec<u8>, Vec<Arrival>)> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (tx, rx) = std::sync::mpsc::sync_channel(super::QUEUE);
    let drain = std::thread::spawn(move || rx.iter().collect::<Vec<_>>());
    let shared = Arc::new(Shared {
        token: token.map(str::to_string),
        max: max_body_bytes,
        decoder: Mutex::new(Decoder::new(platform, imu_rate_hz)),
        tx,
        counters: Arc::new(TransportCounters::default()),
        slots: Arc::new(tokio::sync::Semaphore::new(MAX_REQUESTS)),
    });
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let written = rt.block_on(async move {
        let (mut client, server) = tokio::io::duplex(64 * 1024);
        let served = tokio::spawn(connection(server, shared, true));
        let (mut rd, mut wr) = tokio::io::split(&mut client);
        let send = async {
            // the endpoint may answer and close before it has read everything (413)
            let _ = wr.write_all(raw).await;
            let _ = wr.shutdown().await;
        };
        let mut back = Vec::new();
        let (_, read) = tokio::join!(send, rd.read_to_end(&mut back));
        let _ = served.await;
        read.map(|_| back)
    })?;
    drop(rt);
    let arrivals = drain.join().unwrap_or_default();
    Ok((written, arrivals))
}

/// One request, answered (the connection closes after it: no refused body is drained).
async fn serve(req: Request<Incoming>, shared: Arc<Shared>) -> Answer {
    let c = &shared.counters;
    let Ok(_slot) = shared.slots.clone().try_acquire_owned() else {
        c.reject("too many requests at once");
        let mut r = respond(503, "busy: send the batch again\n");
        r.headers_mut()
            .insert(hyper::header::RETRY_AFTER, hyper::header::HeaderValue::from_static("1"));
        return r;
    };
    let recv_ns = piggyback_sdk::wall_ns();
    if req.method() != hyper::Method::POST {
        return respond(405, "POST a Sensor Logger push here\n");
    }
    let head = Head {
        path: req.uri().path().to_string(),
        query: req.uri().query().unwrap_or("").to_string(),
        authorization: req
            .headers()
            .get(hyper::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string),
    };
    if !authorised(&head, &shared.token) {
        c.reject("a request without this robot's token");
        return respond(401, "missing or wrong token (?token=… or Authorization: Bearer …)\n");
    }
    let max = shared.max;
    let announced = req
        .headers()
        .get(hyper::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    if let Some(len) = announced.filter(|&l| l > max) {
        c.reject(format!("a body of {len} bytes (source.http.max_body_bytes {max})"));
        return respond(413, "body too large\n");
    }
    let limit = usize::try_from(max).unwrap_or(usize::MAX);
    let body =
        match tokio::time::timeout(READ_TIMEOUT, Limited::new(req.into_body(), limit).collect())
            .await
        {
            Ok(Ok(b)) => b.to_bytes(),
            Ok(Err(e)) if e.is::<http_body_util::LengthLimitError>() => {
                c.reject(format!("a body over {max} bytes (source.http.max_body_bytes)"));
                return respond(413, "body too large\n");
            }
            Ok(Err(e)) => {
                c.reject(format!("reading a body: {e}"));
                return respond(400, "unreadable body\n");
            }
            Err(_) => {
                c.reject("a body not sent within 10 s");
                return respond(408, "the body did not come\n");
            }
        };
    // decoding, and waiting for the source when it is behind, off the runtime's thread
    let task = tokio::task::spawn_blocking(move || handle(&head, &body, recv_ns, &shared));
    match task.await {
        Ok((code, text)) => respond(code, &text),
        Err(e) => {
            tracing::error!(error = %e, "ingest http: the request's handler failed");
            respond(500, "internal error\n")
        }
    }
}

/// A push (or the stream's end) that passed the limits: decoded and handed to the source.
/// Returns the status and text of the answer.
fn handle(head: &Head, body: &[u8], recv_ns: u64, shared: &Shared) -> (u16, String) {
    let (c, tx) = (&shared.counters, &shared.tx);
    let ends = head.path.trim_end_matches('/').ends_with("/end");
    let mut decoder = match shared.decoder.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    if ends {
        let tail = decoder.finish();
        if !tail.is_empty() {
            let _ = tx.send(Arrival::Imu { batch: None, samples: tail, recv_ns, newest_ns: None });
        }
        let _ = tx.send(Arrival::End);
        return (200, "stream ended\n".into());
    }
    let (id, readings) = match parse_push(body) {
        Ok(p) => p,
        Err(e) => {
            c.reject(format!("a malformed push: {e}"));
            return (400, format!("{e}\n"));
        }
    };
    if !decoder.first_time(&id) {
        c.duplicates.fetch_add(1, Ordering::Relaxed);
        return (200, "duplicate\n".into());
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
    (200, "ok\n".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PhonePlatform;

    fn request(head: &str, body: &str) -> Vec<u8> {
        format!("{head}\r\nContent-Length: {}\r\n\r\n{body}", body.len()).into_bytes()
    }

    fn status(written: &[u8]) -> u16 {
        let text = String::from_utf8_lossy(written);
        text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0)
    }

    fn imu_samples(arrivals: &[Arrival]) -> usize {
        arrivals
            .iter()
            .map(|a| if let Arrival::Imu { samples, .. } = a { samples.len() } else { 0 })
            .sum()
    }

    const TOKEN: &str = "0123456789abcdef0123";

    /// `/push/end` ends the source, which stops the endpoint at once: the phone still gets its
    /// answer (it got none, now and then, when the runtime went with the answer unwritten).
    #[test]
    fn the_end_of_the_stream_is_answered_though_it_stops_the_endpoint() {
        use std::io::{Read, Write};
        for _ in 0..20 {
            let (tx, rx) = std::sync::mpsc::sync_channel(super::super::QUEUE);
            let cfg = HttpSection { listen: "127.0.0.1:0".into(), ..HttpSection::default() };
            let (transport, addr) = start(&cfg, 50.0, tx).unwrap();
            let client = std::thread::spawn(move || {
                let mut s = std::net::TcpStream::connect(addr).unwrap();
                s.write_all(&request("POST /push/end HTTP/1.1\r\nHost: x", "")).unwrap();
                let mut back = Vec::new();
                let _ = s.read_to_end(&mut back);
                status(&back)
            });
            // the source's side: the end arrives, the transport goes
            while !matches!(rx.recv().unwrap(), Arrival::End) {}
            drop(transport);
            assert_eq!(client.join().unwrap(), 200);
        }
    }

    #[test]
    fn the_request_path_on_bytes_answers_as_the_socket_does() {
        let body = super::super::sensorlogger::tests::push_body(
            1,
            1_700_000_000_000_000_000,
            500,
            "accelerometeruncalibrated",
            "gyroscope",
        );
        let run =
            |raw: &[u8]| answer(raw, Some(TOKEN), 1 << 20, PhonePlatform::Android, 50.0).unwrap();
        // a push with the token in the URL, as Sensor Logger sends it
        let (w, arrivals) =
            run(&request(&format!("POST /push?token={TOKEN} HTTP/1.1\r\nHost: x"), &body));
        assert_eq!(status(&w), 200, "{}", String::from_utf8_lossy(&w));
        assert!(imu_samples(&arrivals) > 0, "a push's readings reach the source");
        // the wrong token, a body over the limit announced, a GET, garbage: refused, nothing on
        let (w, a) = run(&request("POST /push?token=wrong HTTP/1.1\r\nHost: x", &body));
        assert_eq!((status(&w), a.len()), (401, 0));
        let (w, a) = run(format!(
            "POST /push?token={TOKEN} HTTP/1.1\r\nHost: x\r\nContent-Length: 99999999\r\n\r\n"
        )
        .as_bytes());
        assert_eq!((status(&w), a.len()), (413, 0));
        let (w, a) = run(&request(&format!("GET /?token={TOKEN} HTTP/1.1\r\nHost: x"), ""));
        assert_eq!((status(&w), a.len()), (405, 0));
        let (w, a) =
            run(&request(&format!("POST /push?token={TOKEN} HTTP/1.1\r\nHost: x"), "{not json"));
        assert_eq!((status(&w), a.len()), (400, 0));
        let (_, a) = run(b"\x00\xffGARBAGE\r\n\r\n");
        assert!(a.is_empty());
        // the end of the stream
        let (w, a) =
            run(&request(&format!("POST /push/end?token={TOKEN} HTTP/1.1\r\nHost: x"), ""));
        assert_eq!(status(&w), 200);
        assert!(matches!(a.last(), Some(Arrival::End)));
    }
}
