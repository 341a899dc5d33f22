//! The rehearsal's delay relay (`deploy/delay_relay.py`, which `make rehearsal` puts in every
//! actor's namespace where the kernel has no netem), run as the rehearsal runs it: bytes pass at
//! once until SIGUSR1; then each direction is held for DELAY ± JITTER with the stream's order
//! kept, until SIGUSR2. Bad arguments are refused with a message.
#![allow(missing_docs)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/delay_relay.py")
}

/// The relay process, killed when dropped.
struct Relay(Child);

impl Drop for Relay {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Relay {
    fn signal(&self, which: &str) {
        let sent = Command::new("kill").args([which, &self.0.id().to_string()]).status().expect("kill runs");
        assert!(sent.success(), "kill {which}");
        // The relay's loop takes the signal between reads.
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// An echo server on a free port, for as long as the test runs.
fn echo_server() -> std::net::SocketAddr {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = listener.local_addr().expect("address");
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut conn) = conn else { return };
            std::thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n) = conn.read(&mut buf) {
                    if n == 0 || conn.write_all(&buf[..n]).is_err() {
                        return;
                    }
                }
            });
        }
    });
    addr
}

fn round_trip(stream: &mut TcpStream, message: &[u8]) -> Duration {
    let start = Instant::now();
    stream.write_all(message).expect("send");
    let mut back = vec![0; message.len()];
    stream.read_exact(&mut back).expect("echo");
    assert_eq!(back, message, "the echo comes back whole");
    start.elapsed()
}

#[test]
fn the_relay_delays_both_ways_once_switched_on_keeps_the_order_and_switches_off() {
    let upstream = echo_server();
    let port = TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("address").port();
    let mut child = Command::new("python3")
        .arg(script())
        .args([format!("127.0.0.1:{port}"), upstream.to_string(), "50".into(), "10".into()])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("python3 runs the relay");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line).expect("its first line");
    let relay = Relay(child);
    assert!(line.contains("listening"), "{line}");
    let mut stream = TcpStream::connect(("127.0.0.1", port)).expect("connect through the relay");
    stream.set_nodelay(true).expect("nodelay");

    let off = round_trip(&mut stream, b"ping");
    assert!(off < Duration::from_millis(40), "{off:?}: no delay before SIGUSR1");

    relay.signal("-USR1");
    let on: Vec<Duration> = (0..5).map(|i| round_trip(&mut stream, format!("ping {i}").as_bytes())).collect();
    // Each way 50 ± 10 ms: a round trip takes at least 80 ms.
    assert!(on.iter().all(|d| *d >= Duration::from_millis(78) && *d < Duration::from_secs(2)), "{on:?}");
    // Many small writes, each with its own draw of the jitter, come back in the order sent.
    let burst: Vec<u8> = (0..400u32).flat_map(u32::to_le_bytes).collect();
    for chunk in burst.chunks(16) {
        stream.write_all(chunk).expect("send");
    }
    let mut back = vec![0; burst.len()];
    stream.read_exact(&mut back).expect("echo");
    assert_eq!(back, burst, "the stream keeps its order under jitter");

    relay.signal("-USR2");
    let off_again = round_trip(&mut stream, b"pong");
    assert!(off_again < Duration::from_millis(40), "{off_again:?}: no delay after SIGUSR2");
}

#[test]
fn bad_arguments_are_refused_with_a_message() {
    for args in [
        vec!["127.0.0.1:1", "127.0.0.1:2", "fifty", "10"],
        vec!["127.0.0.1:1", "127.0.0.1:2", "10", "50"],
        vec!["127.0.0.1:1"],
    ] {
        let out = Command::new("python3").arg(script()).args(&args).output().expect("python3 runs the relay");
        let said = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} accepted");
        assert!(said.contains("delay_relay") || said.contains("DELAY_MS"), "{args:?}: {said}");
    }
}
