//! The bus: iceoryx2 publish-subscribe over shared memory, one place that creates every service.
//!
//! * IMU samples are the fixed-size [`ImuSample`] struct, written in place into a loaned sample.
//! * Camera frames are `[u8]` slices (JPEG) behind a [`FrameHeader`]; the source writes the bytes
//!   straight into a loaned shared-memory slice and every subscriber reads that same memory —
//!   no copy between source and stage ([`is_shared_memory`] lets a stage prove it).
//! * Stage outputs are protobuf bytes behind an [`OutputHeader`], encoded straight into the loan.
//!
//! Every publisher numbers its samples (+1 each); every subscriber runs a [`GapTracker`] that
//! logs and counts a jump instead of swallowing it. Publishers notify one bus-wide event service
//! ([`names::BUS_WAKE`]) after sending, so consumers sleep in a [`Waiter`] instead of spinning
//! (spinning on 2 cores gave 8 ms p99.9).
//!
//! Back-pressure: a full subscriber queue makes the publisher retry for up to
//! [`BusOptions::block_timeout`] (so `play --rate max` never drops a sample while its consumers
//! keep up), then drop that sample for that subscriber only — a hung stage cannot stall the
//! pipeline, and its gap shows in its counters. The health service (heartbeats, watermarks)
//! never blocks: a full queue loses its oldest beat, and the newest is what counts.
//!
//! iceoryx2's configuration is built here, never read from `config/iceoryx2.toml` in the
//! working directory, and each daemon instance (and each test) uses its own
//! [`BusOptions::prefix`] so instances never see each other's services.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use iceoryx2::port::BackpressureAction;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;

/// After a subscriber's queue stayed full for `block_timeout`, how long samples for it are
/// dropped without waiting (then it gets a full `block_timeout` again).
const DEGRADED_FOR: Duration = Duration::from_secs(5);

/// Notifier and listener ports of the bus-wide wake service (one per publisher / consumer).
const WAKE_PORTS: usize = 64;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use piggyback_proto::names::{self, Size, Stream};
use piggyback_proto::shm::{FrameHeader, ImuSample, OutputHeader};
use serde::{Deserialize, Serialize};

/// The iceoryx2 service flavour: inter-process shared memory, with ports that may move between
/// threads (the daemon builds its recorder and bridge before handing them to their threads).
pub type Svc = ipc_threadsafe::Service;

/// Errors of the bus. iceoryx2's errors are kept as their text: they are many distinct types.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BusError {
    #[error("bus: invalid {what} {value:?}: {reason}")]
    InvalidName { what: &'static str, value: String, reason: String },
    #[error("bus: cannot create the node {node:?}: {reason}")]
    Node { node: String, reason: String },
    #[error(
        "bus: cannot open service {service:?}: {reason} (another daemon with the same bus.prefix but other bus settings?)"
    )]
    Service { service: String, reason: String },
    #[error("bus: cannot create a {port} on {service:?}: {reason}")]
    Port { service: String, port: &'static str, reason: String },
    #[error("bus: send on {service:?} failed: {reason}")]
    Send { service: String, reason: String },
    #[error("bus: receive on {service:?} failed: {reason}")]
    Receive { service: String, reason: String },
    #[error(
        "bus: frame of {len} bytes exceeds bus.frame_max_bytes = {max}; raise it in the config"
    )]
    FrameTooLarge { len: usize, max: usize },
    #[error(
        "bus: a message of {len} bytes exceeds the {max} bytes declared for {service:?} (its stream's `size` in piggyback_proto::names; declare it `Size::Growable` if it has no bound)"
    )]
    TooLarge { service: &'static str, len: usize, max: usize },
    #[error("bus: cannot encode a {schema} message: {reason}")]
    Encode { schema: &'static str, reason: String },
    #[error("bus: wait failed: {reason}")]
    Wait { reason: String },
}

/// Bus settings (`[bus]` in the config). All processes of one daemon must use the same values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BusOptions {
    /// iceoryx2 `global.prefix`: isolates one daemon instance's services from another's.
    pub prefix: String,
    /// Queue length of each IMU subscriber (samples). 1024 = 20 s at 50 Hz.
    pub imu_buffer: usize,
    /// Queue length of each frame subscriber (frames).
    pub frame_buffer: usize,
    /// Largest encoded frame, bytes.
    pub frame_max_bytes: usize,
    /// The longest queue of a stream's subscriber (messages): a stream's is its declared rate
    /// × [`OUTPUT_QUEUE_S`], at least [`MIN_OUTPUT_QUEUE`], at most this. 64 = 6.4 s of the
    /// 10 Hz poses. Memory: a publisher of a growable stream keeps a reference count per slot
    /// of every segment it may grow to (255 × 8 B × subscribers × its queue), on the heap.
    pub output_buffer: usize,
    /// The first segment's slot of a growable stream's publisher, bytes; a larger message (a
    /// full trajectory or map) grows it. Bounded streams use their declared bound.
    pub output_max_bytes: usize,
    /// How long a publisher retries into a full subscriber queue before dropping for it.
    #[serde(with = "millis")]
    pub block_timeout: Duration,
    /// Subscribers per service (recorder, bridge, stages). Every queue's memory scales with it.
    pub max_subscribers: usize,
}

