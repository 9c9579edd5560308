//! `btfrig serve` (the HTTP scan service) and `btfrig scan ...` (its client).

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, Subcommand};

use crate::{load_config, runtime, write_stdout};

pub const SERVE_HELP: &str = "\
Run the HTTP scan service: a persistent queue of scans (SQLite in the state directory), one
capture at a time on the rig, each finished capture fitted beside the next one, results to
download, live progress as server-sent events, and a dashboard at /. The API is described at
/api/openapi.json.

The first line on stdout is `listening on http://ADDR:PORT`. Mutating requests need
`Authorization: Bearer TOKEN`, and so do reads of scans, frames, reports and archives unless
server.public_read (default: only on a loopback address). The token is BTFRIG_TOKEN, else the
file server.token_file (mode 0600), else server.token, else the one stored in STATE_DIR/token;
when there is none, one is generated, stored there (mode 0600) and shown once on stderr.

The emergency stop, POST /api/rig/stop (the dashboard's button, `btfrig rig stop --server
URL`), needs no token and is never refused; a reset, POST /api/rig/reset, needs it. Both are
journalled in STATE_DIR/operator.jsonl with the client's address. The service keeps the rig's
port open (its one owner) for its whole life. SIGTERM or Ctrl-C stops the capture with the rig
safe (lamps off, the current motion finished) and leaves the scan queued to resume on the next
start.";

#[derive(Debug, Args)]
pub struct ScanCli {
    /// The service's URL.
    #[arg(
        long,
        global = true,
        value_name = "URL",
        default_value = "http://127.0.0.1:8080"
    )]
    server: String,
    /// API token for submit and cancel (default: the BTFRIG_TOKEN environment variable).
    #[arg(long, global = true, value_name = "TOKEN")]
    token: Option<String>,
    #[command(subcommand)]
    action: ScanAction,
}

#[derive(Debug, Subcommand)]
pub enum ScanAction {
    /// Queue a scan; prints its id.
    Submit {
        /// A name for people.
        #[arg(long)]
        name: String,
        /// Plan overrides as JSON, e.g. '{"heights": [2, 3], "step_deg": 10}'.
        #[arg(long, value_name = "JSON")]
        plan: Option<String>,
        /// Fit options as JSON.
        #[arg(long, value_name = "JSON")]
        fit: Option<String>,
        /// Do not start before this RFC 3339 time (e.g. 2026-12-15T18:00:00Z).
        #[arg(long, value_name = "TIME")]
        not_before: Option<String>,
        /// Then follow it until it ends (as `watch`).
        #[arg(long)]
        watch: bool,
    },
    /// List every scan.
    List,
    /// Follow a scan's progress until it ends; exits non-zero unless it is done.
    Watch {
        /// Scan id.
        id: String,
    },
    /// Cancel a scan.
    Cancel {
        /// Scan id.
        id: String,
    },
}

pub fn serve(
    config: Option<PathBuf>,
    listen: Option<String>,
    state_dir: Option<PathBuf>,
) -> anyhow::Result<()> {
    use btfrig::server::auth::{resolve_token, TokenSource, TOKEN_ENV};
    let mut config = load_config(config)?;
    if let Some(listen) = listen {
        config.server.listen = listen;
    }
    if let Some(dir) = state_dir {
        config.server.state_dir = dir;
    }
    let addr: std::net::SocketAddr = config.server.listen.parse().with_context(|| {
        format!(
            "--listen / server.listen {:?}: expected ADDR:PORT",
            config.server.listen
        )
    })?;
    let state_dir = config.server.state_dir.clone();
    std::fs::create_dir_all(&state_dir)
        .with_context(|| format!("creating the state directory {}", state_dir.display()))?;
    let (token, source) = resolve_token(
        std::env::var(TOKEN_ENV).ok(),
        config.server.token.as_deref(),
        config.server.token_file.as_deref(),
        &state_dir,
    )?;
    match &source {
        TokenSource::Generated(path) => eprintln!(
            "generated an API token, stored in {} (shown only this once):\n  {token}",
            path.display()
        ),
        TokenSource::File(path) => {
            tracing::info!(file = %path.display(), "API token read from the state directory")
        }
        TokenSource::Env => tracing::info!("API token from {TOKEN_ENV}"),
        TokenSource::TokenFile(path) => {
            tracing::info!(file = %path.display(), "API token from server.token_file")
        }
        TokenSource::Config => tracing::warn!(
            "API token from server.token in the config file: a config is easily copied and \
             shared; prefer server.token_file (mode 0600) or {TOKEN_ENV}"
        ),
    }
    let rt = runtime()?;
    let result = rt.block_on(async move {
        let listener = btfrig::server::bind(addr).with_context(|| format!("listening on {addr}"))?;
        let local = listener.local_addr().context("reading the bound address")?;
        if !local.ip().is_loopback() {
            tracing::warn!(%local, "listening beyond loopback: the API is reachable from the network");
        }
        write_stdout(&format!("listening on http://{local}\n"))?;
        tracing::info!(%local, state_dir = %state_dir.display(), "scan service running");
        let options = btfrig::server::ServeOptions {
            config,
            state_dir,
            token,
            pipeline: btfrig::server::pipeline::default_pipeline(),
        };
        btfrig::server::serve(listener, options, shutdown_signal()).await?;
        anyhow::Ok(())
    });
    // `serve` has stopped the capture and closed the queue; a fit thread cannot be interrupted,
    // so do not wait for it (its scan is still `fitting` and is refitted on the next start).
    rt.shutdown_background();
    result
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot wait for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot wait for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("Ctrl-C"),
        () = term => tracing::info!("SIGTERM"),
    }
}

pub fn scan(cli: ScanCli) -> anyhow::Result<()> {
    use btfrig::server::client::{self, Request, Server};
    let server = Server::parse(&cli.server)?;
    let token = cli
        .token
        .or_else(|| std::env::var(btfrig::server::auth::TOKEN_ENV).ok());
    let rt = runtime()?;
    rt.block_on(async move {
        let call = |method: &'static str, path: String, body: Option<Vec<u8>>| {
            let server = server.clone();
            let token = token.clone();
            async move {
                let response = client::send(
                    &server,
                    &Request {
                        method,
                        path: &path,
                        token: token.as_deref(),
                        json: body.as_deref(),
                        headers: &[],
                    },
                )
                .await?;
                let value = response.json().unwrap_or(serde_json::Value::Null);
                if !(200..300).contains(&response.status) {
                    let msg = value["error"]
                        .as_str()
                        .map_or_else(|| response.text(), str::to_string);
                    anyhow::bail!("{method} {path}: {} {msg}", response.status);
                }
                anyhow::Ok(value)
            }
        };
        match cli.action {
            ScanAction::Submit {
                name,
                plan,
                fit,
                not_before,
                watch,
            } => {
                let mut body = serde_json::json!({ "name": name });
                if let Some(plan) = plan {
                    body["plan"] = serde_json::from_str(&plan).context("--plan is not JSON")?;
                }
                if let Some(fit) = fit {
                    body["fit"] = serde_json::from_str(&fit).context("--fit is not JSON")?;
                }
                if let Some(t) = not_before {
                    body["not_before"] = serde_json::Value::String(t);
                }
                let scan = call(
                    "POST",
                    "/api/scans".into(),
                    Some(body.to_string().into_bytes()),
                )
                .await?;
                let id = scan["id"].as_str().unwrap_or_default().to_string();
                write_stdout(&format!("{id}\n"))?;
                if watch {
                    watch_scan(&server, &id).await?;
                }
            }
            ScanAction::List => {
                let scans = call("GET", "/api/scans".into(), None).await?;
                let mut text = format!(
                    "{:<16}  {:<9}  {:<16}  {}\n",
                    "id", "state", "progress", "name"
                );
                for s in scans.as_array().into_iter().flatten() {
                    text.push_str(&format!(
                        "{:<16}  {:<9}  {:<16}  {}\n",
                        s["id"].as_str().unwrap_or("?"),
                        s["state"].as_str().unwrap_or("?"),
                        progress_text(&s["progress"]),
                        s["name"].as_str().unwrap_or("")
                    ));
                }
                write_stdout(&text)?;
            }
            ScanAction::Watch { id } => watch_scan(&server, &id).await?,
            ScanAction::Cancel { id } => {
                let scan =
                    call("POST", format!("/api/scans/{id}/cancel"), Some(Vec::new())).await?;
                write_stdout(&format!("{id} {}\n", scan["state"].as_str().unwrap_or("?")))?;
            }
        }
        anyhow::Ok(())
    })
}

pub fn progress_text(p: &serde_json::Value) -> String {
    match (p["stage"].as_str(), p["done"].as_u64(), p["total"].as_u64()) {
        (Some(stage), Some(done), Some(total)) if total > 0 => format!("{stage} {done}/{total}"),
        (Some(stage), _, _) => stage.to_string(),
        _ => "-".to_string(),
    }
}

/// Print a scan's events until it ends; an error unless it ends done.
pub async fn watch_scan(server: &btfrig::server::client::Server, id: &str) -> anyhow::Result<()> {
    use btfrig::server::client::{self, Request};
    let path = format!("/api/scans/{id}/events");
    let mut stream = client::stream(
        server,
        &Request {
            method: "GET",
            path: &path,
            ..Request::default()
        },
    )
    .await?;
    anyhow::ensure!(stream.status == 200, "GET {path}: status {}", stream.status);
    let mut last = String::new();
    let mut state = String::new();
    while let Some((event, data)) = stream.next_event().await? {
        if event != "scan" {
            continue;
        }
        let scan: serde_json::Value = serde_json::from_str(&data).context("event is not JSON")?;
        state = scan["state"].as_str().unwrap_or("?").to_string();
        let line = format!("{id} {state} {}", progress_text(&scan["progress"]));
        if line != last {
            write_stdout(&format!("{line}\n"))?;
            last = line;
        }
        if let Some(e) = scan["error"].as_str() {
            anyhow::bail!("scan {id} {state}: {e}");
        }
    }
    anyhow::ensure!(state == "done", "scan {id} ended {state}");
    Ok(())
}
