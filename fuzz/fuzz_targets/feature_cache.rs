#![no_main]
//! The feature-cache entry reader: the input is written where the cache looks for the entry of
//! one model and one image hash.
use libfuzzer_sys::fuzz_target;
use neuraloc::features::cache::FeatureCache;

fuzz_target!(|data: &[u8]| {
    let hash = [7u8; 32];
    let Ok(tmp) = tempfile::tempdir() else { return };
    let cache = FeatureCache::new(tmp.path());
    let path = cache.entry_path("xfeat", &hash);
    let _ = std::fs::create_dir_all(path.parent().unwrap());
    if std::fs::write(&path, data).is_ok() {
        if let Ok(Some(c)) = cache.load("xfeat", &hash) {
            // Touch every section, as a reader would.
            let _ = (
                c.len(),
                c.keypoints().len(),
                c.scores().len(),
                c.descriptors().len(),
                c.dense(),
            );
        }
    }
});