impl Default for BusOptions {
    fn default() -> Self {
        Self {
            prefix: "piggyback_".to_string(),
            imu_buffer: 1024,
            frame_buffer: 32,
            frame_max_bytes: 1 << 20,
            output_buffer: 64,
            output_max_bytes: 1 << 16,
            block_timeout: Duration::from_secs(2),
            max_subscribers: 16,
        }
    }
}

/// Serde helper: a `Duration` as integer milliseconds.
pub mod millis {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::time::Duration;

    pub fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(d.as_millis() as u64)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        Ok(Duration::from_millis(u64::deserialize(d)?))
    }
}

/// Counts sequence gaps of one subscription, per publisher (a service such as the health one
/// has several). A gap is logged once and counted, never hidden.
#[derive(Debug, Default, Clone)]
pub struct GapTracker {
    last_by: HashMap<u128, u64>,
    last: Option<u64>,
    pub received: u64,
    pub gaps: u64,
    pub missed: u64,
    /// A publisher restarted (its numbering began again).
    pub restarts: u64,
    pub first: Option<u64>,
}

impl GapTracker {
    /// Records `seq` from `publisher`; returns the samples lost just before it (0 if none).
    pub fn observe(&mut self, service: &str, publisher: u128, seq: u64) -> u64 {
        self.received += 1;
        self.first.get_or_insert(seq);
        let lost = match self.last_by.get(&publisher).copied() {
            Some(last) if Some(seq) == last.checked_add(1) => 0,
            Some(last) if seq > last => {
                let lost = seq - last - 1;
                self.gaps += 1;
                self.missed += lost;
                tracing::warn!(service, after = last, next = seq, lost, "sequence gap on the bus");
                lost
            }
            Some(last) => {
                self.restarts += 1;
                tracing::info!(service, last, next = seq, "publisher restarted its numbering");
                0
            }
            None => 0,
        };
        self.last_by.insert(publisher, seq);
        self.last = Some(seq);
        lost
    }

    pub fn last(&self) -> Option<u64> {
        self.last
    }
}

/// One participant of the bus (a node): the daemon, a stage thread or a stage process.
pub struct Bus {
    node: Node<Svc>,
    opts: BusOptions,
}

fn service_name(s: &str) -> Result<ServiceName, BusError> {
    ServiceName::new(s).map_err(|e| BusError::InvalidName {
        what: "service name",
        value: s.to_string(),
        reason: format!("{e:?}"),
    })
}

/// How long a subscriber of a stream may fall behind its declared rate before its publisher
/// waits on it (`bus.block_timeout`, then drops for it): 64 of the 10 Hz poses.
pub const OUTPUT_QUEUE_S: f64 = 6.4;

/// The shortest queue of a stream (a stream of a few messages a run: its end's burst, with
/// the loop-closed copies, fits many times over).
pub const MIN_OUTPUT_QUEUE: usize = 16;

/// Heartbeats a subscriber of [`names::BUS_HEALTH`] holds of each publisher: under a second of
/// a stage's (`RunnerOptions::heartbeat`, 100 ms), 40 ms of the source's at full speed (every
/// 5 ms). The queue overflows safely, dropping the oldest: only the newest matters (a
/// watermark, a state).
const HEALTH_QUEUE: usize = 8;

/// Publishers gone with samples unread that one subscriber keeps reading from (see
/// [`iceoryx2_config`]).
const EXPIRED_CONNECTIONS: usize = 8;

/// The iceoryx2 configuration of a bus with these options (never read from a file).
pub fn iceoryx2_config(opts: &BusOptions) -> Result<Config, BusError> {
    let mut config = Config::default();
    config.global.prefix =
        FileName::new(opts.prefix.as_bytes()).map_err(|e| BusError::InvalidName {
            what: "bus.prefix",
            value: opts.prefix.clone(),
            reason: format!("{e:?} (use letters, digits and '_')"),
        })?;
    // A subscriber keeps a slot for every publisher that left with samples it has not read
    // yet; iceoryx2's default of 128 makes each subscriber's connection table ~0.5 MB (the
    // daemon has some thirty). A publisher of ours leaves when its stage restarts: eight
    // gone at once, each with unread samples, is far beyond a crash loop, and a subscriber
    // borrows at most two samples, so no connection it still reads from is ever evicted.
    config.defaults.publish_subscribe.subscriber_expired_connection_buffer = EXPIRED_CONNECTIONS;
    Ok(config)
}

