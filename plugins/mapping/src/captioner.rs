//! Item names from a multimodal LLM behind an OpenAI-compatible chat-completions API (what
//! vLLM, llama.cpp's server, Ollama and the hosted services speak): [`Captioner`], a [`Namer`].
//!
//! * **The request**: the capture's stored picture as a `data:` URL in an `image_url` content
//!   part and the prompt (the paper's by default) asking for a JSON object
//!   `{"items": [{"name": ..., "box": [x_min, y_min, x_max, y_max]}]}` (pixel boxes where the
//!   model can give them). **The answer**: that JSON when the model gives it (also inside a
//!   code fence or surrounded by text), else the free text split into names (lines, bullets,
//!   commas).
//! * **Resilience**: connect and total timeouts; a 429 or 5xx, a timeout or a refused
//!   connection is retried with exponential back-off (doubling from `backoff_initial_s` to
//!   `backoff_max_s`) with full jitter, honouring `Retry-After` (seconds); for as long as it
//!   takes — a store's Wi-Fi may be down for an hour — while the capture waits in the queue. A
//!   4xx other than 429, or an answer that is not a chat completion, fails that capture (logged
//!   with its id, kept in `failed/`). `concurrency` workers at most.
//! * **The queue** (`queue_dir`): each capture is a file `pending/<capture id>.json` before it
//!   is asked about, written and renamed into place; a restarted daemon picks the pending ones
//!   up. Every answer is kept as `done/<capture id>.json` (model, prompt, raw response, the names
//!   parsed), so a map can be rebuilt without asking again: a capture already answered is
//!   answered from there.
//! * **The key**: from the environment variable `api_key_env` or the file `api_key_file`, sent
//!   as `Authorization: Bearer …`, never logged.
//!
//! HTTP: `ureq` 3 with rustls (no system OpenSSL), a small blocking client: the workers are
//! plain threads, so no async runtime is needed in the stage.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::perception::{Answer, CaptureInput, NamedItem, Namer, PerceptionError, Provenance};

/// The paper's prompt (section IV-A), and the answer's form we ask for.
pub const PAPER_PROMPT: &str =
    "Describe the names of all the products in the image while emphasizing texts if they exist.";
const JSON_ASK: &str = " Answer with JSON only: {\"items\": [{\"name\": \"...\", \"box\": [x_min, y_min, x_max, y_max]}]}, the box in pixels of the image, or without \"box\" if you cannot tell where the product is.";

/// `[stages.config.captioner]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptionerConfig {
    /// The chat-completions URL.
    pub endpoint: String,
    pub model: String,
    pub prompt: String,
    /// Ask for pixel boxes as JSON (the prompt gets the answer's form appended).
    pub ask_json: bool,
    /// The request's `response_format`: `"text"` (none sent: every server takes it) or
    /// `"json_object"` (OpenAI, vLLM, llama.cpp: the answer is then JSON for sure).
    pub response_format: ResponseFormat,
    /// The API key's environment variable (used when set).
    pub api_key_env: Option<String>,
    /// Or a file holding the key (first line).
    pub api_key_file: Option<PathBuf>,
    pub connect_timeout_s: f64,
    pub timeout_s: f64,
    pub backoff_initial_s: f64,
    pub backoff_max_s: f64,
    /// Requests in flight at most.
    pub concurrency: usize,
    pub max_tokens: u32,
    /// The persistent queue and the stored answers.
    pub queue_dir: PathBuf,
    /// Where the capture trigger stores the pictures (its `dir`).
    pub images_dir: PathBuf,
}

impl Default for CaptionerConfig {
    fn default() -> Self {
        Self {
            endpoint: "http://127.0.0.1:8000/v1/chat/completions".into(),
            model: "gpt-4.1".into(),
            prompt: PAPER_PROMPT.into(),
            ask_json: true,
            response_format: ResponseFormat::Text,
            api_key_env: Some("OPENAI_API_KEY".into()),
            api_key_file: None,
            connect_timeout_s: 5.0,
            timeout_s: 60.0,
            backoff_initial_s: 1.0,
            backoff_max_s: 60.0,
            concurrency: 2,
            max_tokens: 1024,
            queue_dir: PathBuf::from("out/caption-queue"),
            images_dir: PathBuf::from("out/captures"),
        }
    }
}

