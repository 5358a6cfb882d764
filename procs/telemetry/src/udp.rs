//! The UDP side of the MAVLink intake: one receiver thread per link.
//!
//! **Threading.** The stage's main thread blocks in the iceoryx2 WaitSet of its
//! [`Runtime`](showguard_shared::runtime::Runtime), which waits on event listeners and a
//! tick, not on arbitrary file descriptors. So each listen socket gets a thread that blocks
//! in `recv_from` (no polling; a 200 ms read timeout only lets it notice shutdown), stamps
//! the datagram with CLOCK_MONOTONIC, and pushes it into a bounded crossbeam channel. It
//! then wakes the main loop through a private iceoryx2 event (`<ns>/telemetry/intake/ev`),
//! but only when no wake-up is pending (an atomic flag the main loop clears before it
//! drains the channel), so a burst of datagrams costs one notification, not one per
//! packet. The main thread runs the whole intake (parsing, checks, detectors) and
//! publishes; the receiver threads only copy bytes, so the socket buffer is emptied as fast
//! as the kernel fills it. A full channel (the main thread more than 65,536 datagrams
//! behind) drops the datagram and counts it as `queue_full`: the one way the stage itself
//! can lose a packet the kernel delivered.
//!
//! Each socket asks for `telemetry.recv_buffer_bytes` of receive buffer (`SO_RCVBUFFORCE`
//! when permitted, else `SO_RCVBUF`, which the kernel caps at `net.core.rmem_max`); the
//! size obtained is logged.

use crossbeam::channel::{Receiver, Sender, TrySendError, bounded};
use iceoryx2::prelude::*;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

/// Datagrams the channel holds before the receiver threads drop (and count) new ones.
pub const QUEUE: usize = 1 << 16;

/// One received datagram.
#[derive(Debug, Clone)]
pub struct Datagram {
    /// The link (index of the listen address).
    pub link: usize,
    /// The bytes.
    pub bytes: Vec<u8>,
    /// CLOCK_MONOTONIC at receipt, ns.
    pub t_ns: u64,
}

/// Counters of the receiver threads.
#[derive(Debug, Default)]
pub struct RxStats {
    /// Datagrams read from the sockets.
    pub received: AtomicU64,
    /// Datagrams dropped because the channel was full.
    pub queue_full: AtomicU64,
    /// `recv_from` errors other than timeouts.
    pub errors: AtomicU64,
}

/// Errors starting the receivers.
#[derive(Debug, thiserror::Error)]
pub enum UdpError {
    /// A socket could not be bound.
    #[error("cannot listen on udp:{addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The error.
        source: std::io::Error,
    },
    /// A thread could not be spawned.
    #[error("cannot start a receiver thread: {0}")]
    Thread(std::io::Error),
}

/// How the receiver threads wake the main loop: an iceoryx2 event service.
#[derive(Debug, Clone)]
pub struct WakeSpec {
    /// Bus namespace.
    pub namespace: String,
    /// Full event service name.
    pub service: String,
    /// Node name (the stage's, so the supervisor's dead-node cleanup covers it).
    pub node: String,
}