impl Bus {
    /// Joins the bus as `node_name`.
    pub fn open(node_name: &str, opts: &BusOptions) -> Result<Self, BusError> {
        let config = iceoryx2_config(opts)?;
        let name = NodeName::new(node_name).map_err(|e| BusError::InvalidName {
            what: "node name",
            value: node_name.to_string(),
            reason: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // The daemon and the stage runner own signals.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| BusError::Node {
                node: node_name.to_string(),
                reason: format!("{e:?}"),
            })?;
        Ok(Self { node, opts: opts.clone() })
    }

    pub fn options(&self) -> &BusOptions {
        &self.opts
    }

    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    fn wake_factory(
        &self,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Svc>, BusError> {
        let name = names::BUS_WAKE;
        self.node
            .service_builder(&service_name(name)?)
            .event()
            .max_listeners(WAKE_PORTS)
            .max_notifiers(WAKE_PORTS)
            .open_or_create()
            .map_err(|e| BusError::Service { service: name.into(), reason: format!("{e:?}") })
    }

    fn wake_notifier(&self) -> Result<Notifier<Svc>, BusError> {
        self.wake_factory()?.notifier_builder().create().map_err(|e| BusError::Port {
            service: names::BUS_WAKE.into(),
            port: "notifier",
            reason: format!("{e:?}"),
        })
    }

    /// A waiter that sleeps until anything is published on this bus.
    pub fn waiter(&self) -> Result<Waiter, BusError> {
        let listener =
            self.wake_factory()?.listener_builder().create().map_err(|e| BusError::Port {
                service: names::BUS_WAKE.into(),
                port: "listener",
                reason: format!("{e:?}"),
            })?;
        Ok(Waiter { listener })
    }

    fn backpressure(
        &self,
        service: &'static str,
    ) -> impl Fn(&iceoryx2::port::BackpressureInfo) -> BackpressureAction + Send + 'static {
        let limit = self.opts.block_timeout;
        // Receivers that already timed out once are dropped for at once while their queue stays
        // full: one dead or hung subscriber costs one `block_timeout`, not one per sample.
        let degraded = std::sync::Mutex::new(HashMap::<u128, Instant>::new());
        move |info| {
            let mut d = match degraded.lock() {
                Ok(d) => d,
                Err(p) => p.into_inner(),
            };
            if let Some(since) = d.get(&info.receiver_port_id) {
                if since.elapsed() < DEGRADED_FOR {
                    return BackpressureAction::DiscardData;
                }
                d.remove(&info.receiver_port_id);
            }
            if info.elapsed_time >= limit {
                d.insert(info.receiver_port_id, Instant::now());
                tracing::warn!(
                    service,
                    waited = ?info.elapsed_time,
                    receiver = info.receiver_port_id,
                    "a subscriber's queue stayed full; dropping samples for it for {DEGRADED_FOR:?}"
                );
                BackpressureAction::DiscardData
            } else {
                std::thread::sleep(Duration::from_micros(50));
                BackpressureAction::Retry
            }
        }
    }

