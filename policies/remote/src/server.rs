//! `h2r serve`: any h2r policy behind openpi's websocket protocol, so that robot code or another
//! simulator can call it (openpi-client's `WebsocketClientPolicy` works unchanged). One thread and
//! one policy instance per connection; `GET /healthz` answers `OK`; an API key, when set, is
//! checked against `Authorization: Api-Key …`; a malformed or oversized request is answered with a
//! text frame naming the fault, then the connection is closed (code 1011, or 1009 for size), as
//! openpi's server does with a traceback.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use h2r_policy::{EpisodeContext, Observation, Policy, PrivilegedEpisode};
use tungstenite::handshake::server::{ErrorResponse, Request as HttpRequest, Response as HttpResponse};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use crate::msgpack_numpy::{pack, unpack};
use crate::protocol::{decode_request, encode_actions, ServerSpec};

/// Builds the served policy: once for the metadata, then once per connection.
pub type PolicyFactory = dyn Fn() -> Result<Box<dyn Policy>, String> + Send + Sync;

/// How `h2r serve` runs.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Required in `Authorization: Api-Key …` when set.
    pub api_key: Option<String>,
    /// The largest request, bytes.
    pub max_message: usize,
    /// Connections served at once; more are answered HTTP 503.
    pub max_clients: usize,
    /// A connection that sends nothing for this long is closed.
    pub idle_timeout: Duration,
    /// Print one line per connection to stderr.
    pub log: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            api_key: None,
            max_message: 64 << 20,
            max_clients: 64,
            idle_timeout: Duration::from_secs(600),
            log: true,
        }
    }
}

/// A bound server, not yet serving.
pub struct Server {
    listener: TcpListener,
    spec: ServerSpec,
    factory: Arc<PolicyFactory>,
    opts: ServeOptions,
}

impl Server {
    /// Builds the policy once (its errors come out here, before anything listens for clients) and
    /// takes the listener.
    pub fn new(listener: TcpListener, factory: Arc<PolicyFactory>, opts: ServeOptions) -> Result<Self, String> {
        let probe = factory()?;
        let inputs = probe.inputs();
        if inputs.retrieval {
            return Err(format!(
                "policy `{}` retrieves its demonstration from the harness's training episodes, which the protocol \
                 cannot carry; evaluate it in process",
                probe.name()
            ));
        }
        let spec = ServerSpec::for_policy(inputs, probe.name(), probe.checkpoint().as_deref());
        Ok(Self { listener, spec, factory, opts })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// What the metadata frame says.
    #[must_use]
    pub fn spec(&self) -> &ServerSpec {
        &self.spec
    }

    /// Serves until the process ends.
    pub fn run(self) -> std::io::Result<()> {
        let active = Arc::new(AtomicUsize::new(0));
        let meta = Arc::new(pack(&self.spec.to_metadata()));
        let shared = Arc::new((self.spec, self.factory, self.opts));
        for stream in self.listener.incoming() {
            let Ok(stream) = stream else { continue };
            let (active, meta, shared) = (active.clone(), meta.clone(), shared.clone());
            std::thread::spawn(move || {
                let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_else(|_| "?".into());
                let (spec, factory, opts) = &*shared;
                if let Err(e) = connection(stream, &active, &meta, spec, factory.as_ref(), opts) {
                    if opts.log {
                        eprintln!("h2r serve: {peer}: {e}");
                    }
                }
            });
        }
        Ok(())
    }
}

/// Releases a connection's slot however it ends.
struct Slot<'a>(&'a AtomicUsize);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

fn http_reply(stream: &mut TcpStream, status: &str, body: &str) {
    let _ = write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.flush();
}

