//! Reading a localization request: the encoded image (a raw PNG/JPEG body or a
//! `multipart/form-data` part) and the query camera's intrinsics (query parameters, headers or
//! form fields). Everything here is a pure function of the request's parts, so the malformed
//! cases are unit-tested without a socket.
//!
//! The multipart reader is written by hand: it only needs to find named parts in a body that is
//! already in memory and bounded in size, which is a few lines, where the multipart crates bring
//! streaming machinery (and async runtimes) the service does not use.

use crate::geometry::Intrinsics;
use crate::localize::wire::{parse_intrinsics, parse_number};
use image::{ImageFormat, ImageReader, Limits};
use std::io::Cursor;

/// A request the service refuses, with the HTTP status and the reason sent back as JSON.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{status}: {reason}")]
pub struct Rejection {
    pub status: u16,
    pub reason: String,
}

impl Rejection {
    pub fn new(status: u16, reason: impl Into<String>) -> Self {
        Self {
            status,
            reason: reason.into(),
        }
    }
    pub fn bad(reason: impl Into<String>) -> Self {
        Self::new(400, reason)
    }
}

/// The four numbers of a pinhole camera; the image size comes from the decoded image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Pinhole {
    pub fn with_size(&self, width: u32, height: u32) -> Result<Intrinsics, Rejection> {
        Intrinsics::new(self.fx, self.fy, self.cx, self.cy, width, height)
            .map_err(|e| Rejection::bad(format!("bad intrinsics: {e}")))
    }
}

/// Decodes `%XX` and `+` in a query-string component.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'+' => out.push(b' '),
            b'%' if i + 2 < b.len() => {
                let hex = std::str::from_utf8(&b[i + 1..i + 3]).ok();
                match hex.and_then(|h| u8::from_str_radix(h, 16).ok()) {
                    Some(v) => {
                        out.push(v);
                        i += 2;
                    }
                    None => out.push(b'%'),
                }
            }
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// `key=value` pairs of a URL's query string (after `?`), decoded.
pub fn query_pairs(url: &str) -> Vec<(String, String)> {
    let Some((_, q)) = url.split_once('?') else {
        return Vec::new();
    };
    q.split('&')
        .filter(|p| !p.is_empty())
        .map(|p| match p.split_once('=') {
            Some((k, v)) => (percent_decode(k), percent_decode(v)),
            None => (percent_decode(p), String::new()),
        })
        .collect()
}

/// The path of a URL, without its query string.
pub fn url_path(url: &str) -> &str {
    url.split_once('?').map_or(url, |(p, _)| p)
}

fn number(name: &str, v: &str) -> Result<f64, Rejection> {
    parse_number(name, v).map_err(|e| Rejection::bad(format!("intrinsics: {e}")))
}

/// The intrinsics from `(name, value)` sources, looked up in order: a combined
/// `intrinsics=fx,fy,cx,cy`, or the four `fx`, `fy`, `cx`, `cy` separately. Names are matched
/// without case and with an optional `x-` prefix, so the same call reads query parameters,
/// headers (`X-Fx`, `X-Intrinsics`) and form fields.
pub fn intrinsics_from(pairs: &[(String, String)]) -> Result<Pinhole, Rejection> {
    let get = |name: &str| {
        pairs.iter().find_map(|(k, v)| {
            let k = k.trim().to_ascii_lowercase();
            let k = k.strip_prefix("x-").unwrap_or(&k);
            (k == name).then(|| v.clone())
        })
    };
    if let Some(all) = get("intrinsics") {
        let [fx, fy, cx, cy] = parse_intrinsics(&all)
            .map_err(|e| Rejection::bad(format!("intrinsics={all:?}: {e}")))?;
        return Ok(Pinhole { fx, fy, cx, cy });
    }
    let mut out = [0.0; 4];
    let mut missing = Vec::new();
    for (slot, name) in out.iter_mut().zip(["fx", "fy", "cx", "cy"]) {
        match get(name) {
            Some(v) => *slot = number(name, &v)?,
            None => missing.push(name),
        }
    }
    if !missing.is_empty() {
        return Err(Rejection::bad(format!(
            "missing intrinsics {}: give query parameters fx,fy,cx,cy (or intrinsics=fx,fy,cx,cy), \
             headers X-Fx.. / X-Intrinsics, or multipart fields",
            missing.join(",")
        )));
    }
    Ok(Pinhole {
        fx: out[0],
        fy: out[1],
        cx: out[2],
        cy: out[3],
    })
}