/// The running receiver threads.
pub struct Receivers {
    /// The datagrams, oldest first.
    pub rx: Receiver<Datagram>,
    /// Set by the threads when they notified; cleared by the main loop before draining.
    pub pending: Arc<AtomicBool>,
    /// The counters.
    pub stats: Arc<RxStats>,
    /// The bound addresses (port 0 resolved).
    pub local: Vec<SocketAddr>,
    /// Receive buffer size obtained per socket, bytes (as `SO_RCVBUF` reports it).
    pub rcvbuf: Vec<usize>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Drop for Receivers {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Sets the receive buffer; returns the size the kernel reports.
pub fn set_recv_buffer(sock: &UdpSocket, bytes: usize) -> usize {
    use nix::sys::socket::{getsockopt, setsockopt, sockopt};
    if setsockopt(sock, sockopt::RcvBufForce, &bytes).is_err() {
        let _ = setsockopt(sock, sockopt::RcvBuf, &bytes);
    }
    getsockopt(sock, sockopt::RcvBuf).unwrap_or(0)
}

fn notifier(
    w: &WakeSpec,
) -> Option<(
    Node<ipc::Service>,
    iceoryx2::port::notifier::Notifier<ipc::Service>,
)> {
    let name = NodeName::new(&w.node).ok()?;
    let node = NodeBuilder::new().name(&name).create::<ipc::Service>().ok()?;
    let svc = ServiceName::new(&w.service).ok()?;
    let ev = node.service_builder(&svc).event().open_or_create().ok()?;
    let n = ev.notifier_builder().create().ok()?;
    Some((node, n))
}

/// Binds every address and starts its receiver thread.
pub fn start(addrs: &[SocketAddr], rcvbuf: usize, wake: Option<WakeSpec>) -> Result<Receivers, UdpError> {
    let (tx, rx) = bounded(QUEUE);
    let pending = Arc::new(AtomicBool::new(false));
    let stats = Arc::new(RxStats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let mut out = Receivers {
        rx,
        pending: pending.clone(),
        stats: stats.clone(),
        local: Vec::new(),
        rcvbuf: Vec::new(),
        stop: stop.clone(),
        threads: Vec::new(),
    };
    for (link, &addr) in addrs.iter().enumerate() {
        let sock = UdpSocket::bind(addr).map_err(|source| UdpError::Bind { addr, source })?;
        let got = set_recv_buffer(&sock, rcvbuf);
        let local = sock.local_addr().unwrap_or(addr);
        tracing::info!(link, %local, rcvbuf = got, "listening for MAVLink");
        if got < rcvbuf {
            tracing::warn!(
                link,
                asked = rcvbuf,
                got,
                "smaller socket receive buffer than configured (net.core.rmem_max)"
            );
        }
        out.local.push(local);
        out.rcvbuf.push(got);
        let _ = sock.set_read_timeout(Some(Duration::from_millis(200)));
        let (tx, pending, stats, stop, wake) = (
            tx.clone(),
            pending.clone(),
            stats.clone(),
            stop.clone(),
            wake.clone(),
        );
        let t = std::thread::Builder::new()
            .name(format!("mavlink-rx-{link}"))
            .spawn(move || receive(link, sock, tx, pending, stats, stop, wake))
            .map_err(UdpError::Thread)?;
        out.threads.push(t);
    }
    Ok(out)
}

fn receive(
    link: usize,
    sock: UdpSocket,
    tx: Sender<Datagram>,
    pending: Arc<AtomicBool>,
    stats: Arc<RxStats>,
    stop: Arc<AtomicBool>,
    wake: Option<WakeSpec>,
) {
    let ports = wake.as_ref().and_then(notifier);
    if wake.is_some() && ports.is_none() {
        tracing::error!(
            link,
            "no intake wake-up event: datagrams are handled on the tick only"
        );
    }
    let mut buf = vec![0u8; 65_536];
    while !stop.load(Ordering::Relaxed) {
        match sock.recv_from(&mut buf) {
            Ok((n, _peer)) => {
                stats.received.fetch_add(1, Ordering::Relaxed);
                let d = Datagram {
                    link,
                    bytes: buf[..n].to_vec(),
                    t_ns: showguard_shared::ipc::monotonic_ns(),
                };
                match tx.try_send(d) {
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) => {
                        stats.queue_full.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(TrySendError::Disconnected(_)) => return,
                }
                if !pending.swap(true, Ordering::AcqRel)
                    && let Some((_, n)) = &ports
                    && n.notify().is_err()
                {
                    stats.errors.fetch_add(1, Ordering::Relaxed);
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                // E.g. ECONNREFUSED echoes of ICMP errors: count and go on.
                stats.errors.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(link, "recv_from: {e}");
            }
        }
    }
}