    /// The IMU service, with the settings every participant must agree on.
    fn imu_factory(
        &self,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, ImuSample, ()>,
        BusError,
    > {
        let s = names::BUS_IMU;
        self.node
            .service_builder(&service_name(s)?)
            .publish_subscribe::<ImuSample>()
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(self.opts.imu_buffer)
            .max_subscribers(self.opts.max_subscribers)
            .max_publishers(2)
            .open_or_create()
            .map_err(|e| BusError::Service { service: s.into(), reason: format!("{e:?}") })
    }

    /// Publisher of raw IMU samples.
    pub fn imu_publisher(&self) -> Result<ImuPublisher, BusError> {
        let s = names::BUS_IMU;
        let factory = self.imu_factory()?;
        let publisher = factory
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(self.backpressure(s))
            .create()
            .map_err(|e| BusError::Port {
                service: s.into(),
                port: "publisher",
                reason: format!("{e:?}"),
            })?;
        Ok(ImuPublisher { publisher, wake: self.wake_notifier()?, seq: 0 })
    }

    /// Subscriber of raw IMU samples.
    pub fn imu_subscriber(&self) -> Result<ImuSubscriber, BusError> {
        let s = names::BUS_IMU;
        let factory = self.imu_factory()?;
        let subscriber =
            factory.subscriber_builder().buffer_size(self.opts.imu_buffer).create().map_err(
                |e| BusError::Port {
                    service: s.into(),
                    port: "subscriber",
                    reason: format!("{e:?}"),
                },
            )?;
        Ok(ImuSubscriber { subscriber, gaps: GapTracker::default() })
    }

    fn slice_factory<H: std::fmt::Debug + ZeroCopySend>(
        &self,
        s: &str,
        buffer: usize,
        max_publishers: usize,
        history: usize,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], H>,
        BusError,
    > {
        self.node
            .service_builder(&service_name(s)?)
            .publish_subscribe::<[u8]>()
            .user_header::<H>()
            // Heartbeats: the newest matter; a host busy for a while must not block them.
            .enable_safe_overflow(s == names::BUS_HEALTH)
            .subscriber_max_buffer_size(buffer)
            .max_subscribers(self.opts.max_subscribers)
            .max_publishers(max_publishers)
            .history_size(history)
            .open_or_create()
            .map_err(|e| BusError::Service { service: s.into(), reason: format!("{e:?}") })
    }

    /// Publishers a slice service allows: the health service has one per stage (and a dying
    /// incarnation beside its successor); others one, plus a restarting one.
    fn publishers_for(&self, service: &str) -> usize {
        if service == names::BUS_HEALTH { self.opts.max_subscribers * 2 } else { 2 }
    }

    /// Publisher of camera frames.
    pub fn frame_publisher(&self) -> Result<FramePublisher, BusError> {
        let s = names::BUS_FRAME;
        let factory = self.slice_factory::<FrameHeader>(s, self.opts.frame_buffer, 2, 0)?;
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(self.opts.frame_max_bytes)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(self.backpressure(s))
            .create()
            .map_err(|e| BusError::Port {
                service: s.into(),
                port: "publisher",
                reason: format!("{e:?}"),
            })?;
        Ok(FramePublisher {
            publisher,
            wake: self.wake_notifier()?,
            seq: 0,
            max: self.opts.frame_max_bytes,
        })
    }

    /// Subscriber of camera frames.
    pub fn frame_subscriber(&self) -> Result<FrameSubscriber, BusError> {
        let s = names::BUS_FRAME;
        let factory = self.slice_factory::<FrameHeader>(s, self.opts.frame_buffer, 2, 0)?;
        let subscriber =
            factory.subscriber_builder().buffer_size(self.opts.frame_buffer).create().map_err(
                |e| BusError::Port {
                    service: s.into(),
                    port: "subscriber",
                    reason: format!("{e:?}"),
                },
            )?;
        Ok(FrameSubscriber { service: s, subscriber, gaps: GapTracker::default(), gapless: true })
    }

    /// Publisher of protobuf messages on a bus service (a stage output, a side channel, the
    /// run control, the health service), its messages at most `size`, each subscriber's
    /// queue `queue` long.
    fn output_publisher(
        &self,
        service: &'static str,
        size: Size,
        queue: usize,
    ) -> Result<OutputPublisher, BusError> {
        let factory = self.slice_factory::<OutputHeader>(
            service,
            queue,
            self.publishers_for(service),
            history_for(service),
        )?;
        // A bounded stream keeps one fixed segment: iceoryx2 then keeps one segment's
        // bookkeeping per publisher, subscriber and connection instead of 255.
        let (slot, strategy, max) = match size {
            Size::Bounded(n) => (n, AllocationStrategy::Static, Some(n)),
            Size::Growable | Size::Setting => {
                (self.opts.output_max_bytes, AllocationStrategy::PowerOfTwo, None)
            }
        };
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(slot)
            .allocation_strategy(strategy)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(self.backpressure(service))
            .create()
            .map_err(|e| BusError::Port {
                service: service.into(),
                port: "publisher",
                reason: format!("{e:?}"),
            })?;
        Ok(OutputPublisher { service, publisher, wake: self.wake_notifier()?, seq: 0, max })
    }

    /// Subscriber of protobuf messages on a bus service, its queue `queue` long.
    fn output_subscriber(
        &self,
        service: &'static str,
        queue: usize,
    ) -> Result<OutputSubscriber, BusError> {
        let factory = self.slice_factory::<OutputHeader>(
            service,
            queue,
            self.publishers_for(service),
            history_for(service),
        )?;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(queue)
            .history_request(history_for(service))
            .create()
            .map_err(|e| BusError::Port {
                service: service.into(),
                port: "subscriber",
                reason: format!("{e:?}"),
            })?;
        Ok(OutputSubscriber { service, subscriber, gaps: GapTracker::default(), gapless: true })
    }

    /// Publisher of [`piggyback_proto::pb::StageStatus`] heartbeats on [`names::BUS_HEALTH`].
    pub fn health_publisher(&self) -> Result<OutputPublisher, BusError> {
        self.output_publisher(names::BUS_HEALTH, names::HEALTH_SIZE, HEALTH_QUEUE)
    }

    /// Subscriber of the heartbeats on [`names::BUS_HEALTH`]. They overflow by design (the
    /// newest matters): its gaps are not tracked.
    pub fn health_subscriber(&self) -> Result<OutputSubscriber, BusError> {
        let mut sub = self.output_subscriber(names::BUS_HEALTH, HEALTH_QUEUE)?;
        sub.gapless = false;
        Ok(sub)
    }

    /// Publisher of a stream (a stage output, a side channel, the run control).
    pub fn stream_publisher(&self, stream: &'static Stream) -> Result<OutputPublisher, BusError> {
        self.output_publisher(stream.bus, stream.size, self.stream_queue(stream))
    }

    /// Subscriber of a stream.
    pub fn stream_subscriber(&self, stream: &'static Stream) -> Result<OutputSubscriber, BusError> {
        self.output_subscriber(stream.bus, self.stream_queue(stream))
    }

    /// Each subscriber's queue of a stream, from the rate it declares: [`OUTPUT_QUEUE_S`] of
    /// its messages, at least [`MIN_OUTPUT_QUEUE`], at most `bus.output_buffer` (the ceiling
    /// wins). Every queue slot costs memory in each publisher, subscriber and connection of
    /// the stream.
    pub fn stream_queue(&self, stream: &Stream) -> usize {
        let q = (f64::from(stream.rate_hz) * OUTPUT_QUEUE_S).ceil() as usize;
        q.max(MIN_OUTPUT_QUEUE).min(self.opts.output_buffer).max(1)
    }
}

/// Samples a service keeps for late subscribers: the run control keeps its last message, so a
/// stage restarted in the middle of a run learns the run it is in (and its end, if past).
fn history_for(service: &str) -> usize {
    if service == names::CONTROL.bus { 1 } else { 0 }
}

/// Removes the shared-memory resources of bus nodes whose process died; returns how many.
pub fn cleanup_dead_nodes(opts: &BusOptions) -> Result<usize, BusError> {
    let config = iceoryx2_config(opts)?;
    let mut dead = Vec::new();
    Node::<Svc>::list(&config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| BusError::Node { node: "(list)".into(), reason: format!("{e:?}") })?;
    let mut removed = 0;
    for view in dead {
        match view.try_remove_stale_resources() {
            Ok(()) => removed += 1,
            Err(e) => tracing::warn!(error = ?e, "could not remove a dead bus node's resources"),
        }
    }
    if removed > 0 {
        tracing::info!(removed, "removed stale shared-memory resources of dead bus nodes");
    }
    Ok(removed)
}

/// Sleeps until something is published on the bus (any service) or a timeout passes.
///
/// One event service serves the whole bus: every publisher notifies it after each send, every
/// waiter listens. A stage may wake for a service it does not read (a few dozen times a
/// second at most); it then finds its queues empty and sleeps again.
pub struct Waiter {
    listener: Listener<Svc>,
}

impl Waiter {
    /// Returns once woken (draining the wake-ups) or after `timeout`.
    pub fn wait(&self, timeout: Duration) -> Result<(), BusError> {
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(_) => Ok(()),
            // A signal (SIGTERM to stop us) interrupted the sleep: the caller checks its flag.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(BusError::Wait { reason: format!("{e:?}") }),
        }
    }
}