/// The answer's form the request asks the server for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum ResponseFormat {
    /// No `response_format` in the request; the prompt asks for JSON, the parser takes text too.
    #[default]
    #[serde(rename = "text")]
    Text,
    /// `"response_format": {"type": "json_object"}`.
    #[serde(rename = "json_object")]
    JsonObject,
}

/// Why the captioner cannot start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CaptionerError {
    #[error("captioner.{key} = {value}: expected {expected}")]
    Number { key: &'static str, value: f64, expected: &'static str },
    #[error(
        "captioner.endpoint = {0:?}: expected an http:// or https:// URL of a chat-completions API"
    )]
    Endpoint(String),
    #[error("captioner.api_key_file = {path:?}: {why}")]
    KeyFile { path: PathBuf, why: String },
    #[error("captioner.queue_dir = {path:?}: {why}")]
    Queue { path: PathBuf, why: String },
}

impl CaptionerConfig {
    /// Checks every value (no side effects).
    pub fn validate(&self) -> Result<(), CaptionerError> {
        if !(self.endpoint.starts_with("http://") || self.endpoint.starts_with("https://")) {
            return Err(CaptionerError::Endpoint(self.endpoint.clone()));
        }
        let pos = "a finite number of seconds > 0";
        for (key, v) in [
            ("connect_timeout_s", self.connect_timeout_s),
            ("timeout_s", self.timeout_s),
            ("backoff_initial_s", self.backoff_initial_s),
            ("backoff_max_s", self.backoff_max_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(CaptionerError::Number { key, value: v, expected: pos });
            }
        }
        if self.concurrency == 0 || self.concurrency > 64 {
            return Err(CaptionerError::Number {
                key: "concurrency",
                value: self.concurrency as f64,
                expected: "requests in flight, 1 to 64",
            });
        }
        Ok(())
    }

    fn api_key(&self) -> Result<Option<String>, CaptionerError> {
        if let Some(v) = self.api_key_env.as_ref().and_then(|k| std::env::var(k).ok())
            && !v.trim().is_empty()
        {
            return Ok(Some(v.trim().to_string()));
        }
        if let Some(p) = &self.api_key_file {
            let text = std::fs::read_to_string(p).map_err(|e| CaptionerError::KeyFile {
                path: p.clone(),
                why: format!("cannot read it ({e})"),
            })?;
            let key = text.lines().next().unwrap_or("").trim().to_string();
            if key.is_empty() {
                return Err(CaptionerError::KeyFile { path: p.clone(), why: "it is empty".into() });
            }
            return Ok(Some(key));
        }
        Ok(None)
    }

    /// The prompt sent.
    pub fn full_prompt(&self) -> String {
        if self.ask_json { format!("{}{JSON_ASK}", self.prompt) } else { self.prompt.clone() }
    }
}

/// One queued capture (the `pending/` file).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Job {
    capture: u64,
    run_id: String,
    image: String,
}

/// A stored answer (the `done/` and `failed/` files).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StoredAnswer {
    pub capture: u64,
    pub run_id: String,
    pub model: String,
    pub prompt: String,
    /// The HTTP status and the response body as received.
    pub status: u16,
    pub raw_response: String,
    pub items: Vec<StoredItem>,
    /// Why it failed (`failed/` only).
    pub error: Option<String>,
}

/// A parsed item.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredItem {
    pub name: String,
    pub bbox: Option<[u32; 4]>,
}

/// The names (and boxes) in a chat answer's text: the JSON the prompt asked for where it is
/// there (also in a code fence or among text), else the free text's lines, bullets and commas.
pub fn parse_answer(text: &str) -> Vec<StoredItem> {
    if let Some(items) = json_items(text) {
        return items;
    }
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.trim().trim_start_matches(|c: char| {
            c == '-' || c == '*' || c == '•' || c.is_ascii_digit() || c == '.' || c == ')'
        });
        for part in line.split([',', ';']) {
            // quotes and emphasis off, then the spaces they held in (`" "` is no name)
            let name = part.trim().trim_matches(|c: char| c == '"' || c == '*' || c == '.').trim();
            if name.is_empty() || name.len() > 120 || name.ends_with(':') {
                continue;
            }
            out.push(StoredItem { name: name.to_string(), bbox: None });
        }
    }
    out
}

