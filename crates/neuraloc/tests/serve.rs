//! The HTTP service on loopback: a real explicit map of the synthetic scene and the real
//! networks, concurrent clients localizing query frames (PNG bodies, query-parameter, header
//! and multipart intrinsics), and bad requests (foreign image, missing intrinsics, oversize
//! body, wrong method and path), after which the service still answers; and slow clients: one
//! that sends its headers and stalls, one that trickles its request byte by byte, more of them
//! than there are workers, each dropped with a 408 within the limits while the service keeps
//! answering others. `GET /metrics` counts what was sent, and every answer has a request id.
//!
//! Needs the model weights in shared/models (skipped locally without them, fails under CI).

use neuraloc::data::shared::require_shared;
use neuraloc::data::{Dataset, SynthConfig, SyntheticScene};
use neuraloc::localize::candidates::CandidateSettings;
use neuraloc::localize::{open_map, LocalizeConfig, ModelFeaturizer};
use neuraloc::mapping::{build_map, MappingJob};
use neuraloc::serve::handler::count_points;
use neuraloc::serve::{MapSummary, ServeLimits, Server, Service};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// One HTTP/1.1 exchange over a fresh connection; returns the status and the JSON body.
fn http(addr: SocketAddr, head: &str, body: &[u8]) -> (u16, serde_json::Value) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let req = format!(
        "{head}\r\nHost: localhost\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(req.as_bytes()).unwrap();
    // The server may answer (413) and close before the whole body is sent.
    let _ = s.write_all(body);
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out);
    let status: u16 = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {text:?}"));
    let json = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| serde_json::from_str(b).unwrap_or(serde_json::Value::Null))
        .unwrap_or(serde_json::Value::Null);
    (status, json)
}

fn png(img: &image::RgbImage) -> Vec<u8> {
    let mut v = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Png)
        .unwrap();
    v
}

/// The service of the map at `map_path`, with the default localization settings.
fn service(map_path: &std::path::Path, models: &std::path::Path) -> Service {
    let opened = open_map(map_path, CandidateSettings::default()).unwrap();
    let cfg = LocalizeConfig::default();
    let featurizer = ModelFeaturizer::for_map(
        &opened.header.features,
        models,
        cfg.max_keypoints,
        cfg.context_scale,
    )
    .unwrap();
    let points = count_points(map_path, &opened.header).unwrap();
    Service {
        summary: MapSummary {
            path: map_path.display().to_string(),
            header: opened.header.clone(),
            bytes: opened.bytes,
            points,
        },
        map: opened.map,
        featurizer: Box::new(featurizer),
        effective_config: serde_json::to_value(neuraloc::config::Config {
            localize: cfg.clone(),
            ..Default::default()
        })
        .unwrap(),
        config: cfg,
    }
}

