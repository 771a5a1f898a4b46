//! `arpc serve`: the JSON-lines policy server on stdin and stdout or TCP.

use super::*;
use std::process::ExitCode;

#[derive(clap::Args)]
pub struct ServeArgs {
    /// A checkpoint written by `arpc train`.
    pub checkpoint: String,
    /// Listen for TCP connections at this address (e.g. 127.0.0.1:7878),
    /// one client at a time, instead of reading stdin and writing stdout. A
    /// client that connects while another is served takes over once the
    /// answer in progress is written (a controller reconnecting after a
    /// crash or a dropped link is never locked out by its dead connection).
    /// There is no authentication: listen on the robot's own machine or a
    /// trusted network.
    #[arg(long)]
    pub listen: Option<String>,
    /// Seed of the draws of requests that give neither `seed` nor `greedy`
    /// (mixed with each request's number; the answer says the seed used).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// Draw inside these limits instead of the ones the spec declares:
    /// `FIELD=LO..HI`, `FIELD=[LO..HI, ...]` (one range per value) or
    /// `FIELD=none`; repeatable (a workspace tighter than the dataset's).
    /// A request's own `"limits": {FIELD: [LO, HI]}` narrows them further
    /// for its one decision.
    #[arg(long = "limits", value_name = "FIELD=RANGES")]
    pub limits: Vec<String>,
}

/// The longest request line `arpc serve` reads (an image policy's request of
/// two 96 x 96 frames is about 0.4 MB of JSON).
pub(super) const MAX_REQUEST: u64 = 64 << 20;

/// `arpc serve`.
pub fn serve(args: &ServeArgs) -> ExitCode {
    match serve_run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(e, 1),
    }
}

pub(super) fn serve_run(args: &ServeArgs) -> Result<(), String> {
    let (mut policy, stats, device) = load(&args.checkpoint, &args.backend)?;
    override_limits(&mut policy, &args.limits)?;
    let mut server = arpc_runtime::serve::Server::new(&policy, &stats, device, args.seed)
        .map_err(|e| format!("{}: {e}", args.checkpoint))?;
    let Some(addr) = &args.listen else {
        eprintln!(
            "serving `{}` on stdin and stdout: one JSON request a line, one answer a line",
            policy.ir.spec
        );
        let stdin = std::io::stdin();
        let stdout = std::io::stdout();
        return converse(&mut server, &mut stdin.lock(), &mut stdout.lock())
            .map_err(|e| format!("stdin or stdout: {e}"));
    };
    let listener =
        std::net::TcpListener::bind(addr).map_err(|e| format!("cannot listen at {addr}: {e}"))?;
    let local = listener
        .local_addr()
        .map_or_else(|_| addr.clone(), |a| a.to_string());
    eprintln!(
        "serving `{}` at {local}: one client at a time (a new one takes over), one JSON request a \
         line",
        policy.ir.spec
    );
    // connections arrive on a thread of their own, so that one made while
    // another is served takes over between two requests: a controller that
    // reconnects after a crash or a dropped link is not locked out by its
    // own dead connection, which TCP would hold open for hours
    let (tx, incoming) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            if tx.send(stream).is_err() {
                break;
            }
        }
    });
    let mut next: Option<std::net::TcpStream> = None;
    loop {
        let stream = match next.take() {
            Some(s) => s,
            None => match incoming.recv() {
                Ok(Ok(s)) => s,
                Ok(Err(e)) => {
                    eprintln!("a connection failed: {e}");
                    continue;
                }
                Err(_) => return Ok(()),
            },
        };
        let peer = peer_of(&stream);
        eprintln!("{peer} connected");
        let _ = stream.set_nodelay(true);
        let watched = match stream
            .try_clone()
            .and_then(|s| s.set_read_timeout(Some(WATCH)).map(|()| s))
        {
            Ok(s) => s,
            Err(e) => {
                eprintln!("{peer}: {e}");
                continue;
            }
        };
        let mut reader = std::io::BufReader::new(Watched {
            stream: watched,
            incoming: &incoming,
            next: &mut next,
        });
        let mut writer = stream;
        let done = converse(&mut server, &mut reader, &mut writer);
        drop(reader);
        match (done, &next) {
            (Ok(()), _) => eprintln!("{peer} left"),
            (Err(_), Some(newer)) => eprintln!("{peer} dropped: {} took over", peer_of(newer)),
            (Err(e), None) => eprintln!("{peer}: {e}"),
        }
    }
}

/// How often a served connection waiting for its next request checks for a
/// newer one.
const WATCH: std::time::Duration = std::time::Duration::from_millis(200);

/// A stream's peer, for the log.
fn peer_of(stream: &std::net::TcpStream) -> String {
    stream
        .peer_addr()
        .map_or_else(|_| "a client".to_string(), |a| a.to_string())
}

/// A served connection's input, read with a timeout: while it waits, a
/// newer connection ends it (an error, the newer one left in `next`).
struct Watched<'a> {
    stream: std::net::TcpStream,
    incoming: &'a std::sync::mpsc::Receiver<std::io::Result<std::net::TcpStream>>,
    next: &'a mut Option<std::net::TcpStream>,
}

impl std::io::Read for Watched<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        use std::io::ErrorKind;
        loop {
            match self.stream.read(buf) {
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    match self.incoming.try_recv() {
                        Ok(Ok(newer)) => {
                            *self.next = Some(newer);
                            return Err(std::io::Error::new(
                                ErrorKind::ConnectionAborted,
                                "another client connected",
                            ));
                        }
                        Ok(Err(e)) => eprintln!("a connection failed: {e}"),
                        Err(_) => {}
                    }
                }
                other => return other,
            }
        }
    }
}

/// The hello line, then an answer line for every request line until the
/// end of the input (blank lines skipped; a line over [`MAX_REQUEST`] bytes
/// is answered with an error and skipped).
pub(super) fn converse(
    server: &mut arpc_runtime::serve::Server<'_>,
    input: &mut dyn std::io::BufRead,
    output: &mut dyn std::io::Write,
) -> std::io::Result<()> {
    use std::io::{BufRead, Read};
    let send = |v: serde_json::Value, output: &mut dyn std::io::Write| -> std::io::Result<()> {
        writeln!(output, "{v}")?;
        output.flush()
    };
    server.restart();
    send(server.hello(), output)?;
    let mut line = Vec::new();
    loop {
        line.clear();
        let n = Read::take(&mut *input, MAX_REQUEST + 1).read_until(b'\n', &mut line)?;
        if n == 0 {
            return Ok(());
        }
        if line.last() != Some(&b'\n') && n as u64 > MAX_REQUEST {
            // skip the rest of the line, a buffer at a time (never holding it)
            loop {
                let buf = input.fill_buf()?;
                if buf.is_empty() {
                    break;
                }
                if let Some(i) = buf.iter().position(|&b| b == b'\n') {
                    input.consume(i + 1);
                    break;
                }
                let n = buf.len();
                input.consume(n);
            }
            let e = format!("a request line is at most {MAX_REQUEST} bytes");
            send(serde_json::json!({"id": null, "error": e}), output)?;
            continue;
        }
        let text = String::from_utf8_lossy(&line);
        if text.trim().is_empty() {
            continue;
        }
        send(server.answer(&text), output)?;
    }
}
