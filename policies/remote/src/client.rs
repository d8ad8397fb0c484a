//! `--policy ws://HOST:PORT`: a policy served over openpi's websocket protocol, as an h2r
//! [`Policy`]. One connection per instance (each evaluation worker owns one); any failure — no
//! answer in time, a closed connection, a traceback, a malformed or out-of-range chunk — is that
//! episode's `policy_error: …`, the connection is dropped, and the next episode connects again.

use std::io::ErrorKind;
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use h2r_policy::{Action, EpisodeContext, Observation, Policy, PolicyError, PolicyInputs, PrivilegedEpisode};
use tungstenite::client::IntoClientRequest;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::msgpack_numpy::{pack, unpack};
use crate::protocol::{decode_actions, decode_done, encode_observation, EpisodeStart, ServerSpec};

/// How `h2r eval` talks to a policy server.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WsOptions {
    /// The TCP connect, the websocket handshake and the metadata frame, each.
    pub connect_timeout: Duration,
    /// From sending an observation to the whole reply.
    pub request_timeout: Duration,
    /// The largest message either way, bytes.
    pub max_message: usize,
    /// Actions of each chunk executed before asking again (`None`: the server's `h2r/execute`,
    /// else the whole chunk).
    pub execute: Option<usize>,
    /// Sent as `Authorization: Api-Key …`.
    pub api_key: Option<String>,
}

impl Default for WsOptions {
    fn default() -> Self {
        Self {
            connect_timeout: Duration::from_secs(10),
            request_timeout: Duration::from_secs(60),
            max_message: 64 << 20,
            execute: None,
            api_key: None,
        }
    }
}

/// Whether a policy name is a server address.
#[must_use]
pub fn is_remote(name: &str) -> bool {
    name.starts_with("ws://") || name.starts_with("wss://")
}

struct Conn {
    ws: WebSocket<TcpStream>,
}

fn timed_out(e: &std::io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut)
}

fn secs(d: Duration) -> String {
    format!("{:.3} s", d.as_secs_f64()).replace(".000 s", " s")
}

impl Conn {
    /// Connects, shakes hands and reads the metadata frame.
    fn open(url: &str, opts: &WsOptions) -> Result<(Self, ServerSpec), String> {
        if url.starts_with("wss://") {
            return Err("wss:// (TLS) is not supported; serve on ws:// behind a TLS proxy".into());
        }
        let mut request = url.into_client_request().map_err(|e| format!("not a websocket URL: {e}"))?;
        let uri = request.uri().clone();
        let host = uri.host().ok_or("the URL names no host")?.trim_start_matches('[').trim_end_matches(']');
        let port = uri.port_u16().unwrap_or(80);
        if let Some(key) = &opts.api_key {
            let value = format!("Api-Key {key}")
                .parse()
                .map_err(|_| "the API key holds characters a header cannot".to_string())?;
            request.headers_mut().insert("Authorization", value);
        }
        let addrs: Vec<_> =
            (host, port).to_socket_addrs().map_err(|e| format!("cannot resolve {host}: {e}"))?.collect();
        let mut last = format!("{host}:{port} resolves to no address");
        let mut stream = None;
        for a in addrs {
            match TcpStream::connect_timeout(&a, opts.connect_timeout) {
                Ok(s) => {
                    stream = Some(s);
                    break;
                }
                Err(e) if timed_out(&e) => last = format!("no connection to {a} within {}", secs(opts.connect_timeout)),
                Err(e) => last = format!("cannot connect to {a}: {e}"),
            }
        }
        let stream = stream.ok_or(last)?;
        let _ = stream.set_nodelay(true);
        stream.set_read_timeout(Some(opts.connect_timeout)).map_err(|e| e.to_string())?;
        stream.set_write_timeout(Some(opts.request_timeout)).map_err(|e| e.to_string())?;
        let config =
            WebSocketConfig::default().max_message_size(Some(opts.max_message)).max_frame_size(Some(opts.max_message));
        let (ws, _) = tungstenite::client::client_with_config(request, stream, Some(config)).map_err(|e| match e {
            tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r)) => {
                let body = r.body().as_ref().map(|b| String::from_utf8_lossy(b).trim().to_string()).unwrap_or_default();
                format!("the server refused the connection: HTTP {} {body}", r.status())
            }
            tungstenite::HandshakeError::Failure(tungstenite::Error::Io(e)) if timed_out(&e) => {
                format!("no websocket handshake within {}", secs(opts.connect_timeout))
            }
            e => format!("websocket handshake failed: {e}"),
        })?;
        let mut conn = Self { ws };
        let meta = conn.receive(Instant::now() + opts.connect_timeout, opts.connect_timeout, "the metadata frame")?;
        let spec = ServerSpec::from_metadata(&meta)?;
        Ok((conn, spec))
    }

    fn receive(&mut self, deadline: Instant, limit: Duration, what: &str) -> Result<rmpv::Value, String> {
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(format!("no {what} within {}", secs(limit)));
            }
            self.ws.get_mut().set_read_timeout(Some(left)).map_err(|e| e.to_string())?;
            match self.ws.read() {
                Ok(Message::Binary(b)) => return unpack(&b).map_err(|e| format!("{what}: {e}")),
                Ok(Message::Text(t)) => {
                    return Err(format!("the server reported an error:\n{}", t.as_str().trim_end()))
                }
                Ok(Message::Close(f)) => {
                    let why = f
                        .map(|f| format!(" (code {}, {:?})", u16::from(f.code), f.reason.as_str()))
                        .unwrap_or_default();
                    return Err(format!("the server closed the connection before {what}{why}"));
                }
                Ok(_) => {}
                Err(tungstenite::Error::Io(e)) if timed_out(&e) => {
                    return Err(format!("no {what} within {}", secs(limit)));
                }
                Err(tungstenite::Error::Capacity(e)) => return Err(format!("{what} is too large: {e}")),
                Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                    return Err(format!("the server closed the connection before {what}"));
                }
                Err(tungstenite::Error::Protocol(e)) => return Err(format!("the connection broke before {what}: {e}")),
                Err(e) => return Err(format!("reading {what}: {e}")),
            }
        }
    }

    fn call(&mut self, request: &rmpv::Value, opts: &WsOptions) -> Result<rmpv::Value, String> {
        let bytes = pack(request);
        if bytes.len() > opts.max_message {
            return Err(format!(
                "the observation is {} bytes, over the limit of {} bytes",
                bytes.len(),
                opts.max_message
            ));
        }
        self.ws.send(Message::binary(bytes)).map_err(|e| match e {
            tungstenite::Error::Io(e) if timed_out(&e) => {
                format!("the server took no request within {}", secs(opts.request_timeout))
            }
            e => format!("sending the observation: {e}"),
        })?;
        self.receive(Instant::now() + opts.request_timeout, opts.request_timeout, "reply")
    }
}