fn json_items(text: &str) -> Option<Vec<StoredItem>> {
    let start = text.find('{')?;
    let end = text.rfind('}')?;
    let v: serde_json::Value = serde_json::from_str(text.get(start..=end)?).ok()?;
    let items = v.get("items")?.as_array()?;
    Some(
        items
            .iter()
            .filter_map(|it| {
                let name = it.get("name")?.as_str()?.trim().to_string();
                if name.is_empty() {
                    return None;
                }
                let bbox = it.get("box").and_then(|b| {
                    let a = b.as_array()?;
                    let n: Vec<u32> =
                        a.iter().filter_map(|x| x.as_f64()).map(|x| x.max(0.0) as u32).collect();
                    (n.len() == 4 && n[0] < n[2] && n[1] < n[3]).then(|| [n[0], n[1], n[2], n[3]])
                });
                Some(StoredItem { name, bbox })
            })
            .collect(),
    )
}

/// What one request came to.
enum Outcome {
    Done(StoredAnswer),
    /// Try again after this long (at least).
    Retry {
        after: Option<Duration>,
        why: String,
    },
    Failed(StoredAnswer),
}

struct Shared {
    queue: Mutex<VecDeque<Job>>,
    wake: Condvar,
    stop: std::sync::atomic::AtomicBool,
    /// Why the last request failed and is being retried; cleared by the next answer.
    trouble: Mutex<Option<String>>,
}

impl Shared {
    fn set_trouble(&self, why: Option<String>) {
        match self.trouble.lock() {
            Ok(mut t) => *t = why,
            Err(p) => *p.into_inner() = why,
        }
    }
}

/// The captioner (see the module docs).
pub struct Captioner {
    cfg: CaptionerConfig,
    shared: Arc<Shared>,
    answers: Receiver<Answer<Vec<NamedItem>>>,
    workers: Vec<std::thread::JoinHandle<()>>,
    in_flight: Arc<std::sync::atomic::AtomicUsize>,
    /// Answers from `done/` for captures asked about again.
    ready: Vec<Answer<Vec<NamedItem>>>,
}