pub struct ImuPublisher {
    publisher: Publisher<Svc, ImuSample, ()>,
    wake: Notifier<Svc>,
    seq: u64,
}

impl ImuPublisher {
    /// Publishes `sample`, stamping it with the next sequence number; returns that number.
    pub fn publish(&mut self, mut sample: ImuSample) -> Result<u64, BusError> {
        sample.seq = self.seq;
        let loan = self.publisher.loan_uninit().map_err(|e| BusError::Send {
            service: names::BUS_IMU.into(),
            reason: format!("{e:?}"),
        })?;
        loan.write_payload(sample).send().map_err(|e| BusError::Send {
            service: names::BUS_IMU.into(),
            reason: format!("{e:?}"),
        })?;
        let _ = self.wake.notify();
        self.seq += 1;
        Ok(sample.seq)
    }

    /// Samples published so far.
    pub fn published(&self) -> u64 {
        self.seq
    }
}

pub struct ImuSubscriber {
    subscriber: Subscriber<Svc, ImuSample, ()>,
    pub gaps: GapTracker,
}

impl ImuSubscriber {
    /// The next sample, if any (gaps are tracked).
    pub fn try_recv(&mut self) -> Result<Option<ImuSample>, BusError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => {
                let s = *sample.payload();
                self.gaps.observe(names::BUS_IMU, sample.header().publisher_id().value(), s.seq);
                Ok(Some(s))
            }
            Ok(None) => Ok(None),
            Err(e) => {
                Err(BusError::Receive { service: names::BUS_IMU.into(), reason: format!("{e:?}") })
            }
        }
    }
}

pub struct FramePublisher {
    publisher: Publisher<Svc, [u8], FrameHeader>,
    wake: Notifier<Svc>,
    seq: u64,
    max: usize,
}

impl FramePublisher {
    /// Publishes an encoded frame: one copy, from `data` into the loaned shared memory, which
    /// every subscriber then reads in place. Returns the sequence number.
    pub fn publish(&mut self, header: FrameHeader, data: &[u8]) -> Result<u64, BusError> {
        // SAFETY: the closure writes every one of the `data.len()` bytes.
        unsafe {
            self.publish_with(data.len(), |buf| {
                buf.write_copy_of_slice(data);
                header
            })
        }
    }

