//! The on-disk feature cache: per frame, keypoints and scores (f32), descriptors, the dense
//! descriptor map and optionally the context map (f16), in one file under
//! `<dir>/<model key>/<content hash>.nlf`. Files are written to a temporary name and renamed,
//! carry a header and a SHA-256 of the payload, and are memory-mapped when reused; a corrupt
//! or foreign file is refused by `load` and rebuilt by `get_or_compute`.
//!
//! Layout (little endian): a 256-byte header (magic, version, counts and sizes, the model key,
//! the content hash, the payload checksum), then 64-byte aligned sections: keypoints
//! `n x 2 f32`, scores `n f32`, descriptors `n x dim f16`, dense map `h x w x dim f16`, context
//! map `h x w x c f16` (both pixel-major). The context map is stored as its producer lays it
//! out (DeepLab: cell `(i, j)` centred on pixel `(16 j, 16 i)`, see `crate::deeplab`).

use neuraloc_util::fs::write_atomically;
use std::fs;
use std::path::{Path, PathBuf};

use half::f16;
use sha2::{Digest, Sha256};

use crate::image_input::{RgbImage, RgbPixels};
use crate::keypoints::DenseMap;
use crate::local::{DenseDescriptors, LocalFeatures};

const MAGIC: &[u8; 8] = b"NLFEAT\0\x01";
const VERSION: u32 = 1;
const HEADER_LEN: usize = 256;
const MAX_KEY_LEN: usize = 96;
const ALIGN: usize = 64;