#[test]
fn service_localizes_concurrently_and_refuses_bad_requests() {
    let Some(models) = require_shared("models") else {
        return;
    };
    let scene = SyntheticScene::new(SynthConfig::small(5).with_frames(16, 4)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut mopts = MappingJob::new(models.clone(), dir.path().join("cache"));
    mopts.explicit = true;
    let map_path = dir.path().join("synth.nlmap");
    build_map(
        &scene,
        "synthetic",
        "official",
        &mopts,
        &map_path,
        &mut |_| {},
    )
    .unwrap();
    let service = service(&map_path, &models);
    let points = service.summary.points;
    assert!(points > 0);
    let max_body = 2 << 20;
    let opts = ServeLimits {
        threads: 4,
        max_body_bytes: max_body,
        time_limit: Duration::from_secs(60),
        max_in_flight: 8,
        max_connections: 64,
        read_timeout: Duration::from_millis(800),
        request_read_limit: Duration::from_secs(3),
    };
    let server = Server::start(service, "127.0.0.1:0", opts).unwrap();
    let addr = server.addr();

    let (st, health) = http(addr, "GET /health HTTP/1.1", b"");
    assert_eq!(st, 200, "{health}");
    assert_eq!(health["status"], "ok");
    let (st, info) = http(addr, "GET /map HTTP/1.1", b"");
    assert_eq!(st, 200, "{info}");
    assert_eq!(info["kind"], "explicit");
    assert_eq!(
        info["keyframes"].as_u64().unwrap() as usize,
        scene.mapping().len()
    );
    assert_eq!(info["points"].as_u64().unwrap() as usize, points);
    let (st, config) = http(addr, "GET /config HTTP/1.1", b"");
    assert_eq!(st, 200, "{config}");
    assert_eq!(config["localize"]["top_k"], 3, "{config}");
    assert_eq!(health["candidate_cache"]["keyframes"], 0, "{health}");

    // Concurrent clients, each localizing a query frame; three ways to give the intrinsics.
    let queries: Vec<_> = scene.query().to_vec();
    let answers: Vec<(u16, serde_json::Value, neuraloc::geometry::Pose)> = std::thread::scope(
        |s| {
            let handles: Vec<_> = queries
                .iter()
                .enumerate()
                .map(|(i, q)| {
                    let scene = &scene;
                    s.spawn(move || {
                        let img = scene.load_colour(q).unwrap();
                        let k = q.k_colour;
                        let body = png(&img);
                        let (st, v) = match i % 3 {
                            0 => http(
                                addr,
                                &format!(
                                    "POST /localize?fx={}&fy={}&cx={}&cy={} HTTP/1.1\r\nContent-Type: image/png",
                                    k.fx, k.fy, k.cx, k.cy
                                ),
                                &body,
                            ),
                            1 => http(
                                addr,
                                &format!(
                                    "POST /localize HTTP/1.1\r\nX-Intrinsics: {},{},{},{}",
                                    k.fx, k.fy, k.cx, k.cy
                                ),
                                &body,
                            ),
                            _ => {
                                let mut form = Vec::new();
                                for (n, v) in [("fx", k.fx), ("fy", k.fy), ("cx", k.cx), ("cy", k.cy)] {
                                    form.extend_from_slice(format!(
                                        "--BnD\r\nContent-Disposition: form-data; name=\"{n}\"\r\n\r\n{v}\r\n"
                                    ).as_bytes());
                                }
                                form.extend_from_slice(b"--BnD\r\nContent-Disposition: form-data; name=\"image\"; filename=\"q.png\"\r\nContent-Type: image/png\r\n\r\n");
                                form.extend_from_slice(&body);
                                form.extend_from_slice(b"\r\n--BnD--\r\n");
                                http(
                                    addr,
                                    "POST /localize HTTP/1.1\r\nContent-Type: multipart/form-data; boundary=BnD",
                                    &form,
                                )
                            }
                        };
                        (st, v, q.pose)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        },
    );
    let mut localized = 0;
    for (st, v, gt) in &answers {
        assert_eq!(*st, 200, "{v}");
        assert!(
            v["inliers"].is_u64() && v["total_ms"].as_f64().unwrap() > 0.0,
            "{v}"
        );
        if v["success"] == true {
            let q: Vec<f64> = serde_json::from_value(v["qw_qx_qy_qz_tx_ty_tz"].clone()).unwrap();
            let m = &v["t_world_cam"];
            assert_eq!(m[3][3].as_f64(), Some(1.0));
            let dt = ((q[4] - gt.translation.x).powi(2)
                + (q[5] - gt.translation.y).powi(2)
                + (q[6] - gt.translation.z).powi(2))
            .sqrt();
            if dt < 0.1 {
                localized += 1;
            }
        }
    }
    assert!(
        localized * 2 >= answers.len(),
        "only {localized}/{} queries within 10 cm: {answers:?}",
        answers.len()
    );

    // A video's next frame: the previous answer passed back as the prior.
    let (prev, first) = answers
        .iter()
        .zip(&queries)
        .find(|((_, v, _), _)| v["success"] == true)
        .map(|((_, v, _), q)| (v["qw_qx_qy_qz_tx_ty_tz"].clone(), q))
        .expect("one query localized");
    let prior: Vec<String> = serde_json::from_value::<Vec<f64>>(prev)
        .unwrap()
        .iter()
        .map(|x| x.to_string())
        .collect();
    let kf = first.k_colour;
    let (st, v) = http(
        addr,
        &format!(
            "POST /localize?fx={}&fy={}&cx={}&cy={}&prior={} HTTP/1.1",
            kf.fx,
            kf.fy,
            kf.cx,
            kf.cy,
            prior.join(",")
        ),
        &png(&scene.load_colour(first).unwrap()),
    );
    assert_eq!(st, 200, "{v}");
    assert!(v["success"] == true && v["prior"].is_string(), "{v}");

    // Bad requests: each a 4xx with a reason, none takes the service down.
    let k = queries[0].k_colour;
    let kq = format!("fx={}&fy={}&cx={}&cy={}", k.fx, k.fy, k.cx, k.cy);
    let img = png(&scene.load_colour(&queries[0]).unwrap());
    let bad: Vec<(String, Vec<u8>, u16, &str)> = vec![
        (
            format!("POST /localize?{kq} HTTP/1.1"),
            b"{\"not\": \"an image\"}".to_vec(),
            415,
            "PNG or JPEG",
        ),
        (
            format!("POST /localize?{kq} HTTP/1.1"),
            img[..img.len() / 2].to_vec(),
            400,
            "decode",
        ),
        (
            format!("POST /localize?{kq} HTTP/1.1"),
            Vec::new(),
            400,
            "empty",
        ),
        (
            "POST /localize?fx=100 HTTP/1.1".into(),
            img.clone(),
            400,
            "missing intrinsics",
        ),
        (
            "POST /localize?intrinsics=1,2,3 HTTP/1.1".into(),
            img.clone(),
            400,
            "four numbers",
        ),
        (
            format!("POST /localize?{kq}&prior=1,0,0,0,1,2 HTTP/1.1"),
            img.clone(),
            400,
            "6 numbers, not seven",
        ),
        (
            format!("POST /localize?{kq} HTTP/1.1\r\nX-Prior: 0,0,0,0,1,2,3"),
            img.clone(),
            400,
            "prior=",
        ),
        (
            "POST /localize?fx=-5&fy=1&cx=1&cy=1 HTTP/1.1".to_string(),
            img.clone(),
            400,
            "intrinsics",
        ),
        (
            format!("POST /localize?{kq} HTTP/1.1"),
            vec![0u8; max_body + 1],
            413,
            "over the limit",
        ),
        ("GET /localize HTTP/1.1".into(), Vec::new(), 405, "POST"),
        ("DELETE /map HTTP/1.1".into(), Vec::new(), 405, "GET"),
        (
            "GET /nowhere HTTP/1.1".into(),
            Vec::new(),
            404,
            "no such endpoint",
        ),
        (
            "POST /localize HTTP/1.1\r\nContent-Type: multipart/form-data; boundary=Q".into(),
            b"--Q\r\ngarbage".to_vec(),
            400,
            "multipart",
        ),
    ];
    for (head, body, want, reason) in &bad {
        let (st, v) = http(addr, head, body);
        assert_eq!(st, *want, "{head}: {v}");
        let e = v["error"].as_str().unwrap_or_default();
        assert!(e.contains(reason), "{head}: {e:?} lacks {reason:?}");
    }
    // A client that sends half a request and hangs up.
    {
        let mut s = TcpStream::connect(addr).unwrap();
        s.write_all(b"POST /localize HTTP/1.1\r\nContent-Length: 1000\r\n\r\nabc")
            .unwrap();
    }
    let (st, health) = http(addr, "GET /health HTTP/1.1", b"");
    assert_eq!(st, 200, "{health}");
    assert!(health["served"].as_u64().unwrap() as usize >= answers.len() + bad.len());
    assert!(
        health["candidate_cache"]["keyframes"].as_u64().unwrap() >= 1
            && health["candidate_cache"]["mib"].as_f64().unwrap() > 0.0,
        "{health}"
    );

    metrics_and_request_ids(addr, answers.len());
    keep_alive_and_chunked(addr, &img, &kq, max_body);
    slow_clients(addr, 4);
    // An idle keep-alive connection does not hold the stop up.
    let mut idle = TcpStream::connect(addr).unwrap();
    idle.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut first = [0u8; 12];
    idle.read_exact(&mut first).unwrap();
    assert_eq!(&first, b"HTTP/1.1 200");
    let t = std::time::Instant::now();
    server.stop();
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());

    overload_and_time_limit(&map_path, &models, &scene);
}

/// Reads one response from a keep-alive connection (by its `Content-Length`): the status, the
/// head and the body.
fn read_response(s: &mut TcpStream) -> (u16, String, Vec<u8>) {
    let mut buf = Vec::new();
    let mut byte = [0u8; 1];
    while !buf.ends_with(b"\r\n\r\n") {
        assert_eq!(s.read(&mut byte).unwrap(), 1, "closed mid-head: {buf:?}");
        buf.push(byte[0]);
    }
    let head = String::from_utf8(buf).unwrap();
    let len: usize = header(&head, "content-length").unwrap().parse().unwrap();
    let mut body = vec![0u8; len];
    s.read_exact(&mut body).unwrap();
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    (status, head, body)
}

/// HTTP/1.1 keep-alive: several requests, a localization among them, on one connection; and
/// chunked uploads, answered like a body with a length, or refused past the size limit.
fn keep_alive_and_chunked(addr: SocketAddr, img: &[u8], kq: &str, max_body: usize) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    for i in 0..3 {
        s.write_all(format!("GET /health HTTP/1.1\r\nX-Request-Id: ka-{i}\r\n\r\n").as_bytes())
            .unwrap();
        let (st, head, body) = read_response(&mut s);
        assert_eq!(st, 200, "{head}");
        assert_eq!(
            header(&head, "x-request-id"),
            Some(format!("ka-{i}").as_str())
        );
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(v["status"], "ok");
    }
    let chunked = |data: &[u8], piece: usize| {
        let mut out = Vec::new();
        for c in data.chunks(piece) {
            out.extend_from_slice(format!("{:x}\r\n", c.len()).as_bytes());
            out.extend_from_slice(c);
            out.extend_from_slice(b"\r\n");
        }
        out.extend_from_slice(b"0\r\n\r\n");
        out
    };
    // The same connection: a chunked localization, then a health check.
    let mut req = format!(
        "POST /localize?{kq} HTTP/1.1\r\nContent-Type: image/png\r\nTransfer-Encoding: chunked\r\n\r\n"
    )
    .into_bytes();
    req.extend_from_slice(&chunked(img, 7000));
    s.write_all(&req).unwrap();
    let (st, head, body) = read_response(&mut s);
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(st, 200, "{head}{v}");
    assert!(v["inliers"].is_u64(), "{v}");
    s.write_all(b"GET /map HTTP/1.1\r\n\r\n").unwrap();
    let (st, _, _) = read_response(&mut s);
    assert_eq!(st, 200);

    // A chunked body past the limit: a 413 once it passes, and the connection closes.
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let mut req =
        format!("POST /localize?{kq} HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n").into_bytes();
    req.extend_from_slice(&chunked(&vec![0u8; max_body + 10], 1 << 16));
    let _ = s.write_all(&req);
    let (st, text) = status_of(&mut s);
    assert_eq!(st, 413, "{text}");
    assert!(text.contains("over the limit"), "{text}");
    assert_eq!(header(&text, "connection"), Some("close"), "{text}");
}

/// A localization that takes long (a large image on one worker): past its time limit it is
/// answered 503, and while it still runs, admission refuses new ones at once with a 503 and
/// `Retry-After`, until it is done.
fn overload_and_time_limit(
    map_path: &std::path::Path,
    models: &std::path::Path,
    scene: &SyntheticScene,
) {
    let opts = ServeLimits {
        threads: 1,
        max_body_bytes: 64 << 20,
        time_limit: Duration::from_millis(300),
        max_in_flight: 1,
        max_connections: 8,
        read_timeout: Duration::from_secs(5),
        request_read_limit: Duration::from_secs(10),
    };
    let server = Server::start(service(map_path, models), "127.0.0.1:0", opts).unwrap();
    let addr = server.addr();
    // A query frame scaled up 16x (2560x1920): about a second of feature extraction on one
    // worker.
    let q = &scene.query()[0];
    let small = scene.load_colour(q).unwrap();
    let big = image::imageops::resize(
        &small,
        small.width() * 16,
        small.height() * 16,
        image::imageops::FilterType::Triangle,
    );
    let k = q.k_colour;
    let kq = format!(
        "fx={}&fy={}&cx={}&cy={}",
        16.0 * k.fx,
        16.0 * k.fy,
        16.0 * k.cx,
        16.0 * k.cy
    );
    let body = png(&big);
    let head = format!("POST /localize?{kq} HTTP/1.1");
    let slow = {
        let (head, body) = (head.clone(), body.clone());
        std::thread::spawn(move || http(addr, &head, &body))
    };
    let in_flight = |addr| {
        let m = raw(addr, "GET /metrics HTTP/1.1\r\nConnection: close\r\n\r\n");
        m.lines().any(|l| l == "neuraloc_in_flight 1")
    };
    let t = std::time::Instant::now();
    while !in_flight(addr) {
        assert!(t.elapsed() < Duration::from_secs(30), "never in flight");
        std::thread::sleep(Duration::from_millis(5));
    }
    let (st, v) = slow.join().unwrap();
    assert_eq!(st, 503, "{v}");
    assert!(v["error"].as_str().unwrap().contains("time limit"), "{v}");
    // It still runs (admitted, past its limit): the next one is refused at once, with when
    // to retry.
    assert!(
        in_flight(addr),
        "the slow localization ended before its time limit"
    );
    let mut c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    c.write_all(
        format!(
            "{head}\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
            body.len()
        )
        .as_bytes(),
    )
    .unwrap();
    c.write_all(&body).unwrap();
    let (st, text) = status_of(&mut c);
    assert_eq!(st, 503, "{text}");
    assert!(text.contains("busy"), "{text}");
    assert_eq!(header(&text, "retry-after"), Some("1"), "{text}");
    let t = std::time::Instant::now();
    while in_flight(addr) {
        assert!(t.elapsed() < Duration::from_secs(60), "never finished");
        std::thread::sleep(Duration::from_millis(20));
    }
    let (st, health) = http(addr, "GET /health HTTP/1.1", b"");
    assert_eq!((st, &health["in_flight"]), (200, &serde_json::json!(0)));
    server.stop();
}

/// One raw exchange: the whole response text.
fn raw(addr: SocketAddr, request: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    String::from_utf8_lossy(&out).into_owned()
}

fn header<'a>(response: &'a str, name: &str) -> Option<&'a str> {
    let head = response.split("\r\n\r\n").next()?;
    head.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        k.eq_ignore_ascii_case(name).then(|| v.trim())
    })
}