/// One part of a multipart body.
#[derive(Debug, Clone, PartialEq)]
pub struct Part<'a> {
    pub name: Option<String>,
    pub filename: Option<String>,
    pub content_type: Option<String>,
    pub data: &'a [u8],
}

fn find(hay: &[u8], needle: &[u8], from: usize) -> Option<usize> {
    if needle.is_empty() || from > hay.len() {
        return None;
    }
    hay[from..]
        .windows(needle.len())
        .position(|w| w == needle)
        .map(|p| p + from)
}

/// The `boundary` of a `multipart/form-data` content type.
pub fn multipart_boundary(content_type: &str) -> Option<String> {
    let (kind, params) = content_type.split_once(';')?;
    if !kind.trim().eq_ignore_ascii_case("multipart/form-data") {
        return None;
    }
    params.split(';').find_map(|p| {
        let (k, v) = p.split_once('=')?;
        k.trim()
            .eq_ignore_ascii_case("boundary")
            .then(|| v.trim().trim_matches('"').to_string())
            .filter(|b| !b.is_empty() && b.len() <= 200)
    })
}

fn disposition_param(line: &str, key: &str) -> Option<String> {
    line.split(';').find_map(|p| {
        let (k, v) = p.split_once('=')?;
        k.trim()
            .eq_ignore_ascii_case(key)
            .then(|| v.trim().trim_matches('"').to_string())
    })
}

/// Splits a multipart body into its parts.
pub fn multipart_parts<'a>(body: &'a [u8], boundary: &str) -> Result<Vec<Part<'a>>, Rejection> {
    let delim = format!("--{boundary}").into_bytes();
    let bad = |why: &str| Rejection::bad(format!("multipart body: {why}"));
    let mut pos = find(body, &delim, 0).ok_or_else(|| bad("no boundary line"))? + delim.len();
    let mut parts = Vec::new();
    loop {
        if body[pos..].starts_with(b"--") {
            return Ok(parts);
        }
        // The rest of the boundary line.
        let line_end = find(body, b"\r\n", pos).ok_or_else(|| bad("truncated boundary line"))?;
        let head_start = line_end + 2;
        let head_end =
            find(body, b"\r\n\r\n", head_start).ok_or_else(|| bad("a part without headers end"))?;
        let headers = std::str::from_utf8(&body[head_start..head_end])
            .map_err(|_| bad("part headers are not UTF-8"))?;
        let data_start = head_end + 4;
        let mut next_delim = b"\r\n".to_vec();
        next_delim.extend_from_slice(&delim);
        let data_end = find(body, &next_delim, data_start)
            .ok_or_else(|| bad("a part without a closing boundary"))?;
        let mut part = Part {
            name: None,
            filename: None,
            content_type: None,
            data: &body[data_start..data_end],
        };
        for h in headers.split("\r\n") {
            let Some((k, v)) = h.split_once(':') else {
                continue;
            };
            if k.trim().eq_ignore_ascii_case("content-disposition") {
                part.name = disposition_param(v, "name");
                part.filename = disposition_param(v, "filename");
            } else if k.trim().eq_ignore_ascii_case("content-type") {
                part.content_type = Some(v.trim().to_string());
            }
        }
        parts.push(part);
        if parts.len() > 64 {
            return Err(bad("more than 64 parts"));
        }
        pos = data_end + next_delim.len();
    }
}

/// Largest side of an accepted image, in pixels: far above any camera the pipeline is meant
/// for, low enough that a decompression bomb cannot allocate much.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Decodes a PNG or JPEG (recognised by its bytes, not by what the client claims).
pub fn decode_image(bytes: &[u8]) -> Result<image::RgbImage, Rejection> {
    if bytes.is_empty() {
        return Err(Rejection::bad("empty image: POST a PNG or JPEG body"));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Rejection::bad(format!("image: {e}")))?;
    match reader.format() {
        Some(ImageFormat::Png | ImageFormat::Jpeg) => {}
        Some(f) => {
            return Err(Rejection::new(
                415,
                format!("image: {f:?} is not accepted; send PNG or JPEG"),
            ))
        }
        None => {
            return Err(Rejection::new(
                415,
                "image: not a PNG or JPEG (unrecognised bytes)",
            ))
        }
    }
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(512 << 20);
    let mut reader = reader;
    reader.limits(limits);
    let img = reader
        .decode()
        .map_err(|e| Rejection::bad(format!("image: cannot decode: {e}")))?;
    Ok(img.to_rgb8())
}