fn write_atomic(path: &Path, data: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("json.tmp");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(data)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

fn provenance(cfg: &CaptionerConfig) -> Provenance {
    Provenance { provider: "openai-chat".into(), detail: cfg.model.clone() }
}

fn to_answer(a: &StoredAnswer, p: &Provenance) -> Answer<Vec<NamedItem>> {
    let result = match &a.error {
        None => {
            Ok(a.items.iter().map(|i| NamedItem { name: i.name.clone(), bbox: i.bbox }).collect())
        }
        Some(e) => Err(PerceptionError::Invalid { capture: a.capture, what: e.clone() }),
    };
    Answer { capture: a.capture, result, provenance: p.clone() }
}

impl Captioner {
    /// Checks the config, opens the queue (its pending captures are asked about again) and
    /// starts the workers.
    pub fn new(cfg: &CaptionerConfig) -> Result<Self, CaptionerError> {
        cfg.validate()?;
        let key = cfg.api_key()?;
        let qerr = |why: String| CaptionerError::Queue { path: cfg.queue_dir.clone(), why };
        for sub in ["pending", "done", "failed"] {
            std::fs::create_dir_all(cfg.queue_dir.join(sub))
                .map_err(|e| qerr(format!("cannot create {sub}/ ({e})")))?;
        }
        let mut resumed = VecDeque::new();
        let pending = std::fs::read_dir(cfg.queue_dir.join("pending"))
            .map_err(|e| qerr(format!("cannot list pending/ ({e})")))?;
        for f in pending.flatten() {
            let p = f.path();
            if p.extension().is_some_and(|e| e == "tmp") {
                let _ = std::fs::remove_file(&p);
                continue;
            }
            match std::fs::read(&p).ok().and_then(|b| serde_json::from_slice::<Job>(&b).ok()) {
                Some(j) => resumed.push_back(j),
                None => {
                    tracing::warn!(path = %p.display(), "captioner: an unreadable queue entry is left alone")
                }
            }
        }
        if !resumed.is_empty() {
            tracing::info!(pending = resumed.len(), "captioner: resuming the queue");
        }
        let in_flight = Arc::new(std::sync::atomic::AtomicUsize::new(resumed.len()));
        let shared = Arc::new(Shared {
            queue: Mutex::new(resumed),
            wake: Condvar::new(),
            stop: std::sync::atomic::AtomicBool::new(false),
            trouble: Mutex::new(None),
        });
        let (tx, rx) = channel();
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_connect(Some(piggyback_sdk::duration_s(cfg.connect_timeout_s)))
            .timeout_global(Some(piggyback_sdk::duration_s(cfg.timeout_s)))
            .http_status_as_error(false)
            .build()
            .into();
        let mut workers = Vec::new();
        for k in 0..cfg.concurrency {
            let (cfg, shared, tx, agent, key, inf) = (
                cfg.clone(),
                shared.clone(),
                tx.clone(),
                agent.clone(),
                key.clone(),
                in_flight.clone(),
            );
            let w = std::thread::Builder::new()
                .name(format!("captioner-{k}"))
                .spawn(move || worker(&cfg, &shared, &tx, &agent, key.as_deref(), &inf, k as u64))
                .map_err(|e| qerr(format!("cannot start a worker ({e})")))?;
            workers.push(w);
        }
        Ok(Self { cfg: cfg.clone(), shared, answers: rx, workers, in_flight, ready: Vec::new() })
    }

    /// Captures queued or being asked about.
    pub fn queued(&self) -> usize {
        self.in_flight.load(std::sync::atomic::Ordering::SeqCst)
    }
}

/// The longest `Retry-After` honoured: a server asking for more (or for `1e300`) is asked again
/// after an hour.
const RETRY_AFTER_MAX: Duration = Duration::from_secs(3600);

/// A `Retry-After` header's delay in seconds (RFC 9110; the HTTP-date form is not read), at
/// most [`RETRY_AFTER_MAX`]. `None` when it is not a non-negative number.
fn retry_after(value: &str) -> Option<Duration> {
    let s = value.trim().parse::<f64>().ok().filter(|s| *s >= 0.0)?;
    Some(piggyback_sdk::duration_s(s).min(RETRY_AFTER_MAX))
}

fn sleep_unless_stopped(shared: &Shared, d: Duration) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < d {
        if shared.stop.load(std::sync::atomic::Ordering::SeqCst) {
            return false;
        }
        std::thread::sleep((d - t0.elapsed()).min(Duration::from_millis(20)));
    }
    true
}