/// Why the cache cannot serve or store an entry.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("feature cache {path}: I/O error: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("feature cache file {path} is not usable: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error(
        "feature cache: model key `{0}` is empty, too long or has characters unsafe in a file name"
    )]
    BadKey(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CacheError + '_ {
    move |source| CacheError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// SHA-256 of an image's size and pixels: the cache key of its content.
pub fn content_hash<I: RgbPixels + ?Sized>(img: &I) -> [u8; 32] {
    let (w, ht) = img.size();
    let mut h = Sha256::new();
    h.update(w.to_le_bytes());
    h.update(ht.to_le_bytes());
    h.update(img.bytes());
    h.finalize().into()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Sizes recorded in the header.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Dims {
    n: usize,
    dim: usize,
    image: [u32; 2],
    dense: [usize; 2],
    dense_stride: [f32; 2],
    /// Context channels, height, width (0 when absent).
    ctx: [usize; 3],
}

impl Dims {
    /// Byte lengths of the five sections; `None` when a header's sizes overflow (a corrupt
    /// file), which sizes of features in memory never do.
    fn checked_sections(&self) -> Option<[usize; 5]> {
        let product = |v: &[usize]| v.iter().try_fold(1usize, |a, &b| a.checked_mul(b));
        Some([
            product(&[self.n, 2, 4])?,
            product(&[self.n, 4])?,
            product(&[self.n, self.dim, 2])?,
            product(&[self.dense[0], self.dense[1], self.dim, 2])?,
            product(&[self.ctx[0], self.ctx[1], self.ctx[2], 2])?,
        ])
    }

    fn sections(&self) -> [usize; 5] {
        self.checked_sections()
            .expect("section sizes were checked when the header was read or the features made")
    }

    /// Section offsets from the file start, and the total file length (`None`: they
    /// overflow).
    fn layout(&self) -> Option<([usize; 5], usize)> {
        let mut off = [0usize; 5];
        let mut at = HEADER_LEN;
        for (o, len) in off.iter_mut().zip(self.checked_sections()?) {
            *o = at;
            at = at.checked_add(len)?.checked_next_multiple_of(ALIGN)?;
        }
        Some((off, at))
    }
}

/// A cached frame, memory-mapped.
pub struct CachedFeatures {
    mmap: memmap2::Mmap,
    dims: Dims,
    offsets: [usize; 5],
    model: String,
    path: PathBuf,
}

impl CachedFeatures {
    fn section<T: bytemuck::Pod>(&self, i: usize) -> &[T] {
        let len = self.dims.sections()[i];
        bytemuck::cast_slice(&self.mmap[self.offsets[i]..self.offsets[i] + len])
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn model(&self) -> &str {
        &self.model
    }

    pub fn len(&self) -> usize {
        self.dims.n
    }

    pub fn is_empty(&self) -> bool {
        self.dims.n == 0
    }

    pub fn dim(&self) -> usize {
        self.dims.dim
    }

    pub fn keypoints(&self) -> &[[f32; 2]] {
        bytemuck::cast_slice(self.section::<f32>(0))
    }

    pub fn scores(&self) -> &[f32] {
        self.section(1)
    }

    /// `n x dim` descriptors in f16.
    pub fn descriptors(&self) -> &[f16] {
        self.section(2)
    }

    /// The dense descriptor map (`h x w x dim`, f16), with `(h, w)`.
    pub fn dense(&self) -> (&[f16], [usize; 2]) {
        (self.section(3), self.dims.dense)
    }

    /// The context map (`h x w x c`, f16) with `(c, h, w)`, if one was stored.
    pub fn context(&self) -> Option<(&[f16], [usize; 3])> {
        (self.dims.ctx[0] > 0).then(|| (self.section(4), self.dims.ctx))
    }

    fn to_dense(data: &[f16], c: usize, hw: [usize; 2]) -> DenseMap {
        DenseMap {
            c,
            h: hw[0],
            w: hw[1],
            data: data.iter().map(|v| v.to_f32()).collect(),
        }
    }

    /// The features in f32 (descriptors as stored, so unit length to f16 precision).
    pub fn to_local_features(&self) -> LocalFeatures {
        let d = self.dims;
        LocalFeatures {
            model: self.model.clone(),
            image_width: d.image[0],
            image_height: d.image[1],
            keypoints: self.keypoints().to_vec(),
            scores: self.scores().to_vec(),
            dim: d.dim,
            descriptors: self.descriptors().iter().map(|v| v.to_f32()).collect(),
            dense: DenseDescriptors {
                map: Self::to_dense(self.dense().0, d.dim, d.dense),
                stride_x: d.dense_stride[0],
                stride_y: d.dense_stride[1],
            },
        }
    }

    /// The context map in f32, if stored.
    pub fn context_map(&self) -> Option<DenseMap> {
        self.context()
            .map(|(data, [c, h, w])| Self::to_dense(data, c, [h, w]))
    }
}

/// A directory of cached frame features.
#[derive(Clone, Debug)]
pub struct FeatureCache {
    dir: PathBuf,
}

impl FeatureCache {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn check_key(key: &str) -> Result<(), CacheError> {
        let ok = !key.is_empty()
            && key.len() <= MAX_KEY_LEN
            && key
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            && !key.starts_with('.');
        if ok {
            Ok(())
        } else {
            Err(CacheError::BadKey(key.to_string()))
        }
    }

    /// The file for `model` and content `hash`.
    pub fn entry_path(&self, model: &str, hash: &[u8; 32]) -> PathBuf {
        self.dir.join(model).join(format!("{}.nlf", hex(hash)))
    }

    /// Opens a cached entry: `Ok(None)` when absent, an error naming the file when it is
    /// corrupt, truncated, foreign or for another model/image.
    pub fn load(&self, model: &str, hash: &[u8; 32]) -> Result<Option<CachedFeatures>, CacheError> {
        Self::check_key(model)?;
        let path = self.entry_path(model, hash);
        if !path.exists() {
            return Ok(None);
        }
        open_entry(&path, model, hash).map(Some)
    }

    /// Writes an entry atomically and returns it memory-mapped.
    pub fn store(
        &self,
        hash: &[u8; 32],
        features: &LocalFeatures,
        context: Option<&DenseMap>,
    ) -> Result<CachedFeatures, CacheError> {
        Self::check_key(&features.model)?;
        let path = self.entry_path(&features.model, hash);
        let dir = path.parent().expect("entry has a parent");
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        let bytes = encode(features, context, hash);
        write_atomically(&path, &bytes).map_err(|source| CacheError::Io {
            path: path.clone(),
            source,
        })?;
        open_entry(&path, &features.model, hash)
    }

    /// The cached entry for `image` under `model`, computing and storing it when missing or
    /// unusable (a corrupt or foreign file is replaced).
    pub fn get_or_compute(
        &self,
        model: &str,
        image: &RgbImage,
        compute: impl FnOnce() -> (LocalFeatures, Option<DenseMap>),
    ) -> Result<CachedFeatures, CacheError> {
        let hash = content_hash(image);
        match self.load(model, &hash) {
            Ok(Some(c)) => return Ok(c),
            Ok(None) | Err(CacheError::Corrupt { .. }) => {}
            Err(e) => return Err(e),
        }
        let (features, context) = compute();
        if features.model != model {
            return Err(CacheError::BadKey(format!(
                "{} (features computed by `{}`)",
                model, features.model
            )));
        }
        self.store(&hash, &features, context.as_ref())
    }
}

fn put_u32(b: &mut Vec<u8>, v: usize) {
    b.extend_from_slice(&(v as u32).to_le_bytes());
}

fn encode(f: &LocalFeatures, ctx: Option<&DenseMap>, hash: &[u8; 32]) -> Vec<u8> {
    let dims = Dims {
        n: f.keypoints.len(),
        dim: f.dim,
        image: [f.image_width, f.image_height],
        dense: [f.dense.map.h, f.dense.map.w],
        dense_stride: [f.dense.stride_x, f.dense.stride_y],
        ctx: ctx.map_or([0; 3], |c| [c.c, c.h, c.w]),
    };
    assert_eq!(f.dense.map.c, f.dim, "dense map dimension");
    let (offsets, total) = dims
        .layout()
        .expect("the sizes of features held in memory fit in memory");
    let mut out = vec![0u8; total];
    let sections: [Vec<u8>; 5] = [
        bytemuck::cast_slice(&f.keypoints).to_vec(),
        bytemuck::cast_slice(&f.scores).to_vec(),
        to_f16_bytes(&f.descriptors),
        to_f16_bytes(&f.dense.map.data),
        ctx.map_or_else(Vec::new, |c| to_f16_bytes(&c.data)),
    ];
    for ((o, s), len) in offsets.iter().zip(&sections).zip(dims.sections()) {
        assert_eq!(s.len(), len, "cache section length");
        out[*o..*o + len].copy_from_slice(s);
    }
    let checksum: [u8; 32] = Sha256::digest(&out[HEADER_LEN..]).into();
    let mut h = Vec::with_capacity(HEADER_LEN);
    h.extend_from_slice(MAGIC);
    put_u32(&mut h, VERSION as usize);
    for v in [
        dims.n,
        dims.dim,
        dims.image[0] as usize,
        dims.image[1] as usize,
    ] {
        put_u32(&mut h, v);
    }
    for v in [
        dims.dense[0],
        dims.dense[1],
        dims.ctx[0],
        dims.ctx[1],
        dims.ctx[2],
    ] {
        put_u32(&mut h, v);
    }
    for v in [dims.dense_stride, [0.0; 2]].concat() {
        h.extend_from_slice(&v.to_le_bytes());
    }
    h.extend_from_slice(&(total as u64).to_le_bytes());
    h.extend_from_slice(hash);
    h.extend_from_slice(&checksum);
    put_u32(&mut h, f.model.len());
    h.extend_from_slice(f.model.as_bytes());
    assert!(h.len() <= HEADER_LEN, "cache header overflow");
    out[..h.len()].copy_from_slice(&h);
    out
}

fn to_f16_bytes(v: &[f32]) -> Vec<u8> {
    let h: Vec<f16> = v.iter().map(|&x| f16::from_f32(x)).collect();
    bytemuck::cast_slice(&h).to_vec()
}

fn open_entry(path: &Path, model: &str, hash: &[u8; 32]) -> Result<CachedFeatures, CacheError> {
    let corrupt = |reason: &str| CacheError::Corrupt {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    };
    let file = fs::File::open(path).map_err(io_err(path))?;
    // SAFETY: cache files are only ever replaced by rename, never modified in place, so the
    // mapping stays valid while open.
    let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(io_err(path))?;
    if mmap.len() < HEADER_LEN || &mmap[..8] != MAGIC {
        return Err(corrupt(
            "not a neuraloc feature cache file (bad magic or too short)",
        ));
    }
    let mut at = 8;
    let mut u32_at = || {
        let v = u32::from_le_bytes(mmap[at..at + 4].try_into().expect("4 bytes"));
        at += 4;
        v as usize
    };
    let version = u32_at();
    if version != VERSION as usize {
        return Err(corrupt(&format!("version {version}, expected {VERSION}")));
    }
    let (n, dim, iw, ih) = (u32_at(), u32_at(), u32_at(), u32_at());
    let (dh, dw, cc, ch, cw) = (u32_at(), u32_at(), u32_at(), u32_at(), u32_at());
    let f32_at = |i: usize| f32::from_le_bytes(mmap[i..i + 4].try_into().expect("4 bytes"));
    let strides = [f32_at(at), f32_at(at + 4), f32_at(at + 8), f32_at(at + 12)];
    at += 16;
    let total = u64::from_le_bytes(mmap[at..at + 8].try_into().expect("8 bytes")) as usize;
    at += 8;
    let stored_hash = &mmap[at..at + 32];
    let checksum = &mmap[at + 32..at + 64];
    at += 64;
    let key_len = u32::from_le_bytes(mmap[at..at + 4].try_into().expect("4 bytes")) as usize;
    at += 4;
    if key_len > MAX_KEY_LEN {
        return Err(corrupt("model key length out of range"));
    }
    let stored_model = std::str::from_utf8(&mmap[at..at + key_len])
        .map_err(|_| corrupt("model key is not UTF-8"))?
        .to_string();
    let dims = Dims {
        n,
        dim,
        image: [iw as u32, ih as u32],
        dense: [dh, dw],
        dense_stride: [strides[0], strides[1]],
        ctx: [cc, ch, cw],
    };
    let (offsets, expect_total) = dims
        .layout()
        .ok_or_else(|| corrupt("the section sizes in its header overflow"))?;
    if total != expect_total || mmap.len() != total {
        return Err(corrupt(&format!(
            "length {} does not match its header ({expect_total} expected): truncated?",
            mmap.len()
        )));
    }
    if stored_model != model || stored_hash != hash {
        return Err(corrupt(&format!(
            "holds features of `{stored_model}` for another image; expected `{model}`"
        )));
    }
    let actual: [u8; 32] = Sha256::digest(&mmap[HEADER_LEN..]).into();
    if actual != checksum {
        return Err(corrupt("payload checksum mismatch"));
    }
    Ok(CachedFeatures {
        mmap,
        dims,
        offsets,
        model: stored_model,
        path: path.to_path_buf(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_features(model: &str) -> (LocalFeatures, DenseMap) {
        let dim = 4;
        let n = 3;
        let mut descriptors: Vec<f32> = (0..n * dim).map(|i| (i as f32 * 0.37).sin()).collect();
        crate::keypoints::l2_normalize_rows(&mut descriptors, dim);
        let f = LocalFeatures {
            model: model.to_string(),
            image_width: 64,
            image_height: 48,
            keypoints: vec![[1.5, 2.0], [10.0, 20.25], [63.0, 47.0]],
            scores: vec![0.9, 0.5, 0.1],
            dim,
            descriptors,
            dense: DenseDescriptors {
                map: DenseMap {
                    c: dim,
                    h: 6,
                    w: 8,
                    data: (0..6 * 8 * dim).map(|i| (i as f32 * 0.01).cos()).collect(),
                },
                stride_x: 8.0,
                stride_y: 8.0,
            },
        };
        let ctx = DenseMap {
            c: 5,
            h: 3,
            w: 4,
            data: (0..60).map(|i| i as f32 / 60.0).collect(),
        };
        (f, ctx)
    }

    /// Inputs the `feature_cache` fuzz target crashed on (fixed), replayed: each must load as
    /// an error or a miss, never panic.
    #[test]
    fn fuzz_findings_are_errors() {
        let hash = [7u8; 32];
        /// (name, input): each a fixed finding, with what it was.
        const FINDINGS: &[(&str, &[u8])] = &[(
            // A header whose sizes overflow when multiplied (a panic in the size check).
            "feature_cache-46a4fb06",
            include_bytes!("../tests/fixtures/fuzz/feature_cache-46a4fb06"),
        )];
        for &(name, bytes) in FINDINGS {
            let dir = tempfile::tempdir().unwrap();
            let cache = FeatureCache::new(dir.path());
            let path = cache.entry_path("xfeat", &hash);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, bytes).unwrap();
            let r = cache.load("xfeat", &hash);
            assert!(!matches!(r, Ok(Some(_))), "{name} loaded");
        }
    }

    #[test]
    fn round_trip_and_reuse() {
        let dir = tempfile::tempdir().unwrap();
        let cache = FeatureCache::new(dir.path());
        let img = RgbImage::new(64, 48, vec![7; 64 * 48 * 3], "t").unwrap();
        let (f, ctx) = sample_features("xfeat-test");
        let mut calls = 0;
        let a = cache
            .get_or_compute("xfeat-test", &img, || {
                calls += 1;
                (f.clone(), Some(ctx.clone()))
            })
            .unwrap();
        assert_eq!(a.keypoints(), &f.keypoints[..]);
        assert_eq!(a.scores(), &f.scores[..]);
        let back = a.to_local_features();
        for (x, y) in back.descriptors.iter().zip(&f.descriptors) {
            assert!((x - y).abs() < 1e-3);
        }
        let c = a.context_map().unwrap();
        assert_eq!((c.c, c.h, c.w), (5, 3, 4));
        assert!((c.data[59] - 59.0 / 60.0).abs() < 1e-3);
        // Second call: served from the file, the closure is not run.
        let b = cache
            .get_or_compute("xfeat-test", &img, || panic!("should be cached"))
            .unwrap();
        assert_eq!(b.len(), 3);
        assert_eq!(calls, 1);
        assert_eq!(content_hash(&img), content_hash(&img.to_image()));
        // No temporary files are left behind.
        let names: Vec<_> = fs::read_dir(dir.path().join("xfeat-test"))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn corrupt_and_foreign_files_are_detected_and_rebuilt() {
        let dir = tempfile::tempdir().unwrap();
        let cache = FeatureCache::new(dir.path());
        let img = RgbImage::new(64, 48, vec![9; 64 * 48 * 3], "t").unwrap();
        let hash = content_hash(&img);
        let (f, _) = sample_features("m1");
        let stored = cache.store(&hash, &f, None).unwrap();
        let path = stored.path().to_path_buf();
        drop(stored);
        // Flip one payload byte: checksum mismatch.
        let mut bytes = fs::read(&path).unwrap();
        let last = bytes.len() - 70;
        bytes[last] ^= 0xff;
        fs::write(&path, &bytes).unwrap();
        let e = cache.load("m1", &hash).err().unwrap().to_string();
        assert!(e.contains("checksum") && e.contains(".nlf"), "{e}");
        // Truncated.
        fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let e = cache.load("m1", &hash).err().unwrap().to_string();
        assert!(e.contains("truncated"), "{e}");
        // Foreign file.
        fs::write(
            &path,
            b"PK\x03\x04 something else entirely, long enough? no",
        )
        .unwrap();
        let e = cache.load("m1", &hash).err().unwrap().to_string();
        assert!(e.contains("not a neuraloc feature cache"), "{e}");
        // get_or_compute rebuilds it.
        let again = cache
            .get_or_compute("m1", &img, || (f.clone(), None))
            .unwrap();
        assert_eq!(again.scores(), &f.scores[..]);
        assert!(again.context().is_none());
        // An entry of another model copied under this name is refused.
        let (g, _) = sample_features("m2");
        let other = cache.store(&hash, &g, None).unwrap();
        fs::copy(other.path(), &path).unwrap();
        let e = cache.load("m1", &hash).err().unwrap().to_string();
        assert!(e.contains("`m2`"), "{e}");
        assert!(matches!(
            cache.load("../evil", &hash),
            Err(CacheError::BadKey(_))
        ));
    }
}