/// The image bytes and intrinsics of a POST, from a raw body or a multipart form.
pub fn image_and_intrinsics<'a>(
    body: &'a [u8],
    content_type: Option<&str>,
    query_and_headers: &[(String, String)],
) -> Result<(&'a [u8], Pinhole), Rejection> {
    let (image, pairs) = image_and_fields(body, content_type, query_and_headers)?;
    Ok((image, intrinsics_from(&pairs)?))
}

/// Named values of a request (query parameters, headers, form fields), in order.
pub type Fields = Vec<(String, String)>;

/// The image bytes of a POST and its fields: the query parameters and headers, plus a
/// multipart form's text fields.
pub fn image_and_fields<'a>(
    body: &'a [u8],
    content_type: Option<&str>,
    query_and_headers: &[(String, String)],
) -> Result<(&'a [u8], Fields), Rejection> {
    let mut pairs = query_and_headers.to_vec();
    if let Some(ct) = content_type {
        if ct.trim().to_ascii_lowercase().starts_with("multipart/") {
            let boundary = multipart_boundary(ct).ok_or_else(|| {
                Rejection::bad("multipart body without a boundary (or not multipart/form-data)")
            })?;
            let parts = multipart_parts(body, &boundary)?;
            let mut image = None;
            for p in &parts {
                match p.name.as_deref() {
                    Some("image") | Some("file") => image = image.or(Some(p.data)),
                    Some(n) if p.filename.is_none() => {
                        if let Ok(v) = std::str::from_utf8(p.data) {
                            pairs.push((n.to_string(), v.to_string()));
                        }
                    }
                    _ if p.filename.is_some() => image = image.or(Some(p.data)),
                    _ => {}
                }
            }
            let image = image.ok_or_else(|| {
                Rejection::bad("multipart body without an `image` part (or a file part)")
            })?;
            return Ok((image, pairs));
        }
    }
    Ok((body, pairs))
}

/// The prior pose of a query, when it gives one: `prior=qw,qx,qy,qz,tx,ty,tz`, camera to
/// world, as the answer's `qw_qx_qy_qz_tx_ty_tz` (so that a client of a video passes back
/// the previous answer), as a query parameter, an `X-Prior` header or a form field.
pub fn prior_from(
    pairs: &[(String, String)],
) -> Result<Option<neuraloc_geometry::Pose>, Rejection> {
    let Some(v) = pairs.iter().find_map(|(k, v)| {
        let k = k.trim().to_ascii_lowercase();
        (k.strip_prefix("x-").unwrap_or(&k) == "prior").then_some(v)
    }) else {
        return Ok(None);
    };
    let bad = |why: String| Rejection::bad(format!("prior={v:?}: {why}"));
    let values: Vec<f64> = v
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad("not seven numbers qw,qx,qy,qz,tx,ty,tz".into()))?;
    let [qw, qx, qy, qz, tx, ty, tz] = values[..] else {
        return Err(bad(format!(
            "{} numbers, not seven (qw,qx,qy,qz,tx,ty,tz)",
            values.len()
        )));
    };
    crate::geometry::pose::pose_from_quaternion([tx, ty, tz], [qw, qx, qy, qz])
        .map(Some)
        .map_err(|e| bad(e.to_string()))
}

/// What a `POST /localize` carries, read from its parts: the encoded image (a slice of the
/// body) and the query's camera and prior.
#[derive(Debug)]
pub struct LocalizeInputs<'a> {
    pub image: &'a [u8],
    pub pinhole: Pinhole,
    pub prior: Option<neuraloc_geometry::Pose>,
}

