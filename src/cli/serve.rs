//! `ckm serve`: run the HTTP service ([`ckm::service`]) on a local address until SIGTERM or Ctrl-C, with
//! its options checked and turned into a [`Config`] first.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use ckm::service::Config;

/// Options of `ckm serve`.
#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    /// Address to listen on (loopback by default; expose deliberately).
    #[arg(long, default_value = "127.0.0.1:8571")]
    pub addr: SocketAddr,
    /// Data directory: SQLite database, calibration profiles, uploads and results.
    #[arg(long, value_name = "DIR", default_value = "ckm-data")]
    pub data: PathBuf,
    /// File holding a bearer token; when given, every route except /healthz requires it.
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Largest request body (MiB); larger uploads get 413.
    #[arg(long, default_value_t = 2048)]
    pub max_upload_mb: usize,
    /// Concurrent CPU-heavy tasks (calibrations, jobs, live batches). Default: 2, or 1 on a single core.
    #[arg(long)]
    pub workers: Option<usize>,
    /// Jobs + calibrations that may wait for a worker before submissions get 429.
    #[arg(long, default_value_t = 16)]
    pub max_queued: usize,
    /// Largest frame width and height (px) accepted in uploads.
    #[arg(long, default_value_t = 8192)]
    pub max_frame_px: usize,
    /// Largest number of frames accepted in one upload or session.
    #[arg(long, default_value_t = 1_000_000)]
    pub max_frames: usize,
    /// Request timeout (s): a request body may stall this long; requests that do not upload must be answered
    /// (response head) within it, else 408. Streamed result downloads are not cut. A connection that does
    /// not send a request's headers within it (or idles that long between requests) is closed.
    #[arg(long, default_value_t = 60.0)]
    pub request_timeout_s: f64,
    /// Most open client connections; further connections wait until one closes.
    #[arg(long, default_value_t = 512)]
    pub max_connections: usize,
    /// Most memory one request may decode its frames into (MiB): a calibration stack whole, a session
    /// batch, an imported profile unpacked; more → 413.
    #[arg(long, default_value_t = 1024)]
    pub max_decoded_mb: usize,
    /// Most live sessions open at once; more → 429.
    #[arg(long, default_value_t = 16)]
    pub max_sessions: usize,
    /// A live session without requests for this long (s) is closed; its table is kept as a job.
    #[arg(long, default_value_t = 1800.0)]
    pub session_idle_s: f64,
    /// Most session frame batches received or localised at once; more → 429.
    #[arg(long, default_value_t = 4)]
    pub max_session_uploads: usize,
    /// Host name the server answers to besides localhost and its addresses (repeatable; `*` = any).
    /// Needed when clients reach it through a DNS name or a proxy.
    #[arg(long = "allowed-host", value_name = "NAME")]
    pub allowed_hosts: Vec<String>,
    /// Origin (`scheme://host[:port]`) of a web page allowed to make cross-origin requests (repeatable).
    #[arg(long = "cors-origin", value_name = "ORIGIN")]
    pub cors_origins: Vec<String>,
    /// Log as JSON lines instead of text (filter with RUST_LOG, default `info`).
    #[arg(long)]
    pub log_json: bool,
}

/// Run `ckm serve` until SIGTERM / Ctrl-C.
pub fn run(a: ServeArgs) -> Result<()> {
    init_logging(a.log_json);
    let cfg = Config::try_from(&a)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(ckm::service::serve(a.addr, cfg))
        .map_err(|e| anyhow::anyhow!("ckm serve: {e}"))
}

/// Log to stderr, as text or JSON lines, filtered by `RUST_LOG` (default `info`).
fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let sub = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if json {
        sub.json().try_init()
    } else {
        sub.try_init()
    };
}

impl TryFrom<&ServeArgs> for Config {
    type Error = anyhow::Error;

    /// The server configuration of the options (the token read from its file), checked.
    fn try_from(a: &ServeArgs) -> Result<Self> {
        let token = match &a.token_file {
            Some(p) => {
                let t = std::fs::read_to_string(p)
                    .with_context(|| format!("reading the token file {}", p.display()))?;
                let t = t.trim().to_string();
                if t.len() < 8 {
                    bail!(
                        "the token in {} must have at least 8 characters",
                        p.display()
                    );
                }
                Some(t)
            }
            None => None,
        };
        if a.max_upload_mb == 0 {
            bail!("--max-upload-mb must be ≥ 1");
        }
        if !(a.request_timeout_s.is_finite()
            && a.request_timeout_s > 0.0
            && a.request_timeout_s <= 86_400.0)
        {
            bail!("--request-timeout-s must be in (0, 86400] s");
        }
        if a.max_connections == 0 || a.max_sessions == 0 || a.max_session_uploads == 0 {
            bail!("--max-connections, --max-sessions and --max-session-uploads must be ≥ 1");
        }
        if a.max_decoded_mb == 0 {
            bail!("--max-decoded-mb must be ≥ 1");
        }
        if !(a.session_idle_s.is_finite() && a.session_idle_s > 0.0 && a.session_idle_s <= 1e7) {
            bail!("--session-idle-s must be in (0, 1e7] s");
        }
        for o in &a.cors_origins {
            let ok = (o.starts_with("http://") || o.starts_with("https://"))
                && !o.ends_with('/')
                && o.split("://")
                    .nth(1)
                    .is_some_and(|h| !h.is_empty() && !h.contains('/'));
            if !ok {
                bail!("--cors-origin {o:?}: expected scheme://host[:port], e.g. http://localhost:3000");
            }
        }
        let workers = match a.workers {
            Some(0) => bail!("--workers must be ≥ 1"),
            Some(w) => w,
            None => std::thread::available_parallelism()
                .map(|n| n.get().clamp(1, 2))
                .unwrap_or(1),
        };
        let mut cfg = Config::new(&a.data);
        cfg.max_upload_bytes = a.max_upload_mb.saturating_mul(1024 * 1024);
        cfg.workers = workers;
        cfg.max_queued = a.max_queued;
        cfg.token = token;
        cfg.limits.max_width = a.max_frame_px;
        cfg.limits.max_height = a.max_frame_px;
        cfg.limits.max_frames = a.max_frames;
        cfg.request_timeout = std::time::Duration::from_secs_f64(a.request_timeout_s);
        cfg.max_connections = a.max_connections;
        cfg.max_decoded_bytes = a.max_decoded_mb.saturating_mul(1024 * 1024);
        cfg.max_sessions = a.max_sessions;
        cfg.session_idle = std::time::Duration::from_secs_f64(a.session_idle_s);
        cfg.max_session_uploads = a.max_session_uploads;
        cfg.allowed_hosts = a
            .allowed_hosts
            .iter()
            .map(|h| h.trim().trim_end_matches('.').to_ascii_lowercase())
            .collect();
        cfg.cors_origins = a.cors_origins.clone();
        Ok(cfg)
    }
}