/// A policy behind a websocket server.
pub struct WsPolicy {
    url: String,
    opts: WsOptions,
    spec: ServerSpec,
    conn: Option<Conn>,
    start: Option<EpisodeStart>,
    prompt: Option<String>,
    /// The last reply's `h2r/done`.
    done: bool,
}

impl WsPolicy {
    /// Connects to `url` and reads what the server's policy needs.
    pub fn connect(url: &str, opts: WsOptions) -> Result<Self, String> {
        let (conn, spec) = Conn::open(url, &opts).map_err(|e| format!("--policy {url}: {e}"))?;
        Ok(Self { url: url.into(), opts, spec, conn: Some(conn), start: None, prompt: None, done: false })
    }

    /// What the server declared.
    #[must_use]
    pub fn server(&self) -> &ServerSpec {
        &self.spec
    }

    fn failed(&self, message: String) -> PolicyError {
        PolicyError::Failed { policy: self.url.clone(), message }
    }
}

impl Policy for WsPolicy {
    fn name(&self) -> &str {
        &self.url
    }

    fn inputs(&self) -> PolicyInputs {
        self.spec.inputs
    }

    fn reset(
        &mut self,
        ctx: &EpisodeContext<'_>,
        privileged: Option<&PrivilegedEpisode<'_>>,
    ) -> Result<(), PolicyError> {
        if self.conn.is_none() {
            let (conn, spec) = Conn::open(&self.url, &self.opts).map_err(|e| self.failed(e))?;
            if spec != self.spec {
                return Err(self.failed(format!(
                    "the server's metadata changed since the run started: {:?}, was {:?}",
                    spec, self.spec
                )));
            }
            self.conn = Some(conn);
        }
        let (mut task_json, mut spec_json) = (None, None);
        if self.spec.inputs.privileged_state {
            let facts = privileged
                .and_then(|p| p.get::<h2r_scenes::EpisodeFacts>())
                .ok_or_else(|| self.failed("the server reads privileged state, which this episode lacks".into()))?;
            task_json = Some(serde_json::to_string(&facts.task).map_err(|e| self.failed(e.to_string()))?);
            spec_json = Some(serde_json::to_string(&facts.spec).map_err(|e| self.failed(e.to_string()))?);
        }
        self.prompt = ctx.instruction.map(str::to_string);
        self.done = false;
        self.start = Some(EpisodeStart {
            noise_seed: ctx.noise_seed,
            instruction: self.prompt.clone(),
            human_video: ctx.human_video.cloned(),
            task_json,
            spec_json,
        });
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, PolicyError> {
        let start = self.start.take();
        let request = encode_observation(obs, self.prompt.as_deref(), start.as_ref(), &self.spec);
        let Some(conn) = self.conn.as_mut() else {
            return Err(self.failed("not connected (the previous episode's connection failed)".into()));
        };
        let reply = conn.call(&request, &self.opts).and_then(|r| Ok((decode_actions(&r)?, decode_done(&r)?)));
        match reply {
            Ok((mut actions, done)) => {
                self.done = done;
                if let Some(n) = self.opts.execute.or(self.spec.execute) {
                    actions.truncate(n);
                }
                Ok(actions)
            }
            Err(e) => {
                // The connection's state is unknown after a failure: the next episode reconnects.
                if let Some(mut c) = self.conn.take() {
                    let _ = c.ws.close(None);
                    let _ = c.ws.flush();
                }
                Err(self.failed(e))
            }
        }
    }

    fn done(&self) -> bool {
        self.done
    }

    fn checkpoint(&self) -> Option<String> {
        self.spec.checkpoint.clone()
    }
}

impl Drop for WsPolicy {
    fn drop(&mut self) {
        if let Some(mut c) = self.conn.take() {
            let _ = c.ws.get_mut().set_read_timeout(Some(Duration::from_millis(200)));
            let _ = c.ws.close(None);
            let _ = c.ws.flush();
        }
    }
}