/// `GET /metrics` counts what the test sent (localizations, their stages, the 4xx), and every
/// answer has a request id: the client's own when well-formed, a fresh one otherwise.
fn metrics_and_request_ids(addr: SocketAddr, localized: usize) {
    let r = raw(
        addr,
        "GET /metrics HTTP/1.1\r\nX-Request-Id: probe-1.a_b:c\r\nConnection: close\r\n\r\n",
    );
    assert!(r.starts_with("HTTP/1.1 200"), "{r}");
    assert_eq!(header(&r, "x-request-id"), Some("probe-1.a_b:c"));
    assert!(header(&r, "content-type")
        .unwrap()
        .starts_with("text/plain; version=0.0.4"));
    let text = r.split("\r\n\r\n").nth(1).unwrap();
    let value = |line_start: &str| -> f64 {
        text.lines()
            .find(|l| l.starts_with(line_start))
            .unwrap_or_else(|| panic!("no {line_start} in\n{text}"))
            .rsplit(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let ok = value("neuraloc_requests_total{endpoint=\"/localize\",status=\"200\"}");
    assert!(ok as usize >= localized, "{text}");
    assert!(value("neuraloc_requests_total{endpoint=\"/localize\",status=\"415\"}") >= 1.0);
    assert!(value("neuraloc_requests_total{endpoint=\"other\",status=\"404\"}") >= 1.0);
    assert_eq!(
        value("neuraloc_stage_duration_seconds_count{stage=\"features\"}"),
        value("neuraloc_localizations_total{pose=\"true\"}")
            + value("neuraloc_localizations_total{pose=\"false\"}")
    );
    assert!(value("neuraloc_resident_memory_bytes") > 1e6);
    assert_eq!(value("neuraloc_in_flight"), 0.0);
    assert_eq!(value("neuraloc_worker_threads"), 4.0);

    // A malformed id (spaces) is replaced; two fresh ids differ.
    let a = raw(
        addr,
        "GET /health HTTP/1.1\r\nX-Request-Id: has spaces\r\nConnection: close\r\n\r\n",
    );
    let b = raw(addr, "GET /nowhere HTTP/1.1\r\nConnection: close\r\n\r\n");
    let (ia, ib) = (
        header(&a, "x-request-id").unwrap(),
        header(&b, "x-request-id").unwrap(),
    );
    assert!(
        !ia.is_empty() && ia != "has spaces" && ia != ib,
        "{ia} {ib}"
    );
}

/// Reads a whole response from a client socket; the status code (0 when none came).
fn status_of(s: &mut TcpStream) -> (u16, String) {
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).into_owned();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, text)
}