fn worker(
    cfg: &CaptionerConfig,
    shared: &Shared,
    tx: &Sender<Answer<Vec<NamedItem>>>,
    agent: &ureq::Agent,
    key: Option<&str>,
    in_flight: &std::sync::atomic::AtomicUsize,
    seed: u64,
) {
    let prov = provenance(cfg);
    let mut rng = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    loop {
        let job = {
            let mut q = match shared.queue.lock() {
                Ok(q) => q,
                Err(p) => p.into_inner(),
            };
            loop {
                if shared.stop.load(std::sync::atomic::Ordering::SeqCst) {
                    return;
                }
                if let Some(j) = q.pop_front() {
                    break j;
                }
                q = match shared.wake.wait_timeout(q, Duration::from_millis(100)) {
                    Ok((q, _)) => q,
                    Err(p) => p.into_inner().0,
                };
            }
        };
        let mut backoff = cfg.backoff_initial_s;
        let stored = loop {
            match ask(cfg, agent, key, &job) {
                Outcome::Done(a) | Outcome::Failed(a) => break a,
                Outcome::Retry { after, why } => {
                    // full jitter: uniform in (0, backoff], at least what the server asked for
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    let jitter = (rng >> 11) as f64 / (1u64 << 53) as f64;
                    let wait = (backoff * jitter).max(after.map_or(0.0, |d| d.as_secs_f64()));
                    tracing::warn!(
                        capture = job.capture,
                        retry_in_s = wait,
                        "captioner: {why}; will retry"
                    );
                    shared.set_trouble(Some(format!("{}: {why}; retrying", cfg.endpoint)));
                    backoff = (backoff * 2.0).min(cfg.backoff_max_s);
                    if !sleep_unless_stopped(shared, piggyback_sdk::duration_s(wait)) {
                        return; // the job stays in pending/ for the next start
                    }
                }
            }
        };
        shared.set_trouble(None);
        let dir = if stored.error.is_some() { "failed" } else { "done" };
        let path = cfg.queue_dir.join(dir).join(format!("{}.json", job.capture));
        match serde_json::to_vec_pretty(&stored) {
            Ok(bytes) => {
                if let Err(e) = write_atomic(&path, &bytes) {
                    tracing::error!(
                        capture = job.capture,
                        "captioner: cannot store the answer in {}: {e}",
                        path.display()
                    );
                }
            }
            Err(e) => {
                tracing::error!(capture = job.capture, "captioner: cannot encode the answer: {e}")
            }
        }
        if let Some(e) = &stored.error {
            tracing::warn!(capture = job.capture, "captioner: no names: {e}");
        }
        let _ = std::fs::remove_file(
            cfg.queue_dir.join("pending").join(format!("{}.json", job.capture)),
        );
        in_flight.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
        if tx.send(to_answer(&stored, &prov)).is_err() {
            return;
        }
    }
}

fn ask(cfg: &CaptionerConfig, agent: &ureq::Agent, key: Option<&str>, job: &Job) -> Outcome {
    let prompt = cfg.full_prompt();
    let mut answer = StoredAnswer {
        capture: job.capture,
        run_id: job.run_id.clone(),
        model: cfg.model.clone(),
        prompt: prompt.clone(),
        status: 0,
        raw_response: String::new(),
        items: Vec::new(),
        error: None,
    };
    let fail = |mut a: StoredAnswer, why: String| {
        a.error = Some(why);
        Outcome::Failed(a)
    };
    let path = cfg.images_dir.join(&job.image);
    let bytes = match std::fs::read(&path) {
        Ok(b) if !job.image.is_empty() => b,
        Ok(_) => return fail(answer, "the capture has no stored picture".into()),
        Err(e) => return fail(answer, format!("picture {}: {e}", path.display())),
    };
    let mime = if job.image.ends_with(".png") { "image/png" } else { "image/jpeg" };
    let mut body = serde_json::json!({
        "model": cfg.model,
        "max_tokens": cfg.max_tokens,
        "messages": [{
            "role": "user",
            "content": [
                {"type": "text", "text": prompt},
                {"type": "image_url", "image_url": {"url": format!("data:{mime};base64,{}", base64(&bytes))}},
            ],
        }],
    });
    if cfg.response_format == ResponseFormat::JsonObject {
        body["response_format"] = serde_json::json!({"type": "json_object"});
    }
    let mut req = agent.post(&cfg.endpoint).header("Content-Type", "application/json");
    if let Some(k) = key {
        req = req.header("Authorization", &format!("Bearer {k}"));
    }
    let mut resp = match req.send(body.to_string().as_bytes()) {
        Ok(r) => r,
        Err(e) => return Outcome::Retry { after: None, why: format!("request failed ({e})") },
    };
    let status = resp.status().as_u16();
    let retry_after =
        resp.headers().get("retry-after").and_then(|v| v.to_str().ok()).and_then(retry_after);
    let text = match resp.body_mut().read_to_string() {
        Ok(t) => t,
        Err(e) => {
            return Outcome::Retry {
                after: retry_after,
                why: format!("reading the answer failed ({e})"),
            };
        }
    };
    answer.status = status;
    answer.raw_response = text.clone();
    if status == 429 || status >= 500 {
        return Outcome::Retry { after: retry_after, why: format!("HTTP {status}") };
    }
    if !(200..300).contains(&status) {
        return fail(
            answer,
            format!("HTTP {status}: {}", text.chars().take(200).collect::<String>()),
        );
    }
    let v: serde_json::Value = match serde_json::from_str(&text) {
        Ok(v) => v,
        Err(e) => return fail(answer, format!("the answer is not JSON ({e})")),
    };
    let Some(content) = v.pointer("/choices/0/message/content").and_then(|c| c.as_str()) else {
        return fail(answer, "the answer has no choices[0].message.content".into());
    };
    answer.items = parse_answer(content);
    Outcome::Done(answer)
}