    /// Loans `len` bytes of shared memory and lets `fill` write the encoded frame straight into
    /// them (a camera driver or decoder writing in place: no copy at all), returning the
    /// frame's header, which is stamped after the fill.
    ///
    /// # Safety
    /// `fill` must initialise every one of the `len` bytes it is given.
    pub unsafe fn publish_with(
        &mut self,
        len: usize,
        fill: impl FnOnce(&mut [std::mem::MaybeUninit<u8>]) -> FrameHeader,
    ) -> Result<u64, BusError> {
        if len > self.max {
            return Err(BusError::FrameTooLarge { len, max: self.max });
        }
        let err = |e: &dyn std::fmt::Debug| BusError::Send {
            service: names::BUS_FRAME.into(),
            reason: format!("{e:?}"),
        };
        let mut loan = self.publisher.loan_slice_uninit(len).map_err(|e| err(&e))?;
        let mut header = fill(loan.payload_mut());
        header.seq = self.seq;
        *loan.user_header_mut() = header;
        // SAFETY: the caller's contract: `fill` initialised all `len` bytes.
        let loan = unsafe { loan.assume_init() };
        loan.send().map_err(|e| err(&e))?;
        let _ = self.wake.notify();
        self.seq += 1;
        Ok(header.seq)
    }

    pub fn published(&self) -> u64 {
        self.seq
    }
}

/// Header types of slice services carry their publisher's sequence number.
pub trait Sequenced {
    fn seq(&self) -> u64;
}

impl Sequenced for FrameHeader {
    fn seq(&self) -> u64 {
        self.seq
    }
}

impl Sequenced for OutputHeader {
    fn seq(&self) -> u64 {
        self.seq
    }
}

/// Subscriber of a `[u8]` service behind a header `H` (frames, stage outputs, health).
pub struct SliceSubscriber<H: std::fmt::Debug + ZeroCopySend + 'static> {
    service: &'static str,
    subscriber: Subscriber<Svc, [u8], H>,
    pub gaps: GapTracker,
    /// Every sample counts: a sequence gap is logged and counted (all but the heartbeats).
    gapless: bool,
}

/// Subscriber of camera frames.
pub type FrameSubscriber = SliceSubscriber<FrameHeader>;
/// Subscriber of stage outputs.
pub type OutputSubscriber = SliceSubscriber<OutputHeader>;
/// A received frame: header and the encoded bytes, still in shared memory.
pub type FrameSample = iceoryx2::sample::Sample<Svc, [u8], FrameHeader>;
/// A received stage output: header and protobuf bytes in shared memory.
pub type OutputSample = iceoryx2::sample::Sample<Svc, [u8], OutputHeader>;

impl<H: std::fmt::Debug + ZeroCopySend + Sequenced + 'static> SliceSubscriber<H> {
    /// The next sample, if any (gaps are tracked). The payload stays in shared memory for the
    /// sample's lifetime.
    pub fn try_recv(&mut self) -> Result<Option<iceoryx2::sample::Sample<Svc, [u8], H>>, BusError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => {
                if self.gapless {
                    let seq = sample.user_header().seq();
                    self.gaps.observe(self.service, sample.header().publisher_id().value(), seq);
                }
                Ok(Some(sample))
            }
            Ok(None) => Ok(None),
            Err(e) => {
                Err(BusError::Receive { service: self.service.into(), reason: format!("{e:?}") })
            }
        }
    }

    pub fn service(&self) -> &'static str {
        self.service
    }
}

pub struct OutputPublisher {
    service: &'static str,
    publisher: Publisher<Svc, [u8], OutputHeader>,
    wake: Notifier<Svc>,
    seq: u64,
    /// The stream's bound, bytes (none: growable).
    max: Option<usize>,
}

impl OutputPublisher {
    /// Encodes `msg` straight into a loaned slice and publishes it, its order key its time;
    /// returns the sequence number.
    pub fn publish<M: prost::Message + prost::Name>(
        &mut self,
        t_ns: u64,
        msg: &M,
    ) -> Result<u64, BusError> {
        self.publish_keyed(t_ns, t_ns, msg)
    }

    /// [`Self::publish`] with an order key of its own (`crate::schedule`).
    pub fn publish_keyed<M: prost::Message + prost::Name>(
        &mut self,
        t_ns: u64,
        key_ns: u64,
        msg: &M,
    ) -> Result<u64, BusError> {
        let service = self.service;
        self.send(t_ns, key_ns, msg.encoded_len(), |mut buf| {
            msg.encode(&mut buf)
                .map_err(|e| BusError::Encode { schema: service, reason: e.to_string() })
        })
    }

    /// Publishes an already encoded message of the service's schema (a recorded one, played
    /// back; its order key its time); returns the sequence number.
    pub fn publish_encoded(&mut self, t_ns: u64, data: &[u8]) -> Result<u64, BusError> {
        self.send(t_ns, t_ns, data.len(), |buf| {
            buf.copy_from_slice(data);
            Ok(())
        })
    }