/// Reads a `POST /localize` from its target (path and query), its headers, and its body: the
/// fields come from the query parameters, then the headers, then a multipart form.
pub fn localize_inputs<'a>(
    target: &str,
    headers: &[(String, String)],
    body: &'a [u8],
) -> Result<LocalizeInputs<'a>, Rejection> {
    let mut pairs = query_pairs(target);
    pairs.extend(headers.iter().cloned());
    let content_type = headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case("content-type"))
        .map(|(_, v)| v.as_str());
    let (image, fields) = image_and_fields(body, content_type, &pairs)?;
    Ok(LocalizeInputs {
        image,
        pinhole: intrinsics_from(&fields)?,
        prior: prior_from(&fields)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pairs(v: &[(&str, &str)]) -> Vec<(String, String)> {
        v.iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    }

    #[test]
    fn a_prior_is_seven_numbers_camera_to_world_or_nothing() {
        let pairs = |k: &str, v: &str| vec![(k.to_string(), v.to_string())];
        assert_eq!(prior_from(&pairs("fx", "1")).unwrap(), None);
        // A quarter turn about z, not normalised on input, at (1, 2, 3).
        let p = prior_from(&pairs("X-Prior", "2, 0, 0, 2, 1, 2, 3"))
            .unwrap()
            .unwrap();
        assert_eq!(p.translation.vector, nalgebra::Vector3::new(1.0, 2.0, 3.0));
        let x = p.rotation * nalgebra::Vector3::x();
        assert!((x - nalgebra::Vector3::y()).norm() < 1e-12, "{x}");
        for (v, why) in [
            ("1,0,0,0,1,2", "6 numbers"),
            ("1,0,0,0,1,2,3,4", "8 numbers"),
            ("1,0,0,0,1,2,x", "not seven numbers"),
            ("1,0,0,0,1,NaN,3", "prior="),
            ("0,0,0,0,1,2,3", "prior="),
        ] {
            let e = prior_from(&pairs("prior", v)).unwrap_err();
            assert_eq!(e.status, 400);
            assert!(e.reason.contains(why), "{v}: {}", e.reason);
        }
    }

    #[test]
    fn intrinsics_from_parameters_headers_and_combined() {
        let q = query_pairs("/localize?fx=500&fy=501.5&cx=%2032&cy=24");
        let k = intrinsics_from(&q).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (500.0, 501.5, 32.0, 24.0));
        let k = intrinsics_from(&pairs(&[("X-Intrinsics", "1,2,3,4")])).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (1.0, 2.0, 3.0, 4.0));
        let e = intrinsics_from(&pairs(&[("fx", "1"), ("fy", "2")])).unwrap_err();
        assert_eq!(e.status, 400);
        assert!(e.reason.contains("cx,cy"), "{e}");
        let e = intrinsics_from(&pairs(&[("intrinsics", "1,2,3")])).unwrap_err();
        assert!(e.reason.contains("four"), "{e}");
        let e = intrinsics_from(&pairs(&[("intrinsics", "1,2,NaN,4")])).unwrap_err();
        assert!(e.reason.contains("finite"), "{e}");
        let e = intrinsics_from(&pairs(&[("intrinsics", "1,x,3,4")])).unwrap_err();
        assert!(e.reason.contains("not a number"), "{e}");
        assert_eq!(url_path("/a/b?c=d"), "/a/b");
    }

    #[test]
    fn multipart_parts_and_bad_bodies() {
        let body = b"--XyZ\r\nContent-Disposition: form-data; name=\"fx\"\r\n\r\n100\r\n\
--XyZ\r\nContent-Disposition: form-data; name=\"image\"; filename=\"a.png\"\r\nContent-Type: image/png\r\n\r\n\x89PNG\r\n--\r\n\
--XyZ--\r\n";
        let ct = "multipart/form-data; boundary=\"XyZ\"";
        assert_eq!(multipart_boundary(ct).as_deref(), Some("XyZ"));
        let parts = multipart_parts(body, "XyZ").unwrap();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[0].data, b"100");
        assert_eq!(parts[1].filename.as_deref(), Some("a.png"));
        assert_eq!(parts[1].data, b"\x89PNG\r\n--");
        let q = pairs(&[("fy", "1"), ("cx", "2"), ("cy", "3")]);
        let (img, k) = image_and_intrinsics(body, Some(ct), &q).unwrap();
        assert_eq!(img, b"\x89PNG\r\n--");
        assert_eq!(k.fx, 100.0);
        // Truncated at every offset: an error or a shorter form, never a panic.
        for n in 0..body.len() {
            let _ = multipart_parts(&body[..n], "XyZ");
        }
        assert!(multipart_parts(b"no boundary here", "XyZ").is_err());
        assert!(multipart_boundary("multipart/form-data").is_none());
        assert!(multipart_boundary("text/plain; boundary=a").is_none());
    }

    #[test]
    fn decode_refuses_foreign_and_truncated_images() {
        let mut png = Vec::new();
        image::RgbImage::from_pixel(8, 6, image::Rgb([1, 2, 3]))
            .write_to(&mut Cursor::new(&mut png), ImageFormat::Png)
            .unwrap();
        let img = decode_image(&png).unwrap();
        assert_eq!(img.dimensions(), (8, 6));
        assert_eq!(decode_image(b"").unwrap_err().status, 400);
        assert_eq!(decode_image(b"{\"json\": true}").unwrap_err().status, 415);
        let e = decode_image(&png[..png.len() / 2]).unwrap_err();
        assert_eq!(e.status, 400, "{e}");
        let mut gif = b"GIF89a".to_vec();
        gif.extend_from_slice(&[0; 20]);
        assert_eq!(decode_image(&gif).unwrap_err().status, 415);
    }
}