/// Peeks at the request head (without taking it) until its blank line: whether it is a plain
/// `GET /healthz`.
fn is_health_check(stream: &TcpStream) -> Result<Option<usize>, String> {
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut buf = vec![0u8; 16 << 10];
    loop {
        let n = stream.peek(&mut buf).map_err(|e| format!("reading the request: {e}"))?;
        if n == 0 {
            return Err("closed before sending a request".into());
        }
        if let Some(end) = buf[..n].windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&buf[..end]).to_ascii_lowercase();
            let first = head.lines().next().unwrap_or_default();
            let health = first.starts_with("get /healthz ") && !head.contains("upgrade: websocket");
            return Ok(health.then_some(end + 4));
        }
        if n == buf.len() {
            return Err("a request head over 16 KiB".into());
        }
        if Instant::now() > deadline {
            return Err("no complete request within 10 s".into());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn same_key(given: &str, want: &str) -> bool {
    // Constant time in the key's content.
    given.len() == want.len() && given.bytes().zip(want.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
}

fn connection(
    mut stream: TcpStream,
    active: &AtomicUsize,
    meta: &[u8],
    spec: &ServerSpec,
    factory: &PolicyFactory,
    opts: &ServeOptions,
) -> Result<(), String> {
    let _ = stream.set_nodelay(true);
    stream.set_read_timeout(Some(Duration::from_secs(10))).map_err(|e| e.to_string())?;
    stream.set_write_timeout(Some(Duration::from_secs(30))).map_err(|e| e.to_string())?;
    match is_health_check(&stream) {
        Ok(Some(len)) => {
            let mut head = vec![0u8; len];
            let _ = stream.read_exact(&mut head);
            http_reply(&mut stream, "200 OK", "OK\n");
            return Ok(());
        }
        Ok(None) => {}
        Err(e) => {
            http_reply(&mut stream, "400 Bad Request", &format!("{e}\n"));
            return Err(e);
        }
    }
    if active.fetch_add(1, Ordering::SeqCst) >= opts.max_clients {
        active.fetch_sub(1, Ordering::SeqCst);
        http_reply(&mut stream, "503 Service Unavailable", &format!("over {} connections\n", opts.max_clients));
        return Err(format!("refused: already {} connections", opts.max_clients));
    }
    let _slot = Slot(active);
    let key = opts.api_key.clone();
    let check = move |req: &HttpRequest, resp: HttpResponse| -> Result<HttpResponse, ErrorResponse> {
        let Some(want) = &key else { return Ok(resp) };
        let given = req.headers().get("authorization").and_then(|v| v.to_str().ok()).unwrap_or_default();
        if given.strip_prefix("Api-Key ").is_some_and(|k| same_key(k, want)) {
            Ok(resp)
        } else {
            let mut r = ErrorResponse::new(Some("wrong or missing API key (Authorization: Api-Key …)\n".into()));
            *r.status_mut() = tungstenite::http::StatusCode::UNAUTHORIZED;
            Err(r)
        }
    };
    let config =
        WebSocketConfig::default().max_message_size(Some(opts.max_message)).max_frame_size(Some(opts.max_message));
    let mut spare = stream.try_clone().map_err(|e| e.to_string())?;
    let mut ws = match tungstenite::accept_hdr_with_config(stream, check, Some(config)) {
        Ok(ws) => ws,
        // The refusal (401) is already written.
        Err(tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r))) => {
            return Err(format!("handshake refused: HTTP {}", r.status()))
        }
        Err(e) => {
            http_reply(&mut spare, "400 Bad Request", &format!("not a websocket handshake: {e}\n"));
            return Err(format!("handshake: {e}"));
        }
    };
    drop(spare);
    ws.send(Message::binary(meta.to_vec())).map_err(|e| format!("sending the metadata: {e}"))?;
    let mut policy = match factory() {
        Ok(p) => p,
        Err(e) => return refuse(&mut ws, CloseCode::Error, &format!("cannot build the policy: {e}")),
    };
    if opts.log {
        eprintln!("h2r serve: {}: connected", ws.get_ref().peer_addr().map(|a| a.to_string()).unwrap_or_default());
    }
    let mut started = false;
    loop {
        ws.get_mut().set_read_timeout(Some(opts.idle_timeout)).map_err(|e| e.to_string())?;
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Capacity(e)) => {
                return refuse(&mut ws, CloseCode::Size, &format!("the request is too large: {e}"));
            }
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
            {
                let _ = ws.close(Some(CloseFrame { code: CloseCode::Normal, reason: "idle".into() }));
                let _ = ws.flush();
                return Err(format!("idle for {} s: closed", opts.idle_timeout.as_secs()));
            }
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => return Ok(()),
            Err(tungstenite::Error::Protocol(e)) => {
                return refuse(&mut ws, CloseCode::Protocol, &format!("not a websocket frame: {e}"));
            }
            Err(e) => return Err(format!("the connection broke: {e}")),
        };
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                return refuse(&mut ws, CloseCode::Error, "requests are binary msgpack frames; got a text frame");
            }
            Message::Close(_) => return Ok(()),
            _ => continue,
        };
        let answered = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            answer(&bytes, spec, policy.as_mut(), &mut started)
        }))
        .unwrap_or_else(|panic| {
            let text = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(format!("the policy panicked: {text}"))
        });
        match answered {
            Ok(reply) => ws.send(Message::binary(pack(&reply))).map_err(|e| format!("sending the reply: {e}"))?,
            Err(e) => return refuse(&mut ws, CloseCode::Error, &e),
        }
    }
}