/// Clients that stall or trickle do not hold the workers: each gets a 408 within the read
/// limits (0.8 s of silence, 3 s for a whole request), and while more of them than there are
/// `workers` are connected, a well-behaved client is still answered.
fn slow_clients(addr: SocketAddr, workers: usize) {
    use std::time::Instant;
    // Headers sent, body promised, then silence.
    let stalled: Vec<TcpStream> = (0..workers + 2)
        .map(|_| {
            let mut s = TcpStream::connect(addr).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
            s.write_all(
                b"POST /localize?fx=1&fy=1&cx=1&cy=1 HTTP/1.1\r\nContent-Length: 5000\r\n\r\nabc",
            )
            .unwrap();
            s
        })
        .collect();
    // Headers never finished.
    let mut half_head = TcpStream::connect(addr).unwrap();
    half_head
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    half_head
        .write_all(b"GET /health HTTP/1.1\r\nHost: x")
        .unwrap();

    // Meanwhile a normal client gets its answer, within the time it takes the workers to drop
    // the stalled ones (not forever).
    let t = Instant::now();
    let (st, health) = http(addr, "GET /health HTTP/1.1", b"");
    assert_eq!(st, 200, "{health}");
    assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());

    let t = Instant::now();
    for mut s in stalled.into_iter().chain([half_head]) {
        let (st, text) = status_of(&mut s);
        assert_eq!(st, 408, "{text}");
        assert!(text.contains("request timeout"), "{text}");
    }
    assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());

    // A trickle: one byte every 0.3 s never trips the silence limit but runs past the
    // whole-request limit.
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let t = Instant::now();
    let head = b"POST /localize?fx=1&fy=1&cx=1&cy=1 HTTP/1.1\r\nContent-Length: 100000\r\n\r\n";
    s.write_all(head).unwrap();
    // Trickle until the answer comes (reading between bytes, so that the answer is taken
    // before the server closes).
    let mut got = Vec::new();
    while t.elapsed() < Duration::from_secs(8) && got.is_empty() {
        std::thread::sleep(Duration::from_millis(300));
        let _ = s.write_all(b"x");
        s.set_nonblocking(true).unwrap();
        let mut buf = [0u8; 4096];
        if let Ok(n) = s.read(&mut buf) {
            got.extend_from_slice(&buf[..n]);
        }
        s.set_nonblocking(false).unwrap();
    }
    let (_, rest) = status_of(&mut s);
    let text = format!("{}{rest}", String::from_utf8_lossy(&got));
    let st: u16 = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    assert_eq!(st, 408, "{text}");
    assert!(text.contains("time limit"), "{text}");
    assert!(t.elapsed() < Duration::from_secs(8), "{:?}", t.elapsed());
    let (st, health) = http(addr, "GET /health HTTP/1.1", b"");
    assert_eq!(st, 200, "{health}");
}