    fn send(
        &mut self,
        t_ns: u64,
        key_ns: u64,
        len: usize,
        fill: impl FnOnce(&mut [u8]) -> Result<(), BusError>,
    ) -> Result<u64, BusError> {
        let seq = self.seq;
        let err = |e: &dyn std::fmt::Debug| BusError::Send {
            service: self.service.into(),
            reason: format!("{e:?}"),
        };
        if let Some(max) = self.max.filter(|&max| len > max) {
            return Err(BusError::TooLarge { service: self.service, len, max });
        }
        let mut loan = self.publisher.loan_slice(len).map_err(|e| err(&e))?;
        *loan.user_header_mut() = OutputHeader { t_ns, seq, key_ns };
        fill(loan.payload_mut())?;
        loan.send().map_err(|e| err(&e))?;
        let _ = self.wake.notify();
        self.seq += 1;
        Ok(seq)
    }

    pub fn service(&self) -> &'static str {
        self.service
    }

    pub fn published(&self) -> u64 {
        self.seq
    }

    /// Connects subscribers that joined since the last send and hands them the history.
    pub fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        if let Err(e) = self.publisher.update_connections() {
            tracing::debug!(service = self.service, error = ?e, "updating connections failed");
        }
    }
}

/// True when `ptr` lies in a shared-memory mapping of this process (`/dev/shm`): the proof that
/// a payload is read in place, not copied onto the heap.
pub fn is_shared_memory(ptr: *const u8) -> bool {
    use std::sync::Mutex;
    // The `/dev/shm` ranges of this process, re-read only when an address falls outside them
    // (a new segment was mapped), so a stage pays for `/proc/self/maps` a few times, not per frame.
    static RANGES: Mutex<Vec<(usize, usize)>> = Mutex::new(Vec::new());
    let addr = ptr as usize;
    let inside = |r: &[(usize, usize)]| r.iter().any(|&(lo, hi)| lo <= addr && addr < hi);
    let mut ranges = match RANGES.lock() {
        Ok(r) => r,
        Err(p) => p.into_inner(),
    };
    if inside(&ranges) {
        return true;
    }
    *ranges = shm_ranges();
    inside(&ranges)
}

