#![no_main]
//! One HTTP request as the service reads it, from raw bytes: the head (httparse and the
//! checks on it), the target's path and query parameters, then the POST's image and fields
//! (raw or multipart), the intrinsics, the prior pose and the image decoding, each on whatever
//! the earlier step left. Errors are expected; only panics and crashes are findings.
use libfuzzer_sys::fuzz_target;
use neuraloc::serve::http::{parse_head, ReadFailure};
use neuraloc::serve::request::{
    decode_image, image_and_fields, intrinsics_from, prior_from, query_pairs, url_path,
};

fuzz_target!(|data: &[u8]| {
    let head = match parse_head(data) {
        Ok(Some(h)) => h,
        Ok(None) | Err(ReadFailure::Gone) | Err(ReadFailure::Reject(_)) => return,
    };
    let _ = url_path(&head.target);
    let mut pairs = query_pairs(&head.target);
    pairs.extend(head.headers.iter().cloned());
    let Ok((image, fields)) =
        image_and_fields(&head.early_body, head.header("content-type"), &pairs)
    else {
        return;
    };
    if let Ok(p) = intrinsics_from(&fields) {
        let _ = p.with_size(640, 480);
    }
    let _ = prior_from(&fields);
    let _ = decode_image(image);
});
