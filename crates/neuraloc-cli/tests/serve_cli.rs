//! `neuraloc serve` as an operator runs it: the real binary on a small explicit map, its log
//! as JSON lines (`--log-format json`), and SIGTERM while a localization is in flight: the
//! service stops accepting, answers that request in full, and exits 0.
//!
//! Needs the model weights in shared/models (skipped locally without them, fails under CI).

#![cfg(unix)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use neuraloc::data::Dataset;

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

/// One exchange over a fresh connection: the whole response.
fn exchange(addr: SocketAddr, head: &str, body: &[u8]) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let req = format!(
        "{head}\r\nHost: localhost\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(req.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    String::from_utf8_lossy(&out).into_owned()
}

#[test]
fn serve_logs_json_lines_and_stops_gracefully_on_sigterm() {
    let Some(models) = neuraloc::data::shared::require_shared("models") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let room = tmp.path().join("room");
    let st = Command::new(BIN)
        .args(["dataset", "synth"])
        .arg(&room)
        .args(["--seed", "4", "--frames", "10", "--queries", "2"])
        .args(["--width", "320", "--height", "240"])
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let map = tmp.path().join("room.nlmap");
    let config = tmp.path().join("run.toml");
    std::fs::write(
        &config,
        format!(
            "[features]\nmodels_dir = {:?}\ncache_dir = {:?}\n[serve]\nthreads = 2\n",
            models.display().to_string(),
            tmp.path().join("cache").display().to_string()
        ),
    )
    .unwrap();
    let st = Command::new(BIN)
        .arg("map")
        .arg(&room)
        .arg("--out")
        .arg(&map)
        .arg("--config")
        .arg(&config)
        .arg("--explicit")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());

    let mut child = Command::new(BIN)
        .arg("serve")
        .arg(&map)
        .args(["--addr", "127.0.0.1:0", "--log-format", "json"])
        .arg("--config")
        .arg(&config)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The log, line by line, on a channel; the first line says where it listens.
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let mut log = Vec::new();
    let addr: SocketAddr = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .expect("serve said nothing");
        let v: serde_json::Value =
            serde_json::from_str(&line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
        log.push(v.clone());
        if let Some(a) = v["addr"].as_str() {
            break a.parse().unwrap();
        }
    };

    // A real query, in flight when the signal comes.
    let ds = neuraloc::data::open(&room, None, Some("official")).unwrap();
    let q = ds.query()[0].clone();
    let mut png = Vec::new();
    ds.load_colour(&q)
        .unwrap()
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let k = q.k_colour;
    let head = format!(
        "POST /localize?fx={}&fy={}&cx={}&cy={} HTTP/1.1\r\nX-Request-Id: query-1",
        k.fx, k.fy, k.cx, k.cy
    );
    let query = std::thread::spawn(move || exchange(addr, &head, &png));
    let t = Instant::now();
    loop {
        let m = exchange(addr, "GET /metrics HTTP/1.1", b"");
        if m.lines().any(|l| l == "neuraloc_in_flight 1") {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "never in flight:\n{m}"
        );
        assert!(!query.is_finished(), "the query ended before the signal");
        std::thread::sleep(Duration::from_millis(2));
    }
    // SAFETY: kill with a pid of our own child.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let answer = query.join().unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    assert!(answer.contains("X-Request-Id: query-1"), "{answer}");
    let body: serde_json::Value =
        serde_json::from_str(answer.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    assert!(body.get("inliers").is_some(), "{body}");
    let status = child.wait().unwrap();
    assert!(status.success(), "serve ended with {status}");
    // Nothing is accepted after the stop.
    assert!(TcpStream::connect_timeout(&addr, Duration::from_secs(1)).is_err());

    log.extend(rx.try_iter().map(|l| serde_json::from_str(&l).unwrap()));
    let query_line = log
        .iter()
        .find(|v| v["request_id"] == "query-1")
        .unwrap_or_else(|| panic!("no log line of the query: {log:?}"));
    assert_eq!(query_line["endpoint"], "/localize");
    assert_eq!(query_line["status"], 200);
    assert!(query_line["ms"].as_f64().unwrap() > 0.0);
    assert!(
        log.iter()
            .any(|v| v["message"].as_str().is_some_and(|m| m == "stopped")),
        "{log:?}"
    );
}
