//! Bad weight files give clear errors naming the file and what was expected, never a panic.

use neuraloc_data::shared::require_shared;
use neuraloc_features::alike::AlikeNet;
use neuraloc_features::weights::Weights;
use neuraloc_features::xfeat::XFeatNet;

fn write_safetensors(path: &std::path::Path, w: &Weights, reshape: Option<(&str, Vec<usize>)>) {
    use safetensors::tensor::TensorView;
    let mut names: Vec<&str> = w.names().collect();
    names.sort();
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = names
        .iter()
        .map(|&n| {
            let t = w.get_raw(n).unwrap();
            let shape = match &reshape {
                Some((r, s)) if *r == n => s.clone(),
                _ => t.shape.clone(),
            };
            (n.to_string(), shape, bytemuck::cast_slice(&t.data).to_vec())
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap(),
            )
        })
        .collect();
    std::fs::write(path, safetensors::tensor::serialize(views, &None).unwrap()).unwrap();
}

#[test]
fn missing_truncated_foreign_and_misshapen_weights() {
    let Some(models) = require_shared("models") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();

    let missing = dir.path().join("nothing.pt");
    let e = XFeatNet::load(&missing).unwrap_err().to_string();
    assert!(e.contains("nothing.pt") && e.contains("not found"), "{e}");

    let original = std::fs::read(models.join("xfeat.pt")).unwrap();
    let truncated = dir.path().join("truncated.pt");
    std::fs::write(&truncated, &original[..original.len() / 2]).unwrap();
    let e = XFeatNet::load(&truncated).unwrap_err().to_string();
    assert!(
        e.contains("truncated.pt") && e.contains("cannot be read"),
        "{e}"
    );

    let foreign = dir.path().join("foreign.pth");
    std::fs::write(
        &foreign,
        b"\xff\xd8\xff\xe0 a JPEG pretending to be weights",
    )
    .unwrap();
    let e = AlikeNet::load(&foreign).unwrap_err().to_string();
    assert!(
        e.contains("foreign.pth") && e.contains("cannot be read"),
        "{e}"
    );

    // The other network's checkpoint: a named missing tensor.
    let e = XFeatNet::load(&models.join("alike-n.pth"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("alike-n.pth") && e.contains("block1.0.layer.0.weight"),
        "{e}"
    );
    let e = AlikeNet::load(&models.join("xfeat.pt"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("xfeat.pt") && e.contains("is missing"), "{e}");

    // A tensor of the wrong shape, and the same file with the right shapes loads.
    let w = Weights::load(&models.join("xfeat.pt"), "XFeat").unwrap();
    let bad = dir.path().join("reshaped.safetensors");
    write_safetensors(&bad, &w, Some(("block3.1.layer.0.weight", vec![64, 64, 9])));
    let e = XFeatNet::load(&bad).unwrap_err().to_string();
    assert!(
        e.contains("reshaped.safetensors")
            && e.contains("block3.1.layer.0.weight")
            && e.contains("[64, 64, 3, 3]"),
        "{e}"
    );
    let good = dir.path().join("same.safetensors");
    write_safetensors(&good, &w, None);
    XFeatNet::load(&good).unwrap();

    let e = XFeatNet::load(&dir.path().join("weights.bin"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("weights.bin"), "{e}");
}
