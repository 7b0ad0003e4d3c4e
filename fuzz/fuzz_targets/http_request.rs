#![no_main]
//! One localization request as the service reads it, from raw bytes: the head split with
//! httparse (the HTTP framing itself is hyper's, fuzzed upstream), then everything of ours on
//! the parts: the target's path and query parameters, the image and fields of the body (raw
//! or multipart), the intrinsics, the prior pose, and the image decoding. Errors are expected;
//! only panics and crashes are findings.
use libfuzzer_sys::fuzz_target;
use neuraloc::serve::request::{decode_image, localize_inputs, url_path};

fuzz_target!(|data: &[u8]| {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    let Ok(httparse::Status::Complete(len)) = req.parse(data) else {
        return;
    };
    let Some(target) = req.path else {
        return;
    };
    let _ = url_path(target);
    let pairs: Vec<(String, String)> = req
        .headers
        .iter()
        .filter_map(|h| Some((h.name.to_string(), std::str::from_utf8(h.value).ok()?.to_string())))
        .collect();
    let Ok(inputs) = localize_inputs(target, &pairs, &data[len..]) else {
        return;
    };
    let _ = inputs.pinhole.with_size(640, 480);
    let _ = decode_image(inputs.image);
});