/// Address ranges of this process's mappings of files under `/dev/shm`.
fn shm_ranges() -> Vec<(usize, usize)> {
    let Ok(maps) = std::fs::read_to_string("/proc/self/maps") else {
        return Vec::new();
    };
    maps.lines()
        .filter_map(|line| {
            let mut parts = line.split_whitespace();
            let range = parts.next()?;
            let path = parts.nth(4).unwrap_or("");
            if !path.starts_with("/dev/shm/") {
                return None;
            }
            let (lo, hi) = range.split_once('-')?;
            Some((usize::from_str_radix(lo, 16).ok()?, usize::from_str_radix(hi, 16).ok()?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use piggyback_proto::pb;

    fn bus(tag: &str) -> Bus {
        let opts = BusOptions {
            prefix: format!("pbu_{tag}_{}_", std::process::id()),
            ..Default::default()
        };
        Bus::open("test", &opts).unwrap()
    }

    fn receive_all(sub: &mut OutputSubscriber) -> Vec<pb::Trajectory> {
        let mut got = Vec::new();
        while let Some(s) = sub.try_recv().unwrap() {
            got.push(prost::Message::decode(s.payload()).unwrap());
        }
        got
    }

    fn trajectory(poses: usize) -> pb::Trajectory {
        pb::Trajectory {
            run_id: "r".into(),
            poses: (0..poses)
                .map(|i| pb::Pose2D { t_ns: i as u64, x: i as f64, ..Default::default() })
                .collect(),
            ..Default::default()
        }
    }

    #[test]
    fn a_bounded_stream_refuses_a_message_over_its_bound_and_carries_one_at_it() {
        static S: Stream = Stream {
            name: "bounded",
            bus: "piggyback/test/bounded",
            mcap: "/test/bounded",
            fleet: None,
            schema: "piggyback.v1.Trajectory",
            size: Size::Bounded(256),
            rate_hz: 0,
        };
        let bus = bus("bounded");
        let mut publisher = bus.stream_publisher(&S).unwrap();
        let mut sub = bus.stream_subscriber(&S).unwrap();
        let fits = (1..100).map(trajectory).take_while(|t| prost::Message::encoded_len(t) <= 256);
        let at_bound = fits.last().unwrap();
        publisher.publish(1, &at_bound).unwrap();
        let over = trajectory(at_bound.poses.len() + 1);
        let len = prost::Message::encoded_len(&over);
        match publisher.publish(2, &over) {
            Err(BusError::TooLarge { service, len: l, max: 256 }) => {
                assert_eq!((service, l), (S.bus, len));
            }
            other => panic!("not refused: {other:?}"),
        }
        // The refusal costs nothing: the next message goes out, numbered on.
        publisher.publish(3, &trajectory(1)).unwrap();
        let got = receive_all(&mut sub);
        assert_eq!(got, vec![at_bound, trajectory(1)]);
    }

    #[test]
    fn a_growable_stream_carries_a_message_many_times_its_first_segment() {
        static S: Stream = Stream {
            name: "growable",
            bus: "piggyback/test/growable",
            mcap: "/test/growable",
            fleet: None,
            schema: "piggyback.v1.Trajectory",
            size: Size::Growable,
            rate_hz: 0,
        };
        let bus = bus("growable");
        let mut publisher = bus.stream_publisher(&S).unwrap();
        let mut sub = bus.stream_subscriber(&S).unwrap();
        let big = trajectory(20_000);
        assert!(prost::Message::encoded_len(&big) > 4 * BusOptions::default().output_max_bytes);
        publisher.publish(1, &trajectory(3)).unwrap();
        publisher.publish(2, &big).unwrap();
        assert_eq!(receive_all(&mut sub), vec![trajectory(3), big]);
    }

    #[test]
    fn a_streams_queue_is_its_rate_over_six_seconds_within_the_bounds() {
        let bus = bus("queues");
        // 10 Hz × 6.4 s; the per-frame streams at the longest; the per-run and per-capture
        // streams at the shortest
        assert_eq!(bus.stream_queue(&names::POSE), 64);
        assert_eq!(bus.stream_queue(&names::CAMERA_INFO), BusOptions::default().output_buffer);
        assert_eq!(bus.stream_queue(&names::CAPTURE), MIN_OUTPUT_QUEUE);
        assert_eq!(bus.stream_queue(&names::TRAJECTORY_REFINED), MIN_OUTPUT_QUEUE);
        // `bus.output_buffer` is the ceiling, below the floor too
        let opts = BusOptions {
            prefix: format!("pbu_q2_{}_", std::process::id()),
            output_buffer: 4,
            ..Default::default()
        };
        let small = Bus::open("test", &opts).unwrap();
        assert_eq!(small.stream_queue(&names::POSE), 4);
        assert_eq!(small.stream_queue(&names::CAPTURE), 4);
    }

    #[test]
    fn every_bounded_stream_holds_its_fullest_message() {
        // Every field set, names and ids far longer than any the daemon makes (a run id is
        // `<store>-<robot>-<seconds>`, a frame id a REP-105 name).
        let long = |n: usize| "x".repeat(n);
        let bound = |s: &Stream| match s.size {
            Size::Bounded(max) => max,
            other => panic!("{} is {other:?}", s.name),
        };
        let pose = pb::Pose2D {
            t_ns: u64::MAX,
            x: f64::MAX,
            y: f64::MAX,
            yaw: f64::MAX,
            covariance: vec![f64::MAX; 9],
            frame_id: long(256),
            yaw_rate_bias: Some(f64::MAX),
        };
        let fullest: [(&Stream, usize); 5] = [
            (&names::POSE, prost::Message::encoded_len(&pose)),
            (
                &names::VELOCITY,
                prost::Message::encoded_len(&pb::Velocity2D {
                    t_ns: u64::MAX,
                    vx: f64::MAX,
                    vy: f64::MAX,
                    covariance: vec![f64::MAX; 4],
                    frame_id: long(256),
                }),
            ),
            (
                &names::CAMERA_INFO,
                prost::Message::encoded_len(&pb::CameraInfo {
                    t_ns: u64::MAX,
                    width: u32::MAX,
                    height: u32::MAX,
                    fx: f64::MAX,
                    fy: f64::MAX,
                    cx: f64::MAX,
                    cy: f64::MAX,
                    base_t_optical: Some(pb::Vector3 { x: 1.0, y: 1.0, z: 1.0 }),
                    base_q_optical: Some(pb::Quaternion { w: 1.0, x: 1.0, y: 1.0, z: 1.0 }),
                }),
            ),
            (
                &names::CAPTURE,
                prost::Message::encoded_len(&pb::Capture {
                    id: u64::MAX,
                    t_ns: u64::MAX,
                    pose: Some(pose.clone()),
                    frame_t_ns: u64::MAX,
                    frame_seq: u64::MAX,
                    run_id: long(1024),
                    image: long(2048),
                    sha256: long(64),
                }),
            ),
            (
                &names::CONTROL,
                prost::Message::encoded_len(&pb::RunEvent {
                    run_id: long(1024),
                    t_ns: u64::MAX,
                    kind: pb::run_event::Kind::Ended as i32,
                    reason: long(4096),
                }),
            ),
        ];
        for (stream, len) in fullest {
            assert!(len <= bound(stream), "{}: {len} B against {} B", stream.name, bound(stream));
        }
        let status = pb::StageStatus {
            name: long(256),
            mode: long(64),
            last_error: long(names::MAX_ERROR_BYTES),
            outputs: (0..32)
                .map(|_| pb::StreamDecl {
                    name: long(64),
                    bus: long(128),
                    mcap: long(128),
                    fleet: long(64),
                    schema: long(128),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        };
        let Size::Bounded(health) = names::HEALTH_SIZE else { panic!("health is not bounded") };
        assert!(prost::Message::encoded_len(&status) <= health);
    }
}