/// Standard base64 (RFC 4648, with padding), as the picture goes in the request's data URL.
pub fn base64(data: &[u8]) -> String {
    use base64::Engine as _;
    base64::engine::general_purpose::STANDARD.encode(data)
}

impl Namer for Captioner {
    fn source(&self) -> String {
        provenance(&self.cfg).label()
    }

    fn submit(&mut self, batch: &[CaptureInput<'_>]) {
        let prov = provenance(&self.cfg);
        for c in batch {
            let id = c.capture.id;
            // answered before (a replay, a rebuilt map): from the stored answer
            let done = self.cfg.queue_dir.join("done").join(format!("{id}.json"));
            if let Some(a) = std::fs::read(&done)
                .ok()
                .and_then(|b| serde_json::from_slice::<StoredAnswer>(&b).ok())
            {
                self.ready.push(to_answer(&a, &prov));
                continue;
            }
            let job = Job {
                capture: id,
                run_id: c.capture.run_id.clone(),
                image: c.capture.image.clone(),
            };
            let path = self.cfg.queue_dir.join("pending").join(format!("{id}.json"));
            let written = serde_json::to_vec(&job)
                .map_err(|e| e.to_string())
                .and_then(|b| write_atomic(&path, &b).map_err(|e| e.to_string()));
            if let Err(e) = written {
                tracing::error!(
                    capture = id,
                    "captioner: cannot queue the capture in {}: {e}",
                    path.display()
                );
            }
            self.in_flight.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            match self.shared.queue.lock() {
                Ok(mut q) => q.push_back(job),
                Err(p) => p.into_inner().push_back(job),
            }
            self.shared.wake.notify_one();
        }
    }

    fn poll(&mut self) -> Vec<Answer<Vec<NamedItem>>> {
        let mut out = std::mem::take(&mut self.ready);
        out.extend(self.answers.try_iter());
        out
    }

    fn pending(&self) -> usize {
        self.queued() + self.ready.len()
    }

    fn trouble(&self) -> Option<String> {
        let t = match self.shared.trouble.lock() {
            Ok(t) => t.clone(),
            Err(p) => p.into_inner().clone(),
        };
        t.map(|t| format!("captioner {t} ({} captures waiting)", self.pending()))
    }
}

impl Drop for Captioner {
    fn drop(&mut self) {
        self.shared.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        self.shared.wake.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_after_is_read_and_bounded() {
        assert_eq!(retry_after(" 2.5 "), Some(Duration::from_millis(2500)));
        assert_eq!(retry_after("0"), Some(Duration::ZERO));
        // absurd values wait at most the cap instead of panicking
        assert_eq!(retry_after("1e300"), Some(RETRY_AFTER_MAX));
        assert_eq!(retry_after("inf"), Some(RETRY_AFTER_MAX));
        assert_eq!(retry_after("-1"), None);
        assert_eq!(retry_after("NaN"), None);
        assert_eq!(retry_after("Wed, 21 Oct 2026 07:28:00 GMT"), None);
    }

    #[test]
    fn a_name_of_quotes_around_spaces_is_no_name() {
        // found by the `captioner_answer` fuzz target: `" "` among free text became an item
        // named " "
        let items = parse_answer("Products:\n- Oat milk\n- \" \"\n- \"*  *\", tea");
        let names: Vec<&str> = items.iter().map(|i| i.name.as_str()).collect();
        assert_eq!(names, ["Oat milk", "tea"]);
        assert!(items.iter().all(|i| !i.name.trim().is_empty()));
    }
}