/// Sends `message` as a text frame, closes with `code`, and returns the message as the error.
fn refuse(ws: &mut WebSocket<TcpStream>, code: CloseCode, message: &str) -> Result<(), String> {
    let _ = ws.send(Message::text(message));
    let _ = ws.close(Some(CloseFrame { code, reason: "request refused; the reason is in the previous frame".into() }));
    let _ = ws.flush();
    // Let the client read both frames before the socket goes.
    let _ = ws.get_mut().set_read_timeout(Some(Duration::from_secs(2)));
    while ws.read().is_ok() {}
    Err(message.to_string())
}

/// One request: reset on an episode's first (or the connection's first), then act.
fn answer(bytes: &[u8], spec: &ServerSpec, policy: &mut dyn Policy, started: &mut bool) -> Result<rmpv::Value, String> {
    let v = unpack(bytes).map_err(|e| format!("the request is {e}"))?;
    let r = decode_request(&v, &spec.inputs)?;
    let t0 = Instant::now();
    if r.episode_start || !*started {
        let facts = match (&r.start.task_json, &r.start.spec_json) {
            (Some(t), Some(s)) => Some(h2r_scenes::EpisodeFacts {
                task: serde_json::from_str(t).map_err(|e| format!("`h2r/task` is not a task: {e}"))?,
                spec: serde_json::from_str(s).map_err(|e| format!("`h2r/episode_spec` is not an episode spec: {e}"))?,
            }),
            _ if spec.inputs.privileged_state => {
                return Err("the policy reads privileged state: the episode's first request needs `h2r/task` and \
                            `h2r/episode_spec` (and `h2r/episode_start: true`)"
                    .into())
            }
            _ => None,
        };
        let ctx = EpisodeContext {
            instruction: r.start.instruction.as_deref(),
            human_video: r.start.human_video.as_ref(),
            noise_seed: r.start.noise_seed,
        };
        let privileged = facts.as_ref().map(PrivilegedEpisode::new);
        policy.reset(&ctx, privileged.as_ref()).map_err(|e| e.to_string())?;
        *started = true;
    }
    let obs = Observation {
        frame: r.frame,
        time_s: r.time_s,
        robot_rgb: r.robot_rgb.as_ref(),
        proprio: r.proprio.as_ref(),
        privileged: r.privileged.as_ref(),
    };
    let actions = policy.act(&obs).map_err(|e| e.to_string())?;
    if actions.is_empty() {
        return Err("the policy returned no action".into());
    }
    Ok(encode_actions(&actions, policy.done(), t0.elapsed().as_secs_f64() * 1e3))
}
